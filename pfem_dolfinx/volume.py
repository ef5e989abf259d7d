"""Volume recovery: give back to the free surface the volume the remesh made or lost.

The alpha shape (Section 5 of Oñate et al. 2008) does not conserve volume: fluid
particles start one spacing h away from the wall particles, and every time water
advances over a dry wall, the cells between the first fluid row and the wall row join
the fluid, a layer about h thick made from nothing; when water falls towards a wall the
alpha shape bridges the last gap (up to 2.7 h for alpha = 1.4) in one step. The solve
cannot give that volume back: the velocity is (nearly) divergence free.

The counter-measure used by the method's own group (Kratos PfemApplication) is to move
the free surface along its normal by ``offset = (target - current) / area`` a few times
until the mesh measure matches the target. This module writes that idea on our alpha
shape: the cells stay the same, only the fluid free-surface particles move, walls never
do. Pure numpy, no MPI: the caller runs it on one rank and broadcasts the positions.

The measure of a mesh depends on a node only through the boundary facets at that node:
``dV/dx_i = sum_f |f|/d n_f`` over the boundary facets f at i (n_f the outward unit
normal). That is the area-weighted normal of :func:`free_surface_normals`, so a move of
``delta_i`` along the unit normal changes the volume by ``sum_i delta_i |g_i|`` to first
order; a few iterations take care of the curvature.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .mesher import _mask
from .particles import Kind, ParticleCloud

__all__ = ["free_surface_normals", "facet_normals", "pressure_on_facets", "signed_measure", "time_to_inversion",
           "recover_volume", "Recovery"]


# -- geometry --------------------------------------------------------------------------------
def signed_measure(x: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """Signed area (volume) of every simplex: its sign is its orientation (its
    absolute value the measure, as :func:`~pfem_dolfinx.mesher.circumradius_and_measure`
    gives it, to the last bit)."""
    p0 = x[cells[:, 0]]
    edges = [x[cells[:, k]] - p0 for k in range(1, cells.shape[1])]
    if x.shape[1] == 2:
        a, b = edges
        return 0.5 * (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])
    a, b, c = edges
    return (a * np.cross(b, c)).sum(axis=1) / 6.0


def _measure_polynomial(x: np.ndarray, v: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """``(nc, d + 1)`` coefficients c_k of ``d! * measure(x + t v) = sum_k c_k t^k``."""
    e = [x[cells[:, k]] - x[cells[:, 0]] for k in range(1, cells.shape[1])]
    w = [v[cells[:, k]] - v[cells[:, 0]] for k in range(1, cells.shape[1])]
    if x.shape[1] == 2:
        cross = lambda a, b: a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
        return np.stack([cross(e[0], e[1]), cross(e[0], w[1]) + cross(w[0], e[1]),
                         cross(w[0], w[1])], axis=1)
    det = lambda a, b, c: (a * np.cross(b, c)).sum(axis=1)
    # Multilinear in the columns: the coefficient of t^k sums the determinants with k
    # of the three edge columns replaced by their velocity differences.
    return np.stack([det(e[0], e[1], e[2]),
                     det(w[0], e[1], e[2]) + det(e[0], w[1], e[2]) + det(e[0], e[1], w[2]),
                     det(e[0], w[1], w[2]) + det(w[0], e[1], w[2]) + det(w[0], w[1], e[2]),
                     det(w[0], w[1], w[2])], axis=1)


def time_to_inversion(x: np.ndarray, v: np.ndarray, cells: np.ndarray, horizon: float,
                      samples: int = 16, bisections: int = 12) -> float:
    """First time in (0, horizon] at which a cell, its nodes moving at ``v``, turns
    inside out (its signed measure reaches zero); ``inf`` when none does.

    The measure of a simplex whose nodes move at constant velocities is a polynomial
    of degree d in t; the earliest root over all cells is bracketed on ``samples``
    points of the horizon and refined by bisection (good to horizon / samples / 2^bisections).
    """
    if cells.size == 0 or not horizon > 0:
        return np.inf
    c = _measure_polynomial(x, v, cells)
    c = c[c[:, 0] != 0] * np.sign(c[c[:, 0] != 0, :1])   # orientation: positive at t = 0
    c = c[(c[:, 1:] < 0).any(axis=1)]                      # only a shrinking cell can invert
    # On [0, horizon] each term is at least min(c_k, 0) horizon^k: a cell whose sum of
    # those stays above zero (with a margin far above rounding) cannot invert, and most
    # cannot; leaving them out spares the sampling below the bulk of its work.
    bound = c[:, 0] + (np.minimum(c[:, 1:], 0.0) * horizon ** np.arange(1, c.shape[1])).sum(axis=1)
    c = c[bound <= 1e-9 * c[:, 0]]
    if c.shape[0] == 0:
        return np.inf

    grid = np.linspace(0.0, horizon, samples + 1)[1:]
    values = np.polynomial.polynomial.polyval(grid, c.T)    # (cells, samples)
    hit = (values <= 0).any(axis=0)
    if not hit.any():
        return np.inf
    first = int(np.argmax(hit))
    # Refine on the cells inverted at the bracket's end: one of them inverts first.
    c = c[values[:, first] <= 0]

    def inverted(t: float) -> bool:
        return bool((np.polynomial.polynomial.polyval(t, c.T) <= 0).any())

    low, high = (grid[first - 1] if first else 0.0), grid[first]
    for _ in range(bisections):
        mid = 0.5 * (low + high)
        low, high = (low, mid) if inverted(mid) else (mid, high)
    return float(high)


def facet_normals(x: np.ndarray, facets: np.ndarray) -> np.ndarray:
    """Normal of every facet with length equal to the facet's measure (unoriented)."""
    if x.shape[1] == 2:
        t = x[facets[:, 1]] - x[facets[:, 0]]
        return np.stack([t[:, 1], -t[:, 0]], axis=1)
    a = x[facets[:, 1]] - x[facets[:, 0]]
    b = x[facets[:, 2]] - x[facets[:, 0]]
    return 0.5 * np.cross(a, b)


