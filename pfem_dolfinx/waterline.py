"""Where the free surface meets a wall between two of its particles: the waterline.

The walls are particles too, and the free surface seldom passes through one. A wall
particle just above the water still joins the mesh when it is within the contact
distance of the free-surface particle next to it, in a cell of that particle and the
wall (the fluid-wall contact of Section 6.1); nothing but free-surface particles wet
it, so nothing fixes its pressure and, as the paper does on the free surface, it is
held at p = 0 (:attr:`~pfem_dolfinx.mesher.AlphaShape.atmospheric`). That p = 0 sits a
fraction of h above the water, where the hydrostatic pressure is negative, and the
free-surface facet from the fluid particle up to it is tilted: water at rest in a tank
whose wall particles do not stand at the heights of the water's rows did not stay at
rest (h = 0.04 m, a tank 0.5 m high: 0.2 sqrt(g H) after 40 steps, still growing).

Two things make the hydrostatic state exact for any wall spacing:

* **the pressure of a dry wall particle** is the pressure extrapolated to it from the
  free-surface particles that wet it, ``grad p(f) . (x_w - x_f)`` with the last step's
  gradient at each (``rho g`` at rest; ``rho (g - a)`` where the water accelerates;
  never larger than ``rho |g|``), averaged over them (negative above the water,
  positive below it), instead of 0;
* **the traction of a free-surface facet where p is not zero.** The momentum equation
  integrates the pressure term by parts, ``-int p div w``, which drops
  ``int_Gamma p w . n`` on the assumption that p = 0 on the free surface. Where a
  facet's nodes carry a prescribed p that is not zero, that term is added back,
  ``int_F p N_i n``, so the force on its nodes is that of the gradient of p alone.

With p linear and its gradient rho g, both the momentum and the continuity equations
then hold exactly, in 2-D and 3-D. Everywhere else the free surface is at p = 0 and
nothing changes. In a flow these pressures are of the order of rho g h at a few wall
particles; what they change is measured in docs/measured.md.
"""

from __future__ import annotations

import numpy as np

from .mesher import AlphaShape, _mask
from .particles import Kind, ParticleCloud
from .volume import _opposite_vertices, pressure_on_facets

__all__ = ["dry_wall_pressure", "surface_force", "wetting_pairs"]


def dry_wall_pressure(cloud: ParticleCloud, shape: AlphaShape, rho: np.ndarray,
                      gravity, pressure: np.ndarray | None = None) -> np.ndarray:
    """Per particle: at the wall and body nodes wetted only by the free surface, the
    pressure extrapolated from their fluid neighbours; 0 elsewhere.

    Args:
        cloud: the particles.
        shape: this step's alpha shape (its ``atmospheric`` nodes that are not fluid are
            the dry wall nodes).
        rho: per particle density (only the fluid particles' are read).
        gravity: the body acceleration.
        pressure: per particle p of the last step, whose gradient on this mesh at each
            fluid neighbour is extrapolated (it is ``rho (g - a)``: water that
            accelerates along a wall carries less than its weight across it), bounded
            in size by ``rho |g|``. None (a run's first step, before any pressure): the
            hydrostatic ``rho g``.

    Returns:
        ``(n,)``: for a dry wall node w, the mean over the fluid nodes f sharing a cell
        with it of ``grad p(f) . (x_w - x_f)`` (p = 0 at f, a free-surface node), the
        gradient taken over f's cells without a dry node. Only an f that shares such
        a cell with a node whose pressure is solved for counts: the surface of a body
        of water. A droplet or a film that only the free surface makes wets the wall
        at p = 0 and falls as it would in the air.
    """
    held = np.zeros(cloud.n)
    cells = shape.cells
    fluid = cloud.kind == Kind.FLUID
    atmospheric = _mask(cloud.n, shape.atmospheric)
    dry = atmospheric & ~fluid
    if cells.size == 0 or not dry.any():
        return held
    wall, water = wetting_pairs(cells, dry, fluid)
    # The gradient at a free-surface node comes from its cells without a dry node:
    # the dry nodes' own values are what is being found. A node with no such cell
    # that holds a pressure unknown is not the surface of a body of water but a
    # droplet or a film wetting the wall alone; held up by this pressure it never fell
    # (a lone particle 0.5-2.5 h from a wall stayed where it was, in 2-D and 3-D).
    wet = cells[~dry[cells].any(axis=1)]
    # Only free-surface nodes, where p = 0: a dry node above the water line can share
    # a cell with an interior node too (mesher._above_the_water).
    keep = _beside_unknowns(wet, atmospheric, cloud.n)[water] & atmospheric[water]
    wall, water = wall[keep], water[keep]
    if water.size == 0:
        return held
    if pressure is None:
        gradient = rho[water, None] * np.asarray(gravity, dtype=float)
    else:
        # Bounded by rho |g|, the gradient of water at rest: where the water's is
        # larger (an impact, a splash against the wall) it is of the last step and of
        # a few cells, and carried over up to the contact distance (2.7 h) it put tens
        # of kPa on dry wall nodes; the falling square's steps then failed to converge
        # and were retried (5 steps in three draws at h = 0.025 m, 1 with the bound).
        gradient = _nodal_gradient(cloud.x, wet, pressure, water)
        bound = rho[water] * np.linalg.norm(np.asarray(gravity, dtype=float))
        size = np.linalg.norm(gradient, axis=1)
        # Scaled only where it is too large: bound / size overflowed for a zero gradient.
        over = size > bound
        gradient[over] *= (bound[over] / size[over])[:, None]
    values = np.einsum("ij,ij->i", gradient, cloud.x[wall] - cloud.x[water])
    total = np.bincount(wall, values, minlength=cloud.n)
    count = np.bincount(wall, minlength=cloud.n)
    some = count > 0
    held[some] = total[some] / count[some]
    return held


