"""What the wall normals are for: slip walls, and fluid that got inside or behind a wall.

Walls are layers of fixed particles (:attr:`Kind.WALL`) that carry the unit normal of the
wall surface, pointing into the fluid side (set by :func:`pfem_dolfinx.geometry.wall`
and :func:`~pfem_dolfinx.geometry.tank`; zero where unknown). Every layer carries the
normal of the surface, so a fluid particle is in front of a wall exactly when it is in
front of each wall particle it lies over, whichever layer that particle is in:

* in front of the wall, ``(x - x_w) . n_w > 0`` for the particles of every layer;
* between the layers, it is behind the first layer's particles;
* beyond the last layer, it is behind all of them.

So :func:`behind_wall` reports a fluid particle that is more than ``tolerance * h``
behind any wall particle it lies over: whose offset from the wall particle, measured
along the wall, is below ``0.75 h``. Without that restriction a fluid particle that
passes a convex corner (an obstacle's) would be judged by the plane of the face around
the corner, which it is behind.

Corners (and 3-D edges) carry the average of their faces' normals, whose plane cuts the
corner like a chamfer: next to a convex corner, a fluid particle in front of both faces
can be behind it. So a corner decides only where no face particle of the first layer
lies under the fluid particle, in the wedge beyond the corner. Only the first layer
takes the decision away: between the layers at a 3-D edge, the second layer's face
particles are in front of the fluid particle and would clear it.

The same judgement, with the depth behind the surface instead of a yes or no, is
:func:`surface_depth`: :func:`behind_wall` reports a particle deeper than ``tolerance *
h`` behind it, and the fluid pushes of :func:`~pfem_dolfinx.cloud_health.wall_pushes`
put one less deep back out, and one that crossed the surface in the step.

Beyond ``reach * h`` of every wall, being behind a wall is not decidable from the
particles nearby; what is decidable is that a fluid particle below the lowest wall
particle has left the container (it flew over the top and fell outside). "Below" is
along gravity (``down``), the last axis's minus direction when none is given. A cloud whose
walls carry no normals at all gets the old test instead: outside the box the wall
particles span, open at the top.

A slip wall particle is a fixed point the water flows past, the one Eulerian node of the
Lagrangian mesh: :func:`upstream_velocity` gives the velocity of the water that reaches
it within a step, which the step's inertia needs there as v^n.

Limits: a wall has one fluid side (a thin baffle with fluid on both sides is made as a
closed obstacle, walked with the fluid on the left); a fluid particle just over the
open end of a wall (a tank's rim), on its dry side, counts as behind it (it went over
the wall: :func:`~pfem_dolfinx.cloud_health.crossed_walls` does not put it back).
"""

from __future__ import annotations

import numpy as np
import scipy.spatial

from .particles import Kind, ParticleCloud

__all__ = ["SLIP_BEND_MAX", "behind_wall", "beside_every_wall", "on_the_wall",
           "slip_normals", "surface_depth", "surface_particles"]

#: The sharpest bend, in degrees, at which a wall particle may slip (the averaged normal
#: of :func:`pfem_dolfinx.geometry.wall`); a tank's corners turn by 90.
SLIP_BEND_MAX = 30.0

# A wall facet of the mesh lies on the wall when its normal is within half the sharpest
# slip bend (and a degree) of its nodes' normals: the facets beside a bend of 30 degrees
# are 15 degrees off its averaged normal, a cut across a tank's corner 45.
_ON_THE_WALL = float(np.cos(np.radians(SLIP_BEND_MAX / 2 + 1.0)))

# A fluid particle "lies over" a wall particle when its offset along the wall is below
# this fraction of h: half the spacing covers the gap between two wall particles,
# three quarters also the diagonal gap of a 3-D face lattice (0.71 h).
_FOOTPRINT = 0.75

# Wall particles at most this many h apart are neighbours on one face (segments are cut
# into pieces of between 2/3 h and 1.5 h).
_NEIGHBOUR = 1.6


def on_the_wall(facet_normals: np.ndarray, node_normals: np.ndarray) -> np.ndarray:
    """Whether wall facets lie on their wall, rather than cut across it (a corner).

    Args:
        facet_normals: ``(f, d)`` unit normals of the facets, either sign.
        node_normals: ``(f, d)`` unit wall normals of one node of each facet.

    Returns:
        ``(f,)`` bool: the two within ``SLIP_BEND_MAX / 2`` (and a degree) of each other.
    """
    return np.abs(np.einsum("ij,ij->i", facet_normals, node_normals)) >= _ON_THE_WALL


