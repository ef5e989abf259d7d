"""Keeping the cloud healthy (the fluid issue's item 4), decided at the end of a step.

PFEM's particles are its mesh nodes, so the cloud must stay fit to mesh:

* **merging**: two fluid particles closer than ``remove_distance * h`` become one (the
  higher number goes); two nodes that close make cells that Eq. (33) turns into a
  vanishing time step;
* **walls**: a fluid particle closer than ``wall_distance * h`` to a wall particle,
  or behind the wall's surface (between two of its particles, or through it in the
  step), is moved back out along the wall's normal to that distance, its velocity
  into the wall taken away (it keeps its mass: a drop that hits a wall runs down it
  instead of vanishing); one that close to a body particle, or to a wall particle
  without a normal, goes, and so does one inside or behind a wall that did not cross
  it in the step (escaped: it cannot come back through it);
* **insertion**: a particle at the centroid of each fluid cell grown past
  ``insert_factor`` times the regular cell of its spacing, with the state
  interpolated there; in 2-D also in grown cells of the contact layer (one wall
  node), away from the free surface and the walls;
* **wall refinement** (optional): the fluid spacing h taken from the nearest wall's.

Every threshold is a field of :class:`~pfem_dolfinx.RemeshSettings`. The functions
take the cloud (identical on every rank) and, for insertion, this step's alpha shape;
:class:`~pfem_dolfinx.simulation.Simulation` applies what they return.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.spatial

from .mesher import RemeshSettings, _mask
from .particles import Kind, ParticleCloud
from .volume import signed_measure
from .walls import behind_wall, surface_depth, surface_particles

__all__ = ["cloud_checks", "crossed_walls", "flying_mass_heirs", "new_particles",
           "wall_refined_spacing", "removals", "wall_pushes", "insertions"]


def cloud_checks(cloud: ParticleCloud, settings: RemeshSettings, down=None, start=None):
    """What the cloud alone decides: the escaped particles (inside or behind a wall, or
    below every wall along ``down``, the direction of gravity:
    :func:`~pfem_dolfinx.walls.behind_wall`), the fluid particles moved out from the
    walls (:func:`wall_pushes`: indices, positions, velocities) and the particles to
    remove, judged at the moved positions.

    ``start``, the particles' positions at the start of the step, if given: a fluid
    particle behind a wall's surface that was in front of it there crossed it in the
    step (a droplet through the gap between two wall particles, or a step longer than
    the wall is thick) and is put back out, not removed as escaped.
    """
    depth = surface_depth(cloud)
    escaped = behind_wall(cloud, down=down, depth=depth)
    if start is not None:
        escaped &= ~crossed_walls(cloud, start, depth)
    pushed = wall_pushes(cloud, settings, escaped, depth)
    moved = cloud
    if pushed[0].size:      # most steps move none: no copy of the cloud for them
        moved = cloud.copy()
        moved.x[pushed[0]] = pushed[1]
    return escaped, pushed, removals(moved, settings, escaped)


def crossed_walls(cloud: ParticleCloud, start, depth=None) -> np.ndarray:
    """Fluid particles behind a wall's surface now that were in front of the same wall
    particle's plane at ``start`` (their positions at the start of the step), and
    whose straight path went through that plane on the wall: within half a spacing of
    one of its particles, half the diagonal of a face's square in 3-D.

    The last condition is for the open end of a wall. Water that goes over a tank's
    rim less than 0.75 h above its top particle is judged behind the inner face (it
    lies over that particle) as soon as it is on the dry side; it went over the
    wall, not through it, and is not put back inside the tank.

    Args:
        cloud: the particles, at the end of the step.
        start: ``(n, gdim)`` positions of the same particles at its start.
        depth: :func:`~pfem_dolfinx.walls.surface_depth` of ``cloud``, if known.

    Returns:
        ``(n,)`` bool mask.
    """
    start = np.asarray(start, dtype=float)
    if start.shape != cloud.x.shape:
        raise ValueError(f"start must have the cloud's shape {cloud.x.shape}, got {start.shape}")
    inside, under = surface_depth(cloud) if depth is None else depth
    behind = np.flatnonzero(inside > 0)
    wall = under[behind]
    before = np.einsum("md,md->m", start[behind] - cloud.x[wall], cloud.normal[wall])
    behind, wall, before = behind[before >= 0], wall[before >= 0], before[before >= 0]
    crossed = np.zeros(cloud.n, dtype=bool)
    if behind.size == 0:
        return crossed
    after = np.einsum("md,md->m", cloud.x[behind] - cloud.x[wall], cloud.normal[wall])
    s = before / (before - after)                     # after < 0 <= before
    through = start[behind] + s[:, None] * (cloud.x[behind] - start[behind])
    surface = surface_particles(cloud)
    gap = scipy.spatial.cKDTree(cloud.x[surface]).query(through)[0]
    half_cell = 0.5 * math.sqrt(cloud.gdim - 1) * cloud.h[wall]
    crossed[behind[gap <= half_cell * (1 + 1e-9)]] = True
    return crossed


def wall_pushes(cloud: ParticleCloud, settings: RemeshSettings, escaped, depth=None,
                rounds: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fluid particles closer than ``wall_distance * h`` to a wall particle with a
    normal, or behind the wall's surface, moved out along that normal to
    ``wall_distance * h`` in front of it, with the velocity into the wall (relative to
    the wall's) taken away.

    A particle between wall particles is pushed from the plane of the nearest one's
    surface, which is at least as far as from every particle in it. One behind the
    surface (``depth``: :func:`~pfem_dolfinx.walls.surface_depth`, computed when not
    given), farther than that from every wall particle, is pushed from the plane of
    the one it is behind: through the middle of the gap between two wall particles a
    droplet is never nearer than half the spacing to either, and went on through the
    wall to be removed as escaped. At a corner the next round pushes it from the other
    face. The escaped particles are not moved (they go).

    Returns:
        ``(indices, x, v)`` of the moved particles, sorted by index.
    """
    _, wall_distance, _ = settings.cloud_health(cloud.gdim)
    x, v = cloud.x.copy(), cloud.v.copy()
    walls = np.flatnonzero((cloud.kind == Kind.WALL) & cloud.normal.any(axis=1))
    subjects = np.flatnonzero((cloud.kind == Kind.FLUID) & ~np.asarray(escaped, bool))
    moved = np.zeros(cloud.n, dtype=bool)
    if wall_distance <= 0 or walls.size == 0 or subjects.size == 0:
        return np.empty(0, np.int64), x[:0], v[:0]
    inside, under = surface_depth(cloud) if depth is None else depth
    behind = subjects[inside[subjects] > 0]
    _push(cloud, x, v, behind, under[behind], wall_distance)
    moved[behind] = True
    tree = scipy.spatial.cKDTree(cloud.x[walls])
    reach = wall_distance * max(cloud.h[walls].max(), cloud.h[subjects].max())
    # Most fluid particles are far from every wall: only the nearest one asked first.
    subjects = subjects[tree.query(x[subjects], distance_upper_bound=reach)[0] < reach]
    # A particle nearer than wall_distance h to a wall has few wall particles that
    # near (two on a face, three at a corner): the nearest 2^d are all of them.
    k = min(2 ** cloud.gdim, walls.size)
    for _ in range(rounds):
        gap, near = tree.query(x[subjects], k=k, distance_upper_bound=reach)
        gap, near = gap.reshape(subjects.size, k), near.reshape(subjects.size, k)
        found = near < walls.size
        w = walls[np.where(found, near, 0)]
        limit = wall_distance * np.minimum(cloud.h[subjects, None], cloud.h[w])
        close = found & (gap < limit)
        if not close.any():
            break
        n = cloud.normal[w]                                          # (m, k, d)
        deficit = limit - np.einsum("mkd,mkd->mk", x[subjects, None] - cloud.x[w], n)
        deficit[~close] = -np.inf
        best = np.argmax(deficit, axis=1)
        rows = np.flatnonzero(close.any(axis=1))
        i = subjects[rows]
        _push(cloud, x, v, i, w[rows, best[rows]], wall_distance)
        moved[i] = True
        subjects = i          # only those can still be near a wall: the next face
    index = np.flatnonzero(moved)
    return index, x[index], v[index]


