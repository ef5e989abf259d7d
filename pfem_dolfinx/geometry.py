"""Particle clouds that fill simple shapes: boxes, polygons, walls and gmsh geometries.

All functions return a :class:`~pfem_dolfinx.particles.ParticleCloud` whose particles
carry the spacing ``h`` they were made with, which the alpha shape later measures
simplices against. Combine them with :meth:`ParticleCloud.concatenate`.

:func:`wall` and :func:`tank` also set the wall normal of every particle (pointing into
the fluid side; every layer carries the normal of the surface) and, with ``slip=True``,
the slip flag. Where a wall turns, its particles get the normalised average of the
normals of the faces that meet there; a gentle bend (a curve given as a polyline, up to
``slip_bend`` degrees) still slips along it, a corner (a sharper turn, a tank's
corners, a 3-D edge) has no single wall direction and is never slip.
"""

from __future__ import annotations

import math
import os
import warnings

import numpy as np

from .checks import is_real
from .particles import Kind, ParticleCloud
from .walls import SLIP_BEND_MAX

__all__ = ["box", "polygon", "wall", "tank", "gmsh_nodes", "from_gmsh", "CornerSlipWarning",
           "SLIP_BEND"]


#: The sharpest turn of a slip wall's polyline, in degrees, at which its particle still
#: slips (:func:`wall`): a curve's bends slip, a tank's corners do not.
SLIP_BEND = SLIP_BEND_MAX


class CornerSlipWarning(UserWarning):
    """``wall(..., slip=True)`` left half or more of its particles no-slip: they are
    corners, vertices where the polyline turns by more than ``slip_bend``."""

# Qhull (scipy's Delaunay) and Triangle number the points of a triangulation with
# int32: a cloud of more points cannot be meshed at all.
_MOST_PARTICLES = 2**31 - 1


def _number(value):
    """``value`` as a Python float when it is one real number (numpy's too), else None."""
    if isinstance(value, np.ndarray) and value.ndim == 0:
        value = value[()]
    return float(value) if is_real(value) else None


def _spacing_check(h: float) -> float:
    number = _number(h)
    if number is None:
        raise ValueError(f"particle spacing h must be a positive number, got {h!r} "
                         f"({type(h).__name__})")
    if not (np.isfinite(number) and number > 0):
        raise ValueError(f"particle spacing h must be positive, got {number!r}")
    return number


def _layers_check(what: str, layers) -> int:
    """``layers`` as an int: a whole number >= 1 (1.5 was cut to 1, True taken as 1)."""
    number = _number(layers)
    if number is None or not (math.isfinite(number) and number == int(number) and number >= 1):
        raise ValueError(f"{what} needs a whole number of layers >= 1, got {layers!r}")
    return int(number)


def _jitter_check(jitter) -> float:
    """``jitter`` as a float in [0, 0.5): at half the spacing two neighbours, each moved
    towards the other, may land on one point (a duplicate the mesher refuses)."""
    number = _number(jitter)
    if number is None or not 0 <= number < 0.5:
        raise ValueError(f"box jitter must be a number in [0, 0.5) (a fraction of h), got "
                         f"{jitter!r}")
    return number