def slip_normals(cloud: ParticleCloud) -> tuple[np.ndarray, np.ndarray]:
    """The slip particles and their normals, for the fluid solver's slip condition.

    Returns:
        ``(indices, normals)``: the indices of the particles whose ``slip`` flag is set
        (every one has a unit normal, checked by the cloud) and a ``(k, gdim)`` copy of
        their normals, pointing into the fluid.
    """
    indices = np.flatnonzero(cloud.slip)
    return indices, cloud.normal[indices].copy()


def surface_particles(cloud: ParticleCloud) -> np.ndarray:
    """Indices of the wall particles that carry a normal (the others cannot be tested)."""
    return np.flatnonzero((cloud.kind == Kind.WALL) & cloud.normal.any(axis=1))


def behind_wall(cloud: ParticleCloud, tolerance: float = 0.25, reach: float = 2.0,
                down=None, depth=None) -> np.ndarray:
    """Fluid particles inside or behind a wall, or below every wall (see the module).

    Args:
        cloud: the particles; walls are :attr:`Kind.WALL` particles with normals.
        tolerance: how far behind a wall particle, in units of its h, a fluid particle
            must be to count (a particle on the wall surface, between two wall
            particles, is not behind it).
        reach: fluid particles farther than ``reach * h`` from every wall particle are
            only tested against the lowest wall particle.
        down: the direction of gravity, which "below" and "lowest" are taken along
            (any length but zero); None: minus the last axis (-y in 2-D, -z in 3-D).
            With gravity along x, water that fell past every wall along x never was
            below the lowest wall in y, and fell on for the rest of the run.
        depth: :func:`surface_depth` ``(cloud, reach)``, when the caller has it.

    Returns:
        ``(n,)`` bool mask, True for the fluid particles that escaped.
    """
    if not (np.isfinite(tolerance) and tolerance >= 0):
        raise ValueError(f"tolerance must be non-negative, got {tolerance!r}")
    if not (np.isfinite(reach) and reach > 0):
        raise ValueError(f"reach must be positive, got {reach!r}")
    if down is not None:
        down = np.asarray(down, dtype=float)
        if down.shape != (cloud.gdim,) or not (np.isfinite(down).all() and down.any()):
            raise ValueError(f"down must be a nonzero direction of {cloud.gdim} finite "
                             f"entries, got {down.tolist()}")
    walls = cloud.kind == Kind.WALL
    escaped = np.zeros(cloud.n, dtype=bool)
    fluid = np.flatnonzero(cloud.kind == Kind.FLUID)
    if not walls.any() or fluid.size == 0:
        return escaped
    if surface_particles(cloud).size == 0:
        escaped[fluid] = _outside_box(cloud.x[fluid], cloud.x[walls])
        return escaped
    if down is None:
        lowest = cloud.x[walls, -1].min()
        below = cloud.x[fluid, -1] < lowest - tolerance * cloud.h[walls].max()
    else:
        depth_along = cloud.x @ (down / np.linalg.norm(down))    # grows along gravity
        below = depth_along[fluid] > depth_along[walls].max() + tolerance * cloud.h[walls].max()
    inside = (surface_depth(cloud, reach) if depth is None else depth)[0]
    escaped[fluid] = below | (inside[fluid] > tolerance)
    return escaped