def _push(cloud: ParticleCloud, x, v, i, wall, wall_distance: float) -> None:
    """Particles ``i`` out to ``wall_distance * h`` in front of the plane of wall
    particles ``wall`` (in ``x``, ``v``, in place), their velocity into it taken away."""
    normal = cloud.normal[wall]
    limit = wall_distance * np.minimum(cloud.h[i], cloud.h[wall])
    deficit = limit - np.einsum("md,md->m", x[i] - cloud.x[wall], normal)
    # 1e-9 of the limit past it: the removal's test (distance < limit) clears it.
    x[i] += (deficit + 1e-9 * limit)[:, None] * normal
    into = np.einsum("md,md->m", v[i] - cloud.v[wall], normal)
    v[i] -= np.minimum(into, 0.0)[:, None] * normal


def new_particles(cloud: ParticleCloud, settings: RemeshSettings, shape):
    """The particles to insert in this step's grown cells (None for none)."""
    _, wall_distance, insert_factor = settings.cloud_health(cloud.gdim)
    if shape is None or insert_factor <= 0 or not (cloud.kind == Kind.FLUID).any():
        return None
    return insertions(cloud, shape, insert_factor, settings.inserts_at_walls(cloud.gdim),
                       wall_distance)


def wall_refined_spacing(cloud: ParticleCloud, settings: RemeshSettings) -> np.ndarray:
    """h of every particle with the fluid's taken from the nearest solid particle's:
    ``wall_refinement`` times it within ``wall_refinement_band`` of its spacings, then
    growing linearly back to all of it over as many spacings again
    (:attr:`RemeshSettings.wall_refinement`).

    The cloud's health acts on the new h in the same step: cells in the band that are
    large for it get particles, and pairs that leave it closer than the merge distance
    of the coarse spacing are merged.
    """
    h = cloud.h.copy()
    fluid = np.flatnonzero(cloud.kind == Kind.FLUID)
    solid = np.flatnonzero(cloud.kind != Kind.FLUID)
    if fluid.size == 0 or solid.size == 0:
        return h
    distance, nearest = scipy.spatial.cKDTree(cloud.x[solid]).query(cloud.x[fluid])
    h_wall = cloud.h[solid[nearest]]
    # The fine spacing up to the band's edge, then graded back to the walls' over as
    # far again: with a step in h at the edge the particles there flipped between the
    # two spacings, and the insertions and merges that set off kept water at rest
    # moving (0.03 sqrt(g H) in the test's tank).
    band = settings.wall_refinement_band
    ramp = np.clip(distance / (band * h_wall) - 1.0, 0.0, 1.0)
    fine = settings.wall_refinement
    h[fluid] = h_wall * (fine + (1.0 - fine) * ramp)
    return h