def _memory_bytes():
    """The machine's physical memory in bytes, None where the system does not say."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, OSError, ValueError):
        return None


def _count_check(what: str, count, h: float, gdim: int) -> None:
    """Refuse a shape of more particles than can be meshed or held, before any array of
    them is made (a box of 1e14 lattice points failed in numpy, or the system killed
    the process).

    Args:
        count: how many particles (or lattice points) the shape would make; a float
            when it is too large to say exactly.
    """
    said = f"{count:,}" if isinstance(count, int) else "over 1e308"
    if count > _MOST_PARTICLES:
        raise ValueError(f"{what} at h = {h:g} would make {said} particles, more than the "
                         f"{_MOST_PARTICLES:,} that Qhull and Triangle can number (int32): "
                         "take a larger h or a smaller shape")
    # The cloud's own arrays: x, v and normal of gdim floats, p, h, mass and work,
    # kind and slip of a byte, body and material of four.
    need = count * (8 * (3 * gdim + 4) + 10)
    memory = _memory_bytes()
    if memory is not None and need > memory:
        raise ValueError(f"{what} at h = {h:g} would make {said} particles, whose arrays "
                         f"alone take {need / 1e9:.3g} GB, more than this machine's "
                         f"{memory / 1e9:.3g} GB of memory: take a larger h or a smaller shape")


def _vertices_check(what: str, vertices, closed: bool, least: int) -> np.ndarray:
    """An ``(m, 2)`` array of finite vertices, no two consecutive ones the same; a closed
    outline also encloses an area and does not cross itself."""
    vertices = np.asarray(vertices, dtype=float)
    if vertices.ndim == 2 and vertices.shape[1] == 3:
        raise ValueError(f"{what} is 2-D only (its vertices are an (n, 2) array), got 3-D "
                         f"points: in 3-D use geometry.tank, or a ParticleCloud of wall "
                         f"particles (kind=Kind.WALL) with their normals")
    if vertices.ndim != 2 or vertices.shape[1] != 2 or len(vertices) < least:
        raise ValueError(f"{what} needs at least {least} points as an (n, 2) array")
    if not np.isfinite(vertices).all():
        i = int(np.flatnonzero(~np.isfinite(vertices).all(axis=1))[0])
        raise ValueError(f"{what} point {i} is not finite: {vertices[i].tolist()}")
    ends = np.vstack([vertices, vertices[:1]]) if closed else vertices
    length = np.linalg.norm(np.diff(ends, axis=0), axis=1)
    if (length == 0).any():
        i = int(np.flatnonzero(length == 0)[0])
        raise ValueError(f"{what} points {i} and {(i + 1) % len(vertices)} coincide: "
                         "give each vertex once")
    if closed:
        crossing = _self_crossing(vertices)
        if crossing is not None:
            # A crossing outline (a bow tie) has no inside and outside: filled even-odd
            # it would be two pieces, and a wall along it has normals on both sides.
            raise ValueError(f"{what} crosses itself: edges {crossing[0]} and {crossing[1]} "
                             "meet; give the outline of a simple polygon")
        x, y = vertices.T
        area = 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
        if abs(area) <= 1e-12 * float(length.max()) ** 2:
            raise ValueError(f"{what} encloses no area: its points are collinear")
    return vertices


def _self_crossing(vertices: np.ndarray):
    """The first pair of non-adjacent edges (i, j) of a closed outline that touch, or None."""
    a = vertices
    b = np.roll(vertices, -1, axis=0)
    m = len(a)

    def side(p, q, r):      # orientation of r against the line p -> q, for all pairs
        return np.sign((q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1])
                       - (q[..., 1] - p[..., 1]) * (r[..., 0] - p[..., 0]))

    def within(p, q, r):    # r, collinear with p q, lies on the segment
        return ((np.minimum(p, q) <= r) & (r <= np.maximum(p, q))).all(axis=-1)

    A, B = a[:, None], b[:, None]
    C, D = a[None, :], b[None, :]
    d1, d2 = side(A, B, C), side(A, B, D)
    d3, d4 = side(C, D, A), side(C, D, B)
    touch = (d1 * d2 < 0) & (d3 * d4 < 0)
    touch |= (d1 == 0) & within(A, B, C)
    touch |= (d2 == 0) & within(A, B, D)
    touch |= (d3 == 0) & within(C, D, A)
    touch |= (d4 == 0) & within(C, D, B)
    i, j = np.meshgrid(np.arange(m), np.arange(m), indexing="ij")
    gap = (j - i) % m
    touch &= (i < j) & (gap != 1) & (gap != m - 1)     # adjacent edges share a vertex
    pairs = np.argwhere(touch)
    return tuple(int(k) for k in pairs[0]) if len(pairs) else None


def _lattice(lower, upper, h, what: str = "box") -> np.ndarray:
    """Points of a lattice that fits the box exactly, spacing as close to h as it can.

    ``what`` names the shape in the error of a lattice too large to make.
    """
    counts = _lattice_counts(lower, upper, h, what)
    _count_check(what, math.prod(counts), h, len(counts))
    axes = []
    for lo, hi, count in zip(lower, upper, counts):
        axes.append(np.linspace(lo, hi, count))
    grids = np.meshgrid(*axes, indexing="ij")
    return np.column_stack([g.ravel() for g in grids])


def _lattice_counts(lower, upper, h, what: str) -> list[int]:
    """Points per axis of the lattice of :func:`_lattice`, at least 2."""
    with np.errstate(over="ignore"):
        steps = (np.asarray(upper, dtype=float) - lower) / h
    if not np.isfinite(steps).all():        # a span over h beyond the floats
        _count_check(what, math.inf, h, len(steps))
    return [max(int(round(s)), 1) + 1 for s in steps]


def _jittered(x, h, jitter, seed):
    if not (seed is None or (isinstance(seed, (int, np.integer)) and not isinstance(seed, bool)
                             and seed >= 0)):
        # numpy's own error ("expected non-negative integer", or a TypeError) did not
        # name the argument.
        raise ValueError(f"box: seed must be an integer >= 0 (or None, a fresh draw on each "
                         f"call and rank), got {seed!r}")
    if jitter:
        rng = np.random.default_rng(seed)
        x = x + rng.uniform(-jitter * h, jitter * h, size=x.shape)
    return x


def box(lower, upper, h, kind=Kind.FLUID, body=-1, jitter=0.0, seed=0,
        material=0) -> ParticleCloud:
    """Particles on a regular lattice filling the box ``[lower, upper]`` (2-D or 3-D).

    The lattice fits the box exactly: along each axis the spacing is the span over the
    nearest whole number of h (at least one), so a span that is not a multiple of h
    gives a spacing off h there (0.02 m at h = 0.04 m: two planes 0.02 m apart), while
    every particle carries ``h``.

    Args:
        lower, upper: opposite corners.
        h: particle spacing.
        kind, body: what the particles are (fluid by default).
        jitter: random displacement as a fraction of h, in [0, 0.5) (0 for a clean
            lattice); a jittered cloud has no cospherical points, as in a real flow.
        seed: random seed of the jitter.
        material: the fluid the particles are (an index into ``FluidSettings.fluids``).
    """
    h = _spacing_check(h)
    jitter = _jitter_check(jitter)
    lower = np.asarray(lower, dtype=float)
    upper = np.asarray(upper, dtype=float)
    if lower.shape != upper.shape or lower.ndim != 1 or lower.size not in (2, 3):
        raise ValueError(f"box needs lower < upper in 2-D or 3-D, got {lower} and {upper}")
    if not (np.isfinite(lower).all() and np.isfinite(upper).all()):
        raise ValueError(f"box corners must be finite, got lower {lower.tolist()} and upper "
                         f"{upper.tolist()}")
    if not (upper > lower).all():
        raise ValueError(f"box needs lower < upper in 2-D or 3-D, got {lower} and {upper}")
    x = _jittered(_lattice(lower, upper, h), h, jitter, seed)
    return ParticleCloud(x, h, kind=kind, body=body, material=material)


def _segment_counts(vertices: np.ndarray, h: float, closed: bool) -> np.ndarray:
    """The points each segment of a polyline gets, its end left to the next: its length
    over h, rounded, at least 1 (floats, inf for a span beyond the floats). The one
    count of :func:`_polyline_points`, :func:`_polyline_normals` and the size checks."""
    ends = np.vstack([vertices, vertices[:1]]) if closed else vertices
    with np.errstate(over="ignore"):
        steps = np.linalg.norm(np.diff(ends, axis=0), axis=1) / h
    return np.maximum(np.round(steps), 1.0)


def _polyline_count(vertices: np.ndarray, h: float, closed: bool):
    """How many points :func:`_polyline_points` makes (a float when beyond the floats)."""
    counts = _segment_counts(vertices, h, closed)
    if not np.isfinite(counts).all():
        return math.inf
    return sum(int(c) for c in counts) + (0 if closed else 1)


def _polyline_points(vertices: np.ndarray, h: float, closed: bool) -> np.ndarray:
    ends = np.vstack([vertices, vertices[:1]]) if closed else vertices
    pieces = []
    counts = _segment_counts(vertices, h, closed).astype(int)
    for a, b, count in zip(ends[:-1], ends[1:], counts):
        pieces.append(a + np.outer(np.arange(count) / count, b - a))
    if not closed:
        pieces.append(ends[-1:])
    return np.vstack(pieces)


def polygon(vertices, h, kind=Kind.FLUID, body=-1, material=0) -> ParticleCloud:
    """Particles filling a simple 2-D polygon: its edges at spacing h, a lattice inside.

    Lattice points closer than h/2 to an edge are left out so that no two particles
    nearly coincide. ``material`` is the fluid they are, as in :func:`box`.
    """
    from matplotlib.path import Path

    h = _spacing_check(h)
    vertices = _vertices_check("polygon", vertices, closed=True, least=3)
    _count_check("polygon", _polyline_count(vertices, h, closed=True), h, 2)
    edge = _polyline_points(vertices, h, closed=True)
    inner = _lattice(vertices.min(axis=0), vertices.max(axis=0), h, "polygon")
    inner = inner[Path(vertices).contains_points(inner)]
    if inner.size:
        import scipy.spatial

        distance, _ = scipy.spatial.cKDTree(edge).query(inner)
        inner = inner[distance > 0.5 * h]
    return ParticleCloud(np.vstack([edge, inner]), h, kind=kind, body=body, material=material)


def _polyline_normals(vertices: np.ndarray, h: float, closed: bool = False,
                      slip_bend: float = 0.0):
    """Unit normals on the left of travel at the points of :func:`_polyline_points`.

    Returns ``(normal, corner)``: an interior vertex where the direction turns by more
    than ``slip_bend`` degrees is a corner; every interior vertex gets the normalised
    average of its two segments' normals (every vertex of a closed polyline is
    interior).
    """
    ends = np.vstack([vertices, vertices[:1]]) if closed else vertices
    step = np.diff(ends, axis=0)
    length = np.linalg.norm(step, axis=1)
    if (length == 0).any():
        raise ValueError(f"wall segment {int(np.argmin(length))} has zero length "
                         "(two consecutive points coincide)")
    tangent = step / length[:, None]
    left = np.column_stack([-tangent[:, 1], tangent[:, 0]])
    # Same point counts as _polyline_points, so the arrays line up point for point.
    counts = _segment_counts(vertices, h, closed).astype(int)
    normal = np.repeat(left, counts, axis=0)
    if not closed:
        normal = np.vstack([normal, left[-1:]])
    corner = np.zeros(len(normal), dtype=bool)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    for s, start in enumerate(starts):
        if s == 0 and not closed:
            continue
        average = left[s - 1] + left[s]
        size = np.linalg.norm(average)
        if size < 1e-12:
            raise ValueError(f"wall turns back on itself at point {s}: no fluid side there")
        normal[start] = average / size
        turn = np.degrees(np.arccos(np.clip(left[s - 1] @ left[s], -1.0, 1.0)))
        corner[start] = turn > slip_bend + 1e-9
    return normal, corner


def wall(points, h, layers=1, body=0, kind=Kind.WALL, slip=False,
         closed=False, slip_bend=SLIP_BEND) -> ParticleCloud:
    """Fixed particles along a 2-D polyline, ``layers`` deep, with their wall normals.

    The fluid side is the left of the direction of travel: walk a tank's walls with the
    fluid on your left (down the left wall, along the floor, up the right wall), an
    obstacle clockwise. Extra layers are laid on the right, behind the first.

    Args:
        points: ``(m, 2)`` polyline vertices, m >= 2.
        h: particle spacing.
        layers: number of particle layers.
        body, kind: the wall's id and kind.
        slip: mark the particles slip (only the normal velocity prescribed), except at
            corners, which have no single slip direction: the vertices where the
            polyline turns by more than ``slip_bend``. A :class:`CornerSlipWarning`
            says when that leaves half the wall or more no-slip.
        slip_bend: the sharpest turn, in degrees, at which a vertex of a slip wall
            still slips, along the average of its two segments' normals (a curve given
            as a polyline, a bowl, a cylinder). The wall's push there is that of its
            two segments, with the water's pressure on each, so water at rest in a
            slip bowl stays at rest (see the fluid solver's slip walls). Sharper
            vertices, a tank's corners, are held no-slip.
        closed: the polyline goes on from its last point back to its first: an obstacle
            standing in the fluid (walk it clockwise, so that the fluid is outside).
            Give each vertex once. Its layers lie inside, so it must be at least
            ``2 * layers * h`` across, or they meet.

    Every particle's ``normal`` is the unit normal on the fluid side, the same for every
    layer; a corner particle (all layers) gets the normalised average of its two
    segments' normals.
    """
    h = _spacing_check(h)
    kind = _wall_kind_check(kind)
    points = np.asarray(points, dtype=float)
    if closed and points.ndim == 2 and len(points) > 1 and np.allclose(points[0], points[-1]):
        raise ValueError("a closed wall gives each vertex once: its last point repeats the first")
    points = _vertices_check("closed wall" if closed else "wall", points, closed,
                             3 if closed else 2)
    layers = _layers_check("wall", layers)
    # Every layer is about as long as the first: refused before any is made.
    _count_check("wall", _polyline_count(points, h, closed) * layers, h, 2)
    slip_bend = _slip_bend_check(slip_bend)
    if closed:
        cloud = _closed_wall(points, h, layers, body, kind, bool(slip), slip_bend)
    else:
        line = _polyline_points(points, h, closed=False)
        normal, corner = _polyline_normals(points, h, slip_bend=slip_bend)
        # The layers are offset along the central-difference direction (at a corner it
        # weighs the two segments by their spacings): positions as they have always been.
        tangent = np.gradient(line, axis=0)
        tangent /= np.linalg.norm(tangent, axis=1)[:, None]
        right = np.column_stack([tangent[:, 1], -tangent[:, 0]])
        x = np.vstack([line + k * h * right for k in range(layers)])
        cloud = ParticleCloud(x, h, kind=kind, body=body, normal=np.tile(normal, (layers, 1)),
                              slip=np.tile(bool(slip) & ~corner, layers))
    if slip and 2 * int(cloud.slip.sum()) <= cloud.n:
        # Before bends slipped, a half circle of vertices h apart was all corners: 4 of
        # its 190 particles slipped (the open ends), and the bowl ran as a no-slip wall
        # without a word. A polyline that turns sharply at most vertices still does.
        warnings.warn(
            f"wall(..., slip=True): {cloud.n - int(cloud.slip.sum())} of its {cloud.n} "
            f"particles are corners (vertices where the polyline turns by more than "
            f"slip_bend = {slip_bend:g} degrees), which are never slip, so this wall is "
            "mostly no-slip; give the sharp vertices a few h apart (3 h: two thirds of "
            "the particles slip, on the straight pieces between them), or a larger "
            "slip_bend", CornerSlipWarning, stacklevel=2)
    return cloud


def _wall_kind_check(kind) -> Kind:
    """A wall's kind: any but fluid. ``wall(..., kind=Kind.FLUID)`` made fluid particles
    with wall normals, which moved with the water from the first step, without a word."""
    try:
        # Kind(True) is Kind.WALL: a flag in the wrong place (slip=True's) taken as one.
        value = None if isinstance(kind, (bool, np.bool_)) else Kind(kind)
    except (ValueError, TypeError):
        value = None
    if value is None or value == Kind.FLUID:
        got = ("Kind.FLUID: fluid particles along a line are geometry.polygon or "
               "geometry.box") if value == Kind.FLUID else repr(kind)
        raise ValueError(f"a wall's kind must be one of Kind.WALL, Kind.RIGID or Kind.BED, "
                         f"got {got}")
    return value


def _slip_bend_check(slip_bend) -> float:
    if not is_real(slip_bend):
        # float() took "20" and True (a string and slip=True's flag in the wrong place).
        raise ValueError(f"slip_bend must be an angle in degrees, got {slip_bend!r}")
    value = float(slip_bend)
    if not 0.0 <= value <= SLIP_BEND_MAX:
        # Each step holds a slip node whose wall facet is more than half this far off
        # its normal (it takes such a facet for a cut across a corner), so a larger
        # bound would slip nowhere more.
        raise ValueError(f"slip_bend must be between 0 and {SLIP_BEND_MAX:g} degrees, "
                         f"got {slip_bend!r}")
    return value


def _closed_wall(points, h, layers, body, kind, slip, slip_bend) -> ParticleCloud:
    """:func:`wall` of a closed polyline: each layer is the polyline moved k h inwards
    (to the right) and laid out again at spacing h, because the inner layers are
    shorter and offsetting the first layer's particles would stack them at the corners."""
    clouds = []
    for k in range(layers):
        vertices = _inset(points, k * h)
        normal, corner = _polyline_normals(vertices, h, closed=True, slip_bend=slip_bend)
        clouds.append(ParticleCloud(_polyline_points(vertices, h, closed=True), h, kind=kind,
                                    body=body, normal=normal, slip=slip & ~corner))
    return ParticleCloud.concatenate(clouds)


def _inset(vertices: np.ndarray, depth: float) -> np.ndarray:
    """A closed polyline with every segment moved ``depth`` to its right (mitred corners)."""
    if depth == 0:
        return vertices
    tangent = np.roll(vertices, -1, axis=0) - vertices
    tangent /= np.linalg.norm(tangent, axis=1)[:, None]
    right = np.column_stack([tangent[:, 1], -tangent[:, 0]])
    before = np.roll(right, 1, axis=0)               # the segment that ends at the vertex
    miter = (before + right) / (1.0 + np.einsum("ij,ij->i", before, right))[:, None]
    inset = vertices + depth * miter
    moved = np.roll(inset, -1, axis=0) - inset
    if (np.einsum("ij,ij->i", moved, tangent) <= 0).any():    # a segment turned round
        raise ValueError(f"the closed wall is too thin for its layers: a layer {depth:g} inside "
                         "it has no room (make it at least 2 * layers * h across)")
    return inset


def tank(size, h, layers=1, body=0, slip=False) -> ParticleCloud:
    """An open-topped rectangular tank of wall particles, 2-D ``(L, H)`` or 3-D ``(L, W, H)``.

    The inner faces are at 0 and ``size``; extra layers lie outside. The normals point
    into the tank; with ``slip=True`` every particle of a face is slip, the particles
    of the edges and corners (averaged normals) are not.
    """
    h = _spacing_check(h)
    size = np.asarray(size, dtype=float)
    if size.ndim != 1 or size.size not in (2, 3):
        raise ValueError(f"tank size must be (L, H) or (L, W, H), got {size}")
    if not (np.isfinite(size).all() and (size > 0).all()):
        # A negative length would turn the walls inside out: their normals would point
        # out of the tank and every fluid particle would start behind them.
        raise ValueError(f"tank size must be finite and positive, got {size.tolist()}")
    layers = _layers_check("tank", layers)
    if size.size == 2:
        length, height = size
        outline = np.array([[0, height], [0, 0], [length, 0], [length, height]])
        _count_check("tank", _polyline_count(outline, h, closed=False) * layers, h, 2)
        return wall(outline, h, layers, body, slip=slip)
    boxes = [(-k * h * np.ones(3), size + k * h * np.array([1, 1, 0])) for k in range(layers)]
    layer_counts = [_lattice_counts(lower, upper, h, "tank") for lower, upper in boxes]
    _count_check("tank", sum(_shell_size(counts) for counts in layer_counts), h, 3)
    points, normals, faces = [], [], []
    for (lower, upper), counts in zip(boxes, layer_counts):
        shell, at_lower, at_upper = _open_box_shell(lower, upper, counts)
        # Each face a point lies on adds its inward unit normal.
        points.append(shell)
        normals.append(at_lower.astype(float) - at_upper)
        faces.append((at_lower | at_upper).sum(axis=1))
    x, first = np.unique(np.vstack(points), axis=0, return_index=True)
    normal = np.vstack(normals)[first]
    normal /= np.linalg.norm(normal, axis=1)[:, None]
    flat = np.concatenate(faces)[first] == 1
    return ParticleCloud(x, h, kind=Kind.WALL, body=body, normal=normal, slip=bool(slip) & flat)


def _shell_size(counts) -> int:
    """Points of an open-topped box lattice's shell: the floor and the side rings above it."""
    nx, ny, nz = counts
    return nx * ny + (nz - 1) * (nx * ny - max(nx - 2, 0) * max(ny - 2, 0))


def _open_box_shell(lower, upper, counts):
    """The points of the box lattice on its floor and four sides (no lid), without
    making the lattice inside: a 3-D tank's layer has n^2 of its n^3 points.

    Returns:
        ``(points, at_lower, at_upper)``: the points, and per point and axis whether
        it lies on the face at ``lower`` or at ``upper`` (never at the top).
    """
    axes = [np.linspace(lo, hi, n) for lo, hi, n in zip(lower, upper, counts)]
    i, j = np.meshgrid(np.arange(counts[0]), np.arange(counts[1]), indexing="ij")
    i, j = i.ravel(), j.ravel()
    ring = (i == 0) | (i == counts[0] - 1) | (j == 0) | (j == counts[1] - 1)
    # The floor's whole plane, then the ring of the sides at each height above it.
    index = np.vstack([np.column_stack([i, j, np.zeros_like(i)])]
                      + [np.column_stack([i[ring], j[ring], np.full(ring.sum(), level)])
                         for level in range(1, counts[2])])
    points = np.column_stack([axes[d][index[:, d]] for d in range(3)])
    at_lower = index == 0
    at_upper = index == np.array(counts) - 1
    at_upper[:, 2] = False
    return points, at_lower, at_upper


def _gmsh_initialized(gmsh) -> bool:
    if hasattr(gmsh, "isInitialized"):
        return bool(gmsh.isInitialized())
    # gmsh 4.8 (Debian 12) has no isInitialized: an initialized gmsh lists at least
    # one model, a fresh one none, and a finalized one raises.
    try:
        return len(gmsh.model.list()) > 0
    except Exception:  # noqa: BLE001
        return False


def gmsh_nodes(build, h, dim, comm=None) -> np.ndarray:
    """Coordinates of the nodes of a gmsh mesh of size h (gmsh's mesh nodes become particles).

    Args:
        build: ``build(gmsh.model)`` adds the geometry (OCC or built-in kernel) and
            synchronises it.
        h: target mesh size, the particle spacing.
        dim: dimension of the mesh to generate (2 or 3).
        comm: if given, rank 0 runs gmsh and the nodes are broadcast, so every rank
            holds the same cloud.

    The mesh is of first order at size h, whatever ``build`` or an open gmsh session
    set (``Mesh.ElementOrder``, ``Mesh.MeshSizeFactor``; a session's own values are
    restored after): second-order nodes, or a size factor left at 0.5, gave a cloud
    at h / 2 spacing that carried the label h, and water at rest moved at
    0.11 sqrt(g H) without a word.

    Raises:
        ValueError: ``dim`` is not 2 or 3, or the geometry has nothing of dimension
            ``dim`` to mesh (a rectangle meshed as a volume gave coplanar nodes that
            fell as a film).
    """
    h = _spacing_check(h)
    if isinstance(dim, bool) or dim not in (2, 3):
        raise ValueError(f"gmsh_nodes: dim must be 2 or 3 (the dimension of the cloud), got {dim!r}")
    if comm is not None and comm.size > 1:
        # Rank 0 meshes; an error there is raised on every rank instead of leaving the
        # others waiting in the broadcast.
        result = None
        if comm.rank == 0:
            try:
                result = gmsh_nodes(build, h, dim)
            except Exception as err:  # noqa: BLE001 - re-raised below on every rank
                result = err
        result = comm.bcast(result, root=0)
        if isinstance(result, Exception):
            raise result
        return result
    import gmsh

    started = not _gmsh_initialized(gmsh)
    if started:
        try:
            gmsh.initialize(interruptible=False)  # gmsh >= 4.9: keep Python's SIGINT
        except TypeError:
            gmsh.initialize()
    options = {"General.Terminal": 0, "Mesh.MeshSizeMin": h, "Mesh.MeshSizeMax": h,
               "Mesh.MeshSizeFactor": 1.0, "Mesh.ElementOrder": 1}
    before = {name: gmsh.option.getNumber(name) for name in options}
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.add("pfem_dolfinx_cloud")
        build(gmsh.model)
        if not gmsh.model.getEntities(dim):
            raise ValueError(f"gmsh_nodes(dim={dim}): the geometry that build made has no "
                             f"{'surface' if dim == 2 else 'volume'} to mesh (entities of "
                             f"dimension {[d for d in range(4) if gmsh.model.getEntities(d)]}); "
                             f"a {dim}-D cloud is the nodes of a {dim}-D mesh")
        for name, value in options.items():
            gmsh.option.setNumber(name, value)
        gmsh.model.mesh.generate(dim)
        _, coords, _ = gmsh.model.mesh.getNodes()
    finally:
        if started:
            gmsh.finalize()
        else:   # the caller's session: its model list and options as they were
            if "pfem_dolfinx_cloud" in gmsh.model.list():
                gmsh.model.setCurrent("pfem_dolfinx_cloud")
                gmsh.model.remove()
            for name, value in before.items():
                gmsh.option.setNumber(name, value)
    coords = np.asarray(coords, dtype=float).reshape(-1, 3)
    _check_planar(coords, dim)
    return coords[:, :dim].copy()


def _check_planar(coords: np.ndarray, dim: int) -> None:
    """A 2-D cloud is the x and y of a geometry in the plane z = 0: refuse to drop the
    z of anything else (a sphere's surface became a disc of points, some doubled)."""
    if dim != 2 or coords.size == 0:
        return
    z = coords[:, 2]
    extent = float(np.ptp(coords[:, :2], axis=0).max(initial=0.0))
    if np.abs(z).max() > 1e-9 * max(extent, 1.0):
        raise ValueError(f"gmsh_nodes(dim=2) takes a geometry in the plane z = 0, but its "
                         f"nodes have z from {z.min():.4g} to {z.max():.4g}: for a 3-D "
                         f"shape use dim=3 (a 2-D mesh of it is its surface, not a 2-D cloud)")


def from_gmsh(build, h, dim, kind=Kind.FLUID, body=-1, comm=None, material=0) -> ParticleCloud:
    """A cloud of the nodes of a gmsh mesh, see :func:`gmsh_nodes`; ``material`` as in :func:`box`."""
    return ParticleCloud(gmsh_nodes(build, h, dim, comm), h, kind=kind, body=body,
                         material=material)