def _beside_unknowns(cells: np.ndarray, atmospheric: np.ndarray, n: int) -> np.ndarray:
    """Per particle: whether one of ``cells`` holds it and a node whose pressure is
    solved for (not atmospheric)."""
    holds = cells[(~atmospheric[cells]).any(axis=1)]
    return np.bincount(holds.ravel(), minlength=n) > 0


def wetting_pairs(cells: np.ndarray, dry: np.ndarray, fluid: np.ndarray):
    """Every (dry node, fluid node) pair that shares a cell, each once.

    Args:
        cells: ``(c, d + 1)`` the mesh's cells.
        dry, fluid: per-particle masks.

    Returns:
        ``(dry_nodes, fluid_nodes)``, two arrays of equal length, sorted by dry node.
    """
    near = cells[dry[cells].any(axis=1)]
    k = near.shape[1]
    a, b = np.nonzero(~np.eye(k, dtype=bool))
    pairs = np.stack([near[:, a].ravel(), near[:, b].ravel()], axis=1)
    pairs = np.unique(pairs[dry[pairs[:, 0]] & fluid[pairs[:, 1]]], axis=0)
    return pairs[:, 0], pairs[:, 1]


def _nodal_gradient(x: np.ndarray, cells: np.ndarray, p: np.ndarray, nodes: np.ndarray) -> np.ndarray:
    """The gradient of the P1 interpolant of ``p`` at ``nodes``: the mean of their
    cells' gradients weighted by measure (the lumped projection of grad p)."""
    mine = cells[_mask(len(x), nodes)[cells].any(axis=1)]
    edges = x[mine[:, 1:]] - x[mine[:, :1]]                      # (c, d, d), rows e_k
    jumps = p[mine[:, 1:]] - p[mine[:, :1]]                      # (c, d)
    grad = np.linalg.solve(edges, jumps[..., None])[..., 0]      # e_k . grad = jump_k
    measure = np.abs(np.linalg.det(edges))
    d = x.shape[1]
    weighted = np.zeros((len(x), d))
    weight = np.zeros(len(x))
    for k in range(d + 1):
        np.add.at(weighted, mine[:, k], measure[:, None] * grad)
        np.add.at(weight, mine[:, k], measure)
    return weighted[nodes] / weight[nodes, None]


def surface_force(cloud: ParticleCloud, shape: AlphaShape, pressure: np.ndarray) -> np.ndarray:
    """Per particle: ``int_F p N_i n`` over the free-surface facets whose nodes all hold
    a prescribed pressure (atmospheric) that is not zero on all of them.

    Args:
        cloud: the particles.
        shape: this step's alpha shape.
        pressure: the prescribed pressure per particle (0 on the free surface,
            :func:`dry_wall_pressure` on dry wall nodes).

    Returns:
        ``(n, d)``: the traction term the momentum equation's ``-int p div w`` leaves
        out, on the nodes of those facets (n the facet's outward unit normal).
    """
    d = cloud.gdim
    force = np.zeros((cloud.n, d))
    nonzero = pressure != 0
    cells = shape.cells
    if cells.size == 0 or not nonzero.any():
        return force
    held = _mask(cloud.n, shape.atmospheric)
    facets = np.asarray(shape.free_surface_facets, dtype=np.int64)
    facets = facets[held[facets].all(axis=1) & nonzero[facets].any(axis=1)]
    if facets.size == 0:
        return force
    opposite = _opposite_vertices(facets, np.asarray(cells, dtype=np.int64))
    push = pressure_on_facets(cloud.x, facets, opposite, pressure[facets])
    np.add.at(force, facets.ravel(), push.reshape(-1, d))
    return force