def removals(cloud: ParticleCloud, settings: RemeshSettings, escaped) -> np.ndarray:
    """Sorted indices of the particles to remove: merged, too near a wall, or escaped.

    Fluid particles inside or behind a wall go (the diagnostics counted them as
    escaped first): they cannot come back through the wall, and shut in between its
    layers they make a piece of mesh the pressure has no hold on.
    """
    remove = set(np.flatnonzero(escaped).tolist())
    remove_distance, wall_distance, _ = settings.cloud_health(cloud.gdim)
    tree = scipy.spatial.cKDTree(cloud.x)
    factor = max(remove_distance, wall_distance)
    for i, j in tree.query_pairs(factor * cloud.h.max(), output_type="ndarray"):
        fi, fj = cloud.kind[i] == Kind.FLUID, cloud.kind[j] == Kind.FLUID
        if not (fi or fj):
            continue
        limit = remove_distance if fi and fj else wall_distance
        if np.linalg.norm(cloud.x[i] - cloud.x[j]) >= limit * min(cloud.h[i], cloud.h[j]):
            continue
        if fi and fj and i not in remove and j not in remove:
            remove.add(max(i, j))
        elif fi != fj:
            remove.add(i if fi else j)       # fluid too close to a wall goes
    return np.array(sorted(remove), dtype=np.int64)


def flying_mass_heirs(cloud: ParticleCloud, settings: RemeshSettings, remove, flying,
                      escaped) -> tuple[np.ndarray, np.ndarray]:
    """Who takes the mass of the flying fluid particles that merge: the nearest kept
    fluid particle of the same material within ``remove_distance * h``.

    A mesh particle's mass is its share of the mesh, taken again every step, but a
    flying one's water is in no mesh: merged with another droplet, its mass went with
    it (1.2 % of the water in one falling-square run at h = 0.025 m). Escaped
    particles keep theirs: it is counted in the escaped volume.

    Args:
        cloud: the particles, with this step's pushes applied.
        settings: the merge distance.
        remove: sorted indices of the particles to remove (:func:`removals`).
        flying: ``(n,)`` bool, the particles in no cell this step.
        escaped: ``(n,)`` bool, the escaped particles.

    Returns:
        ``(heirs, masses)``: indices of kept particles and the masses they take (an
        index may repeat).
    """
    remove = np.asarray(remove, dtype=np.int64)
    fluid = cloud.kind == Kind.FLUID
    gone = remove[fluid[remove] & np.asarray(flying, bool)[remove] & ~np.asarray(escaped, bool)[remove]]
    if gone.size == 0:      # most steps: no search over the kept particles for them
        return np.empty(0, np.int64), np.empty(0)
    keep = np.flatnonzero(fluid & ~_mask(cloud.n, remove))
    if keep.size == 0:
        return np.empty(0, np.int64), np.empty(0)
    distance, nearest = scipy.spatial.cKDTree(cloud.x[keep]).query(cloud.x[gone])
    heir = keep[nearest]
    remove_distance = settings.cloud_health(cloud.gdim)[0]
    merged = ((distance < remove_distance * np.minimum(cloud.h[gone], cloud.h[heir]))
              & (cloud.material[heir] == cloud.material[gone]))
    return heir[merged], cloud.mass[gone[merged]]


