"""Particle clouds that fill simple shapes: boxes, polygons, walls and gmsh geometries.

All functions return a :class:`~pfem_dolfinx.particles.ParticleCloud` whose particles
carry the spacing ``h`` they were made with, which the alpha shape later measures
simplices against. Combine them with :meth:`ParticleCloud.concatenate`.
"""

from __future__ import annotations

import numpy as np

from .particles import Kind, ParticleCloud

__all__ = ["box", "polygon", "wall", "tank", "gmsh_nodes", "from_gmsh"]


def _spacing_check(h: float) -> float:
    h = float(h)
    if not (np.isfinite(h) and h > 0):
        raise ValueError(f"particle spacing h must be positive, got {h!r}")
    return h


def _lattice(lower, upper, h) -> np.ndarray:
    """Points of a lattice that fits the box exactly, spacing as close to h as it can."""
    axes = []
    for lo, hi in zip(lower, upper):
        count = max(int(round((hi - lo) / h)), 1) + 1
        axes.append(np.linspace(lo, hi, count))
    grids = np.meshgrid(*axes, indexing="ij")
    return np.column_stack([g.ravel() for g in grids])


def _jittered(x, h, jitter, seed):
    if jitter:
        rng = np.random.default_rng(seed)
        x = x + rng.uniform(-jitter * h, jitter * h, size=x.shape)
    return x


def box(lower, upper, h, kind=Kind.FLUID, body=-1, jitter=0.0, seed=0) -> ParticleCloud:
    """Particles on a regular lattice filling the box ``[lower, upper]`` (2-D or 3-D).

    Args:
        lower, upper: opposite corners.
        h: particle spacing.
        kind, body: what the particles are (fluid by default).
        jitter: random displacement as a fraction of h (0 for a clean lattice); a
            jittered cloud has no cospherical points, as in a real flow.
        seed: random seed of the jitter.
    """
    h = _spacing_check(h)
    lower = np.asarray(lower, dtype=float)
    upper = np.asarray(upper, dtype=float)
    if lower.shape != upper.shape or lower.size not in (2, 3) or not (upper > lower).all():
        raise ValueError(f"box needs lower < upper in 2-D or 3-D, got {lower} and {upper}")
    x = _jittered(_lattice(lower, upper, h), h, jitter, seed)
    return ParticleCloud(x, h, kind=kind, body=body)


def _polyline_points(vertices: np.ndarray, h: float, closed: bool) -> np.ndarray:
    ends = np.vstack([vertices, vertices[:1]]) if closed else vertices
    pieces = []
    for a, b in zip(ends[:-1], ends[1:]):
        count = max(int(round(np.linalg.norm(b - a) / h)), 1)
        pieces.append(a + np.outer(np.arange(count) / count, b - a))
    if not closed:
        pieces.append(ends[-1:])
    return np.vstack(pieces)


def polygon(vertices, h, kind=Kind.FLUID, body=-1) -> ParticleCloud:
    """Particles filling a simple 2-D polygon: its edges at spacing h, a lattice inside.

    Lattice points closer than h/2 to an edge are left out so that no two particles
    nearly coincide.
    """
    from matplotlib.path import Path

    h = _spacing_check(h)
    vertices = np.asarray(vertices, dtype=float)
    if vertices.ndim != 2 or vertices.shape[1] != 2 or len(vertices) < 3:
        raise ValueError("polygon needs at least 3 vertices as an (n, 2) array")
    edge = _polyline_points(vertices, h, closed=True)
    inner = _lattice(vertices.min(axis=0), vertices.max(axis=0), h)
    inner = inner[Path(vertices).contains_points(inner)]
    if inner.size:
        import scipy.spatial

        distance, _ = scipy.spatial.cKDTree(edge).query(inner)
        inner = inner[distance > 0.5 * h]
    return ParticleCloud(np.vstack([edge, inner]), h, kind=kind, body=body)


def wall(points, h, layers=1, body=0, kind=Kind.WALL) -> ParticleCloud:
    """Fixed particles along a 2-D polyline, ``layers`` deep.

    Extra layers are laid on the right of the direction of travel: walk a tank's walls
    with the fluid on your left (down the left wall, along the floor, up the right wall).
    """
    h = _spacing_check(h)
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 2 or len(points) < 2:
        raise ValueError("wall needs at least 2 points as an (n, 2) array")
    if int(layers) < 1:
        raise ValueError(f"wall needs at least one layer, got {layers}")
    line = _polyline_points(points, h, closed=False)
    tangent = np.gradient(line, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1)[:, None]
    right = np.column_stack([tangent[:, 1], -tangent[:, 0]])
    x = np.vstack([line + k * h * right for k in range(int(layers))])
    return ParticleCloud(x, h, kind=kind, body=body)


def tank(size, h, layers=1, body=0) -> ParticleCloud:
    """An open-topped rectangular tank of wall particles, 2-D ``(L, H)`` or 3-D ``(L, W, H)``.

    The inner faces are at 0 and ``size``; extra layers lie outside.
    """
    h = _spacing_check(h)
    size = np.asarray(size, dtype=float)
    if size.size == 2:
        length, height = size
        return wall([[0, height], [0, 0], [length, 0], [length, height]], h, layers, body)
    if size.size != 3:
        raise ValueError(f"tank size must be (L, H) or (L, W, H), got {size}")
    pieces = []
    for k in range(int(layers)):
        lower = -k * h * np.ones(3)
        upper = size + k * h * np.array([1, 1, 0])
        shell = _lattice(lower, upper, h)
        on_side = np.isclose(shell[:, :2], lower[:2]) | np.isclose(shell[:, :2], upper[:2])
        on_floor = np.isclose(shell[:, 2], lower[2])
        pieces.append(shell[on_side.any(axis=1) | on_floor])
    return ParticleCloud(np.unique(np.vstack(pieces), axis=0), h, kind=Kind.WALL, body=body)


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
    """
    h = _spacing_check(h)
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
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.add("pfem_dolfinx_cloud")
        build(gmsh.model)
        gmsh.option.setNumber("Mesh.MeshSizeMin", h)
        gmsh.option.setNumber("Mesh.MeshSizeMax", h)
        gmsh.model.mesh.generate(dim)
        _, coords, _ = gmsh.model.mesh.getNodes()
        gmsh.model.remove()
    finally:
        if started:
            gmsh.finalize()
    return np.asarray(coords, dtype=float).reshape(-1, 3)[:, :dim].copy()


def from_gmsh(build, h, dim, kind=Kind.FLUID, body=-1, comm=None) -> ParticleCloud:
    """A cloud of the nodes of a gmsh mesh, see :func:`gmsh_nodes`."""
    return ParticleCloud(gmsh_nodes(build, h, dim, comm), h, kind=kind, body=body)