def pressure_on_facets(x: np.ndarray, facets: np.ndarray, opposite: np.ndarray,
                       p: np.ndarray) -> np.ndarray:
    """``int_F p N_i n_F`` at each node i of each facet, n_F the unit normal out of the
    facet's cell, for p linear on the facet.

    Args:
        x: node positions.
        facets: ``(f, d)`` node indices into ``x``.
        opposite: ``(f,)`` the node of each facet's cell that is not on it.
        p: ``(f, d)`` the pressure at the facets' nodes.

    Returns:
        ``(f, d, d)``: the vector at each facet node, to be summed into the nodes.
    """
    d = x.shape[1]
    normal = facet_normals(x, facets)
    inward = np.einsum("ij,ij->i", normal, x[opposite] - x[facets[:, 0]]) > 0
    normal[inward] *= -1.0
    # int_F p N_i for P1 on a simplex facet of d nodes: |F| (p_i + sum p) / (d (d + 1)).
    share = (p + p.sum(axis=1, keepdims=True)) / (d * (d + 1))
    return share[:, :, None] * normal[:, None, :]


def _row_keys(rows: np.ndarray, n: int | None = None) -> np.ndarray:
    """One key per row of indices, equal for rows with the same indices in any order:
    an integer (base ``n``, the number of particles) where it fits in 63 bits, else a
    void view, which sorts several times slower."""
    rows = np.ascontiguousarray(np.sort(rows, axis=1).astype(np.int64))
    if n is not None and rows.shape[1] * math.log2(max(n, 2)) < 63:
        keys = np.zeros(len(rows), dtype=np.int64)
        for column in rows.T:
            keys = keys * n + column
        return keys
    return rows.view(np.dtype((np.void, rows.dtype.itemsize * rows.shape[1]))).ravel()