def surface_depth(cloud: ParticleCloud, reach: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """How far each fluid particle is behind the surface of the walls, and the wall
    particle it is judged behind (see the module for how corners are judged).

    The depth is along the normal of a wall particle the fluid particle lies over, so
    between two wall particles it is the depth behind the plane of their surface.
    :func:`behind_wall` reports the particles deeper than its tolerance;
    :func:`~pfem_dolfinx.cloud_health.wall_pushes` puts back out those less deep, and
    those that crossed the surface in the step.

    Args:
        cloud: the particles; walls are :attr:`Kind.WALL` particles with normals.
        reach: only wall particles within ``reach * h`` of a fluid particle count.

    Returns:
        ``(depth, under)``, both ``(n,)``: the largest depth in units of the judged
        wall particle's h (0 in front of every wall particle, and for the other
        kinds), and that wall particle's index (-1 where the depth is 0).
    """
    depth = np.zeros(cloud.n)
    under = np.full(cloud.n, -1, dtype=np.int64)
    fluid = np.flatnonzero(cloud.kind == Kind.FLUID)
    surface = surface_particles(cloud)
    if fluid.size and surface.size:
        depth[fluid], under[fluid] = _deepest(cloud, fluid, surface, reach)
    return depth, under


def beside_every_wall(cloud: ParticleCloud, gravity, margin: float = 2.0) -> np.ndarray:
    """Fluid particles outside the extent of the walls (and bodies) across gravity.

    The extent is the box the non-fluid particles span in an orthonormal frame of the
    directions normal to gravity, widened by ``margin`` times their largest h; along
    gravity it is open (fluid may start above a container and fall into it). Without
    gravity every direction counts, and the box is closed.

    Returns:
        ``(n,)`` bool mask, False where the cloud has no walls or bodies.
    """
    if not (np.isfinite(margin) and margin >= 0):
        raise ValueError(f"margin must be non-negative, got {margin!r}")
    solid = cloud.kind != Kind.FLUID
    outside = np.zeros(cloud.n, dtype=bool)
    fluid = ~solid
    if not solid.any() or not fluid.any():
        return outside
    g = np.asarray(gravity, dtype=float)
    g_norm = np.linalg.norm(g)
    across = _across(g / g_norm) if g_norm > 0 else np.eye(cloud.gdim)
    wall_x, fluid_x = cloud.x[solid] @ across.T, cloud.x[fluid] @ across.T
    widen = margin * cloud.h[solid].max()
    lower, upper = wall_x.min(axis=0) - widen, wall_x.max(axis=0) + widen
    outside[fluid] = ((fluid_x < lower) | (fluid_x > upper)).any(axis=1)
    return outside


def _across(down: np.ndarray) -> np.ndarray:
    """``(d - 1, d)`` orthonormal rows normal to the unit vector ``down``."""
    # The right singular vectors of a rank-one matrix: the first is +-down, the others
    # span its normal space; for an axis-aligned gravity they are the other axes.
    _, _, rows = np.linalg.svd(down[None, :])
    return rows[1:]


def _outside_box(x: np.ndarray, wall_x: np.ndarray) -> np.ndarray:
    """Outside the box the wall particles span, open at the top (walls without normals)."""
    lower, upper = wall_x.min(axis=0), wall_x.max(axis=0)
    outside = (x < lower) | (x > upper)
    outside[:, -1] = x[:, -1] < lower[-1]
    return outside.any(axis=1)


def _deepest(cloud, fluid, surface, reach) -> tuple[np.ndarray, np.ndarray]:
    """Per fluid particle: the largest depth behind a wall particle it lies over, in
    that particle's h (0 when in front of all), and that particle (-1 when none);
    first-layer faces veto corners."""
    xf = cloud.x[fluid]
    xw, nw, hw = cloud.x[surface], cloud.normal[surface], cloud.h[surface]
    tree = scipy.spatial.cKDTree(xw)
    pairs = scipy.spatial.cKDTree(xf).sparse_distance_matrix(
        tree, reach * hw.max(), output_type="ndarray")
    i, j = pairs["i"], pairs["j"]
    offset = xf[i] - xw[j]
    height = np.einsum("ij,ij->i", offset, nw[j])            # > 0 on the fluid side
    along = np.linalg.norm(offset - height[:, None] * nw[j], axis=1)
    over = along <= _FOOTPRINT * hw[j]
    suspect = np.zeros(fluid.size, dtype=bool)
    suspect[i[over & (height < 0)]] = True
    # Usually nobody is behind anything; the wall particles are classified only for
    # the suspects (in 3-D that is most of the cost).
    keep = over & suspect[i]
    i, j, height = i[keep], j[keep], height[keep]
    subjects, local = np.unique(j, return_inverse=True)
    flat, front = _classify(xw, nw, hw, subjects, tree)
    # A corner's averaged normal cuts the corner: it decides only where no face
    # particle of the first layer lies under the fluid particle.
    has_face = np.bincount(i[(flat & front)[local]], minlength=fluid.size) > 0
    judged = (flat[local] | ~has_face[i]) & (height < 0)
    i, j, depth = i[judged], j[judged], -height[judged] / hw[j[judged]]
    deepest = np.zeros(fluid.size)
    under = np.full(fluid.size, -1, dtype=np.int64)
    order = np.lexsort((-depth, i))                 # by particle, the deepest first
    first = order[np.unique(i[order], return_index=True)[1]]
    deepest[i[first]] = depth[first]
    under[i[first]] = surface[j[first]]
    return deepest, under


def _classify(x, normal, h, subjects, tree) -> tuple[np.ndarray, np.ndarray]:
    """Whether each subject wall particle lies on a flat face, and in the first layer.

    A face particle has neighbours with the same normal beside it (not behind it, in
    another layer) in gdim - 1 independent directions; a corner has none, a 3-D edge
    only one (the directions are summed as outer products, their rank read from the
    eigenvalues). A particle of a deeper layer has a wall particle about h ahead along
    its normal; one of the first layer, even at a corner, only has neighbours beside it.

    Returns:
        ``(flat, front)``, bool arrays over ``subjects``.
    """
    gdim = x.shape[1]
    near = tree.query_ball_point(x[subjects], _NEIGHBOUR * h.max(), return_sorted=False)
    a = np.repeat(np.arange(subjects.size), [len(row) for row in near])
    b = np.concatenate([np.asarray(row, dtype=np.int64) for row in near] + [np.zeros(0, np.int64)])
    ka = subjects[a]
    offset = x[b] - x[ka]
    ahead = np.einsum("ij,ij->i", offset, normal[ka])
    side = offset - ahead[:, None] * normal[ka]
    beside = np.linalg.norm(side, axis=1)
    covered = (ahead > 0.5 * h[ka]) & (beside < 0.5 * h[ka])
    front = np.bincount(a[covered], minlength=subjects.size) == 0
    same = np.einsum("ij,ij->i", normal[ka], normal[b]) > 1.0 - 1e-6
    lateral = same & (beside > 0.5 * np.minimum(h[ka], h[b]))
    u = side[lateral] / beside[lateral, None]
    spread = np.zeros((subjects.size, gdim, gdim))
    np.add.at(spread, a[lateral], u[:, :, None] * u[:, None, :])
    # Eigenvalues ascending: the first is ~0 (the directions lie in the face), the
    # second is the weakest of the gdim - 1 in-face directions.
    flat = np.linalg.eigvalsh(spread)[:, 1] > 0.25
    return flat, front


def normal_part(v: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """``(k, d)`` the part of the vectors ``v`` along their unit ``normals``: what a
    slip wall prescribes; ``v - normal_part(v, normals)`` is what slips along it."""
    return normals * np.einsum("ij,ij->i", v, normals)[:, None]


def upstream_velocity(x: np.ndarray, v: np.ndarray, cells: np.ndarray, nodes: np.ndarray,
                      normals: np.ndarray, dt: float) -> np.ndarray:
    """The velocity of the water that reaches the slip nodes ``nodes`` within ``dt``.

    A slip wall particle does not move: it is a fixed point of the mesh with the water
    flowing past it, the one Eulerian node of a Lagrangian scheme. Its ``v^n`` in the
    step's inertia, ``M (v^(n+1) - v^n) / dt``, must be the velocity of the water that
    arrives there, found where that water was: at ``x_i - dt v_t`` upstream along the
    wall (``v_t`` the node's velocity along it), in the P1 field of ``v`` on the
    node's cells (clipped to them when the point lies beyond). Without this the convective
    term ``v_t . grad v`` is lost at the wall: a layer moving at 1 m/s and spreading on
    a slip floor gained 18 % of its momentum in 0.3 s, the floor nodes accelerating as
    if they were the water.

    Args:
        x, v: ``(n, d)`` the positions and velocities of the mesh's nodes at t_n.
        cells: ``(c, d + 1)`` the mesh's cells.
        nodes: ``(k,)`` the slip nodes, each a node of some cell.
        normals: ``(k, d)`` their unit wall normals.
        dt: the step.

    Returns:
        ``(k, d)``: the upstream velocity along the wall, the node's own across it.
    """
    nodes = np.asarray(nodes, dtype=np.int64)
    arriving = v[nodes].copy()
    if nodes.size == 0:
        return arriving
    across = normal_part(v[nodes], normals)
    position = np.full(len(x), -1, dtype=np.int64)
    position[nodes] = np.arange(nodes.size)
    cell, corner = np.nonzero(position[cells] >= 0)
    owner = position[cells[cell, corner]]
    star = cells[cell]
    departure = x[nodes[owner]] - dt * (v[nodes] - across)[owner]
    weights = _barycentric(x[star], departure)
    # Of a node's cells, the one the departure point lies most inside; a flat cell
    # (NaN, kept to close a crack) never, and a node with only flat ones keeps its own.
    inside = np.nan_to_num(weights.min(axis=1), nan=-np.inf)
    order = np.lexsort((-inside, owner))
    best = order[np.r_[True, owner[order][1:] != owner[order][:-1]]]
    best = best[np.isfinite(inside[best])]
    weights = np.clip(weights[best], 0.0, None)
    weights /= weights.sum(axis=1, keepdims=True)
    upstream = np.einsum("ik,ikd->id", weights, v[star[best]])
    k = owner[best]
    arriving[k] = upstream - normal_part(upstream, normals[k]) + across[k]
    return arriving


def _barycentric(corners: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``(m, d + 1)`` barycentric coordinates of ``points`` (m, d) in the simplices
    ``corners`` (m, d + 1, d); NaN rows for flat simplices (volume below 1e-10 of the
    product of their edge lengths), where they are not defined."""
    edges = corners[:, 1:] - corners[:, :1]                     # (m, d, d), rows e_k
    scale = np.prod(np.linalg.norm(edges, axis=2), axis=1)
    solid = np.abs(np.linalg.det(edges)) > 1e-10 * scale
    local = np.full(points.shape, np.nan)
    local[solid] = np.linalg.solve(np.transpose(edges[solid], (0, 2, 1)),
                                   (points[solid] - corners[solid, 0])[..., None])[..., 0]
    return np.concatenate([1.0 - local.sum(axis=1, keepdims=True), local], axis=1)