def insertions(cloud: ParticleCloud, shape, insert_factor: float, at_walls: bool = False,
                wall_distance: float = 0.0):
    """A particle at the centroid of every fluid cell grown past the threshold.

    Cells of only fluid nodes always; with ``at_walls`` also cells of one solid node
    (the contact layer, see :meth:`RemeshSettings.inserts_at_walls`) that do not touch
    the free surface, where the new particle is more than 1.2 ``wall_distance`` h from
    every solid particle (a fifth to spare, so that the next step's check does not
    take it straight back).
    """
    cells = shape.cells
    if cells.size == 0 or cells.max() >= cloud.n:
        return None
    gdim = cloud.gdim
    fluid = cloud.kind == Kind.FLUID
    fluid_nodes = fluid[cells].sum(axis=1)
    eligible = fluid_nodes == gdim + 1
    if at_walls:
        # Atmospheric: the free surface and the wall nodes wetted only by it.
        surface = _mask(cloud.n, shape.atmospheric)
        eligible |= (fluid_nodes == gdim) & ~surface[cells].any(axis=1)
    h = cloud.h[cells].mean(axis=1)
    regular = (math.sqrt(3) / 4 * h**2) if gdim == 2 else (h**3 / (6 * math.sqrt(2)))
    measure = np.abs(signed_measure(cloud.x, cells))
    big = np.flatnonzero(eligible & (measure > insert_factor * regular))
    centroid = cloud.x[cells[big]].mean(axis=1)
    contact = fluid_nodes[big] < gdim + 1
    if contact.any():
        gap = scipy.spatial.cKDTree(cloud.x[~fluid]).query(centroid[contact])[0]
        keep = np.ones(big.size, dtype=bool)
        keep[contact] = gap > 1.2 * wall_distance * h[big[contact]]
        big, centroid = big[keep], centroid[keep]
    if big.size == 0:
        return None
    # In the order of the cells' sorted nodes, not the triangulator's: that order
    # follows round-off (points of one lattice column tie in x), so 1 and 2 ranks
    # numbered the same new particles differently, and later merges, which keep the
    # lower number, took different ones.
    order = np.lexsort(np.sort(cells[big], axis=1).T[::-1])
    big, centroid = big[order], centroid[order]
    nodes = cells[big]
    # The velocity interpolated at the centroid, a no-slip wall node's zero included:
    # the cell split in three carries the same linear field, so the integral of
    # rho v over it is unchanged. (The mean of the fluid nodes' velocities instead
    # adds momentum with the wall node's share of the cell: it took the a/38 front
    # error from 9.9 to 11.6 % and a/77's from 12.3 to 13.8 %.)
    new = ParticleCloud(centroid, h[big], v=cloud.v[nodes].mean(axis=1),
                        p=cloud.p[nodes].mean(axis=1),
                        material=_majority_material(cloud, nodes, centroid))
    new.mass[:] = 0.0   # set from the mesh at the end of the step
    return new


def _majority_material(cloud: ParticleCloud, nodes: np.ndarray, centroid: np.ndarray) -> np.ndarray:
    """The material most of each cell's (fluid) nodes have; a tie goes to the node
    nearest the centroid, so a new particle is of a fluid that is there."""
    material = cloud.material[nodes]                                   # (cells, d + 1)
    fluid = cloud.kind[nodes] == Kind.FLUID
    # Only fluid nodes vote, and only for themselves (a wall node's material means nothing).
    votes = ((material[:, :, None] == material[:, None, :]) & fluid[:, None, :]).sum(axis=2)
    votes[~fluid] = -1
    distance = np.linalg.norm(cloud.x[nodes] - centroid[:, None, :], axis=2)
    distance[votes < votes.max(axis=1, keepdims=True)] = np.inf
    return material[np.arange(len(nodes)), np.argmin(distance, axis=1)]