def _opposite_vertices(facets: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """The vertex of the cell owning each boundary facet that is not on the facet.

    A boundary facet belongs to exactly one cell of the mesh (that is what makes it a
    boundary facet), so matching the facet against the facets of every cell finds its
    owner. The facet arrays of the alpha shape do not keep their owner, nor a
    consistent orientation, so this is how the outward side is found.
    """
    nv = cells.shape[1]
    # Only cells with a vertex of a wanted facet can own one: sorting the facets of
    # every cell took 2.5 ms a step at a/38 for the few facets at dry walls.
    n = int(max(cells.max(initial=-1), facets.max(initial=-1))) + 1
    cells = cells[_mask(n, facets[:, 0])[cells].any(axis=1)]
    cell_facets = np.concatenate([np.delete(cells, k, axis=1) for k in range(nv)])
    opposite = np.concatenate([cells[:, k] for k in range(nv)])
    keys, wanted = _row_keys(cell_facets, n), _row_keys(facets, n)
    order = np.argsort(keys, kind="stable")
    where = np.searchsorted(keys[order], wanted)
    where = np.minimum(where, max(len(order) - 1, 0))
    found = keys[order][where] == wanted if len(order) else np.zeros(len(wanted), bool)
    if not found.all():
        raise ValueError(f"{int((~found).sum())} free-surface facet(s) belong to no cell")
    return opposite[order[where]]


def free_surface_normals(x: np.ndarray, free_surface_facets: np.ndarray,
                         cells: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Area-weighted outward unit normals at the nodes of the free-surface facets.

    Args:
        x: ``(n, gdim)`` particle positions (gdim 2 or 3).
        free_surface_facets: ``(nf, gdim)`` boundary facets (``AlphaShape``), any
            vertex order.
        cells: ``(nc, gdim+1)`` the mesh cells, to tell the outward side of each facet.

    Returns:
        ``(nodes, normals, weights)``: the nodes of the facets (sorted), their unit
        normals ``(len(nodes), gdim)`` and ``weights = |sum_f |f|/gdim n_f|``, the
        derivative of the mesh measure for a unit move of the node along its normal.
        A node whose facet normals cancel (a needle tip) gets weight 0 and normal 0.
    """
    facets = np.asarray(free_surface_facets, dtype=np.int64)
    if facets.size == 0:
        gdim = x.shape[1]
        return (np.empty(0, dtype=np.int64), np.empty((0, gdim)), np.empty(0))
    return _node_normals(x, facets, _opposite_vertices(facets, np.asarray(cells, dtype=np.int64)))


def _node_normals(x, facets, opposite):
    """:func:`free_surface_normals` with the owners' opposite vertices already found
    (they do not change while the nodes move, the cells staying the same)."""
    gdim = x.shape[1]
    normal = facet_normals(x, facets)
    # Outward: away from the vertex of the owning cell that is not on the facet.
    inward = x[opposite] - x[facets[:, 0]]
    normal *= np.where((normal * inward).sum(axis=1) > 0, -1.0, 1.0)[:, None]
    nodes, local = np.unique(facets.ravel(), return_inverse=True)
    gradient = np.zeros((nodes.size, gdim))
    share = np.repeat(normal / gdim, gdim, axis=0)     # each vertex of a facet gets 1/gdim
    for k in range(gdim):
        gradient[:, k] = np.bincount(local, share[:, k], minlength=nodes.size)
    weight = np.linalg.norm(gradient, axis=1)
    scale = np.where(weight > 0, 1.0 / np.where(weight > 0, weight, 1.0), 0.0)
    return nodes, gradient * scale[:, None], weight


# -- the recovery ------------------------------------------------------------------------------
@dataclass(frozen=True)
class Recovery:
    """What one call of :func:`recover_volume` did.

    Attributes:
        moved: the signed volume the move added to the mesh (negative: removed).
        before: the mesh measure before, ``after``: after the move.
        offset: the largest displacement of a particle, as a fraction of its h.
        iterations: moves made.
        capped: the offset limit stopped the recovery short of the target.
        frozen: particles left in place because moving them would squeeze a cell.
    """

    moved: float = 0.0
    before: float = 0.0
    after: float = 0.0
    offset: float = 0.0
    iterations: int = 0
    capped: bool = False
    frozen: int = 0


# How small a cell the recovery may squeeze (below half its measure), in h^d: in 2-D
# a 0.02 h^2 triangle at the falling square's free surface squeezed to 1e-4 h^2 made a
# step that no dt could converge; in 3-D slivers are the rule at the free surface, and
# with 1e-2 h^3 every move froze on one (an exact-lattice column drifted to -2.7 %
# with the recovery on, 0.5 % with 1e-4).
_SQUEEZE_FLOOR = {2: 1e-2, 3: 1e-4}


def _squeezed(x_new: np.ndarray, cells: np.ndarray, reference: np.ndarray,
              h: np.ndarray) -> np.ndarray:
    """Cells that the move inverted, or squeezed below half their measure and below
    ``_SQUEEZE_FLOOR`` h^d (a cell made nearly flat in one move ruins the solve)."""
    gdim = cells.shape[1] - 1
    new = signed_measure(x_new, cells) * np.sign(reference)
    floor = _SQUEEZE_FLOOR[gdim] * h[cells].mean(axis=1) ** gdim
    return (new <= 0) | ((new < 0.5 * np.abs(reference)) & (new < floor))


def recover_volume(cloud: ParticleCloud, shape, target: float, max_offset: float = 0.1,
                   iterations: int = 3, dead_band: float = 1.5, tolerance: float = 1e-12):
    """Move the fluid free-surface particles along their normals to a target measure.

    The cells of ``shape`` stay as they are; the fluid particles on the free surface
    move by ``s * h_i`` along their outward normal, s the same for all, so that the
    measure of the cells becomes ``target``. Walls, bodies and particles in no cell never
    move, nor do fluid particles of a cell with a wall or body node (the contact). The
    offset is limited to ``max_offset * h`` per call: a large event (the alpha
    shape bridging a gap) is given back over several steps instead of inverting cells.
    A particle whose move would invert or squeeze one of its cells stays in place.

    Args:
        cloud: the particles (not modified).
        shape: the ``AlphaShape`` of ``cloud``.
        target: the measure (area in 2-D, volume in 3-D) the cells should have.
        max_offset: the largest move of a particle per call, as a fraction of its h.
        iterations: moves at most (the first is exact to first order; the others
            correct for the curvature and the particles frozen on the way).
        dead_band: nothing moves while the error is below ``dead_band * h**gdim`` (h
            the mean spacing of the free-surface particles). The alpha shape's measure
            is only defined to about a cell: particles on one circle (a lattice at a
            wall corner) flip a cell of h^2/2 in and out from one step to the next,
            and moving the free surface for it disturbs water at rest (2.6e-3 m/s in
            the hydrostatic tank, against 1e-12 without). Past the band the move goes
            all the way to the target, so the drift stays within the band.
        tolerance: the relative error at which the iterations stop.

    Returns:
        ``(x, recovery)``: the new positions (a copy of ``cloud.x``) and a
        :class:`Recovery`.
    """
    x = cloud.x.copy()
    cells = shape.cells
    if cells.size == 0:
        return x, Recovery()
    reference = signed_measure(x, cells)
    before = volume = float(np.abs(reference).sum())
    facets = np.asarray(shape.free_surface_facets, dtype=np.int64)
    if facets.size == 0:   # no free surface to move
        return x, Recovery(before=before, after=before)
    band = dead_band * float(np.mean(cloud.h[shape.free_surface])) ** cloud.gdim \
        if len(shape.free_surface) else 0.0
    if abs(target - volume) <= max(band, tolerance * abs(target)):
        return x, Recovery(before=before, after=before)
    opposite = _opposite_vertices(facets, cells)
    movable = np.zeros(cloud.n, dtype=bool)
    movable[shape.free_surface] = True
    movable &= (cloud.kind == Kind.FLUID) & shape.in_mesh
    # Particles in a cell with a wall node stay: their normal can point into the wall,
    # and the thin tongue of a surge (all of it next to the floor) was pressed into the
    # floor and the far wall (dam break a/38: 13 retried steps and a nodal pressure of
    # 198 rho g 2a at the impact, against none and 34 without the recovery).
    solid_cell = (cloud.kind[cells] != Kind.FLUID).any(axis=1)
    movable[cells[solid_cell].ravel()] = False
    frozen = np.zeros(cloud.n, dtype=bool)
    used, moves = 0.0, 0
    for _ in range(iterations):
        error = target - volume
        if abs(error) <= tolerance * abs(target) or used >= max_offset:
            break
        nodes, normals, weight = _node_normals(x, facets, opposite)
        step = _limited_step(cloud, nodes, normals, weight, movable & ~frozen, error,
                             max_offset - used)
        if step is None:
            break
        s, keep, n_keep = step
        trial, s, newly_frozen = _move_without_squeezing(x, cloud, cells, reference, s,
                                                        keep, n_keep)
        frozen[newly_frozen] = True
        if s == 0.0:
            break
        x, used, moves = trial, used + abs(s), moves + 1
        volume = float(np.abs(signed_measure(x, cells)).sum())
    capped = used >= max_offset * (1 - 1e-12) and abs(target - volume) > tolerance * abs(target)
    return x, Recovery(moved=volume - before, before=before, after=volume, offset=used,
                       iterations=moves, capped=capped, frozen=int(frozen.sum()))


def _limited_step(cloud, nodes, normals, weight, allowed, error, budget):
    """The common move s (in units of h) that makes up ``error`` to first order, capped."""
    pick = allowed[nodes] & (weight > 0)
    if not pick.any():
        return None
    keep, n_keep = nodes[pick], normals[pick]
    rate = float((weight[pick] * cloud.h[keep]).sum())   # dV/ds for moves of s * h_i
    if rate <= 0:
        return None
    s = float(np.clip(error / rate, -budget, budget))
    return s, keep, n_keep


def _move_without_squeezing(x, cloud, cells, reference, s, keep, n_keep, rounds=32):
    """Move ``keep`` by ``s h`` along ``n_keep``, leaving out the particles of cells the
    move would squeeze; returns the positions, the move made and the frozen particles.

    Freezing only the offending particles (not scaling the whole move) keeps one sliver
    at a splash from stopping the recovery everywhere else. The caller's next iteration
    redistributes what the frozen particles did not move.
    """
    active = np.ones(keep.size, dtype=bool)
    frozen = np.empty(0, dtype=np.int64)
    for _ in range(rounds):
        trial = x.copy()
        trial[keep[active]] += s * cloud.h[keep[active], None] * n_keep[active]
        bad = _squeezed(trial, cells, reference, cloud.h)
        if not bad.any():
            return trial, s, frozen
        culprits = np.intersect1d(cells[bad].ravel(), keep[active])
        frozen = np.union1d(frozen, culprits)
        active &= ~np.isin(keep, culprits)
        if not active.any():
            break
    return x, 0.0, frozen
