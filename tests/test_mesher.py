"""Alpha shape, boundaries and bad input (Sections 2.1 and 5 of the paper)."""

import warnings

import dolfinx
import numpy as np
import pytest
import scipy.spatial
import ufl
from mpi4py import MPI

from pfem_dolfinx import (Kind, ParticleCloud, RemeshSettings, alpha_shape, compat,
                          create_fem_mesh, delaunay, geometry, mesher)
from pfem_dolfinx.mesher import FlatSimplexWarning, circumradius_and_measure, filter_simplices
from pfem_dolfinx.volume import free_surface_normals


def _measure(cloud, shape):
    return circumradius_and_measure(cloud.x, shape.cells)[1].sum()


@pytest.mark.parametrize("jitter", [0.0, 0.2])
def test_square_area_within_one_layer(jitter):
    h = 0.05
    cloud = geometry.box([0, 0], [1, 1], h, jitter=jitter, seed=3)
    shape = alpha_shape(cloud, RemeshSettings(alpha=1.4))
    assert abs(_measure(cloud, shape) - 1.0) < 4 * h * 1.0
    assert len(shape.isolated) == 0


def test_cube_volume_within_one_layer():
    h = 0.1
    cloud = geometry.box([0, 0, 0], [1, 1, 1], h, jitter=0.1, seed=5)
    shape = alpha_shape(cloud, RemeshSettings(alpha=1.4))
    assert abs(_measure(cloud, shape) - 1.0) < 6 * h
    assert shape.cells.shape[1] == 4 and len(shape.isolated) == 0


def test_hole_is_kept_open():
    h, radius = 0.04, 0.25
    full = geometry.box([0, 0], [1, 1], h, jitter=0.1, seed=2)
    outside = np.linalg.norm(full.x - 0.5, axis=1) > radius
    cloud = full.subset(np.flatnonzero(outside))
    shape = alpha_shape(cloud)
    centroids = cloud.x[shape.cells].mean(axis=1)
    assert (np.linalg.norm(centroids - 0.5, axis=1) > radius - h).all()
    expected = 1 - np.pi * radius**2
    assert abs(_measure(cloud, shape) - expected) < (4 + 2 * np.pi * radius) * h
    # The rim of the hole is free surface.
    rim = np.linalg.norm(cloud.x[shape.free_surface] - 0.5, axis=1) < radius + h
    assert rim.sum() > 2 * np.pi * radius / h * 0.8


def test_far_droplets_are_isolated(column_in_tank):
    cloud = column_in_tank
    shape = alpha_shape(cloud)
    assert shape.isolated.tolist() == [cloud.n - 2, cloud.n - 1]
    assert not shape.in_mesh[shape.isolated].any()


def test_free_surface_is_the_open_boundary(column_in_tank):
    cloud = column_in_tank
    h = 0.02
    shape = alpha_shape(cloud)
    fs = cloud.x[shape.free_surface]
    assert (cloud.kind[shape.free_surface] == Kind.FLUID).all()
    # Top or right side of the column, never along the wetted walls' interior.
    assert ((fs[:, 1] > 0.5 - 1.5 * h) | (fs[:, 0] > 0.3 - 1.5 * h)).all()
    top = (cloud.kind == Kind.FLUID) & (cloud.x[:, 1] > 0.5 - 0.3 * h) & (cloud.x[:, 0] < 0.6)
    assert set(np.flatnonzero(top)) <= set(shape.free_surface.tolist())
    # Facets on the wall are boundary but not free surface.
    wall_facets = (cloud.kind[shape.boundary_facets] == Kind.WALL).all(axis=1)
    assert wall_facets.any()
    assert len(shape.free_surface_facets) == (~wall_facets).sum()


def test_wall_or_body_only_simplex_is_never_fluid():
    h = 0.05
    fluid = geometry.box([h, h], [0.9, 0.9], h, jitter=0.1, seed=4)
    body = geometry.box([0.4, 0.4], [0.6, 0.6], h, kind=Kind.RIGID, body=1)
    keep = ~((np.abs(fluid.x - 0.5) < 0.1 + 0.5 * h).all(axis=1))
    walls = geometry.tank([1.0, 1.2], h, layers=3, body=0)
    cloud = ParticleCloud.concatenate([fluid.subset(np.flatnonzero(keep)), body, walls])
    shape = alpha_shape(cloud)
    assert (cloud.kind[shape.cells] == Kind.FLUID).any(axis=1).all()
    inside_body = (np.abs(cloud.x[shape.cells].mean(axis=1) - 0.5) < 0.1 - 0.2 * h).all(axis=1)
    assert not inside_body.any()
    for cells in (shape.cells, shape.solid_cells):
        owner = cloud.body[cells] * 8 + cloud.kind[cells]
        one_solid = (owner == owner[:, :1]).all(axis=1) & (cloud.kind[cells] != Kind.FLUID).all(axis=1)
        assert not one_solid.any()


def test_per_particle_h_decides_locally():
    # Two blocks with spacings 0.05 and 0.1: each must mesh with its own h.
    fine = geometry.box([0, 0], [0.5, 0.5], 0.05, jitter=0.1, seed=1)
    coarse = geometry.box([1.0, 0], [2.0, 1.0], 0.1, jitter=0.1, seed=2)
    cloud = ParticleCloud.concatenate([fine, coarse])
    shape = alpha_shape(cloud)
    area = _measure(cloud, shape)
    assert abs(area - 1.25) < 0.05 * 2 + 0.1 * 4
    gap = cloud.x[shape.cells].mean(axis=1)[:, 0]
    assert not ((gap > 0.55) & (gap < 0.95)).any()


def test_triangle_backend_gives_the_same_triangles():
    pytest.importorskip("triangle")
    x = np.random.default_rng(7).random((3000, 2))
    a, _ = delaunay(x, "qhull")
    b, nb = delaunay(x, "triangle")
    rows = lambda s: set(map(tuple, np.sort(s, axis=1)))
    assert rows(a) == rows(b)
    facet_a = set(b[0]) - {b[0, 0]}
    assert facet_a <= set(b[nb[0, 0]]) or nb[0, 0] < 0


@pytest.mark.parametrize("shift", [[0.0, 1e6], [1e6, 1e6]], ids=["northing", "both"])
def test_a_cloud_far_from_the_origin_gets_the_cells_it_gets_at_the_origin(shift):
    # Before, Qhull took the raw coordinates: at 1e6 m the digits that tell particles
    # 0.04 m apart were rounded away (72 false duplicates in the fuzz cloud, a cell
    # lost at 1e5 m). Jittered, so that no cocircular tie is left to the rounding.
    h = 0.04
    cloud = ParticleCloud.concatenate([geometry.box([h, h], [0.3, 0.3], h, jitter=0.2, seed=2),
                                       geometry.tank([0.5, 0.4], h, layers=2)])
    far = cloud.copy()
    far.x += shift
    settings, up = RemeshSettings(backend="qhull"), np.array([0.0, 1.0])
    near_shape, far_shape = alpha_shape(cloud, settings, up), alpha_shape(far, settings, up)
    rows = lambda s: sorted(map(tuple, np.sort(s, axis=1).tolist()))
    assert len(near_shape.cells) >= 100
    assert rows(far_shape.cells) == rows(near_shape.cells)
    assert rows(far_shape.boundary_facets) == rows(near_shape.boundary_facets)
    assert np.array_equal(np.sort(far_shape.free_surface), np.sort(near_shape.free_surface))
    # The Delaunay of the jittered water too (the tank's lattice has cocircular ties),
    # and a cloud about the origin is meshed in its own coordinates: its cells are
    # those of Qhull itself.
    water = cloud.kind == Kind.FLUID
    assert rows(delaunay(far.x[water], "qhull")[0]) == rows(delaunay(cloud.x[water], "qhull")[0])
    lattice = geometry.box([-0.5, -0.5], [0.5, 0.5], 0.1)
    assert np.array_equal(delaunay(lattice.x, "qhull")[0],
                          scipy.spatial.Delaunay(lattice.x).simplices)


def _shallow_tank(gdim, h):
    """A shallow jittered pool in a tall tank: most wall particles are dry and far."""
    if gdim == 2:
        water = geometry.box([h, h], [0.6, 0.15], h, jitter=0.2, seed=3)
        walls = geometry.tank([0.6 + h, 1.0], h, layers=2)
    else:
        water = geometry.box([h, h, h], [0.3, 0.2, 0.1], h, jitter=0.2, seed=3)
        walls = geometry.tank([0.3 + h, 0.2 + h, 0.6], h, layers=2)
    drop = ParticleCloud([[0.2, 0.5] if gdim == 2 else [0.15, 0.12, 0.4]], h)   # flying
    cloud = ParticleCloud.concatenate([water, walls, drop])
    # Off the lattice, so that no cocircular tie is broken differently by the two
    # triangulations (they are then unique).
    cloud.x += 1e-3 * h * np.random.default_rng(1).standard_normal(cloud.x.shape)
    return cloud


@pytest.mark.parametrize("gdim, h", [(2, 0.02), (3, 0.04)])
def test_dry_walls_left_out_of_the_triangulation_change_nothing(gdim, h):
    from pfem_dolfinx.mesher import _possible_nodes, delaunay

    cloud = _shallow_tank(gdim, h)
    settings = RemeshSettings(backend="qhull", min_measure=None if gdim == 2 else 1e-3)
    used = _possible_nodes(cloud, settings)
    assert used is not None and used.size < 0.8 * cloud.n       # most dry walls are out
    assert set(np.flatnonzero(cloud.kind != Kind.WALL)) <= set(used.tolist())
    up = np.eye(gdim)[-1]
    reduced = alpha_shape(cloud, settings, up)
    full = filter_simplices(cloud, *delaunay(cloud.x, "qhull"), settings, up)
    rows = lambda s: set(map(tuple, np.sort(s, axis=1).tolist()))
    assert rows(reduced.cells) == rows(full.cells)
    assert rows(reduced.boundary_facets) == rows(full.boundary_facets)
    for name in ("free_surface", "isolated", "atmospheric"):
        assert np.array_equal(np.sort(getattr(reduced, name)), np.sort(getattr(full, name)))
    assert cloud.n - 1 in reduced.isolated


@pytest.mark.parametrize("x, message", [
    (np.array([[0.0, 0.0], [1.0, 0.0]]), "at least 3"),
    (np.array([[0.0, 0.0, 0.0], [1, 0, 0], [0, 1, 0]]), "at least 4"),
    (np.column_stack([np.linspace(0, 1, 10), 2 * np.linspace(0, 1, 10)]), "collinear"),
    (np.column_stack([np.random.default_rng(0).random((20, 2)), np.zeros(20)]), "coplanar"),
    (np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [1.0, 0.0]]), "duplicate"),
    (np.array([[0.0, 0.0], [1.0, 0.0], [np.nan, 1.0], [1.0, 1.0]]), "NaN or infinite"),
])
@pytest.mark.parametrize("backend", ["qhull", "auto"])
def test_bad_points_name_the_problem(x, message, backend):
    with pytest.raises(ValueError, match=message):
        delaunay(x, backend)


def test_duplicate_particles_in_a_cloud_are_reported():
    cloud = geometry.box([0, 0], [1, 1], 0.1)
    cloud.add(cloud.subset([17]))
    with pytest.raises(ValueError, match="particle 121 .* coincides with particle 17|particle 17 .* coincides with particle 121"):
        alpha_shape(cloud)


def test_duplicates_are_reported_by_the_cloud_numbers_when_dry_walls_are_left_out():
    cloud = _shallow_tank(3, 0.04)
    first = int(np.flatnonzero(cloud.kind == Kind.FLUID)[5])
    cloud.add(cloud.subset([first]))
    with pytest.raises(ValueError, match=f"particle {cloud.n - 1} .* coincides with particle "
                                         f"{first}|particle {first} .* coincides with particle "
                                         f"{cloud.n - 1}"):
        alpha_shape(cloud, RemeshSettings(min_measure=1e-3))


@pytest.mark.parametrize("kwargs, message", [
    (dict(alpha=0.0), "alpha must be a positive number"),
    (dict(alpha=-1.4), "alpha must be a positive number"),
    (dict(alpha=float("nan")), "alpha must be a positive number"),
    (dict(alpha=0.2), "outside"),
    (dict(min_measure=-1.0), "min_measure"),
    (dict(backend="cgal"), "backend must be one of"),
])
def test_bad_settings_name_the_problem(kwargs, message):
    with pytest.raises(ValueError, match=message):
        RemeshSettings(**kwargs)


def test_walls_wetted_only_by_the_free_surface_are_atmospheric():
    # One fluid particle resting on a floor: nothing but p = 0 can fix the pressure of
    # the floor nodes under it.
    h = 0.1
    floor = geometry.wall([[0, 0], [1, 0]], h, layers=2)
    drop = ParticleCloud([[0.5, 0.09]], h)
    cloud = ParticleCloud.concatenate([floor, drop])
    shape = alpha_shape(cloud, up=(0, 1))
    assert len(shape.cells) >= 1
    wetted = np.unique(shape.cells)
    assert set(wetted.tolist()) <= set(shape.atmospheric.tolist())
    # In a pool the floor under interior water is not atmospheric.
    pool = ParticleCloud.concatenate([geometry.tank([1.0, 0.6], h, layers=2),
                                      geometry.box([h, h], [0.9, 0.4], h)])
    shape = alpha_shape(pool, up=(0, 1))
    floor_nodes = np.flatnonzero((pool.kind == Kind.WALL) & np.isclose(pool.x[:, 1], 0)
                                 & (pool.x[:, 0] > 0.15) & (pool.x[:, 0] < 0.85))
    assert not set(floor_nodes.tolist()) & set(shape.atmospheric.tolist())


# -- flat simplices: cracks inside the fluid, boundary on its edge -------------------------
def _column_3d(jitter):
    """The 3-D demo's column (5 x 4 x 10 particles, h from the walls it stands against)
    in its tank, open at x = a and at the top."""
    h, a = 0.02, 0.1
    column = geometry.box([h, h, h], [a, a - h, 2 * a], h, jitter=jitter, seed=0)
    walls = geometry.tank([4 * a, a, 3 * a], h, layers=2, body=0)
    return ParticleCloud.concatenate([column, walls]), h, a


def _depth(cloud, nodes, h, a):
    """How far (in h) inside the column a particle is from its top and its open side."""
    x = cloud.x[nodes]
    return np.minimum(a - x[:, 0], 2 * a - x[:, 2]) / h


@pytest.mark.filterwarnings("ignore::pfem_dolfinx.mesher.FlatSimplexWarning")
def test_exact_3d_lattice_has_free_surface_only_on_the_real_surface():
    # Qhull splits every cube of an exact lattice with flat tetrahedra (eight
    # cospherical corners); those dropped inside the water must not open it.
    exact, h, a = _column_3d(0.0)
    jittered, _, _ = _column_3d(0.1)
    settings = RemeshSettings(alpha=1.4, min_measure=1e-3)
    shape = alpha_shape(exact, settings)
    reference = alpha_shape(jittered, settings)
    fluid = np.flatnonzero(exact.kind == Kind.FLUID)
    depth = _depth(exact, fluid, h, a)
    surface = set(fluid[depth < 0.01].tolist())          # the top and the open side
    assert set(shape.free_surface.tolist()) == surface
    assert abs(len(shape.free_surface) - len(reference.free_surface)) <= 0.1 * len(surface)
    assert len(shape.isolated) == 0
    volume = circumradius_and_measure(exact.x, shape.cells)[1].sum()
    assert volume == pytest.approx(circumradius_and_measure(jittered.x, reference.cells)[1].sum(),
                                   rel=0.05)
    # The free-surface facets are facets of cells (volume recovery needs their owners).
    nodes, _, weights = free_surface_normals(exact.x, shape.free_surface_facets, shape.cells)
    assert set(nodes.tolist()) >= surface and (weights > 0).any()
    # With the up direction (as the solver calls it) the dry wedges at the wall are
    # dropped too; a flat tetrahedron next to one opens, so a few wall particles one
    # spacing inside become free surface, never deeper ones.
    shape = alpha_shape(exact, settings, up=(0, 0, 1))
    assert set(shape.free_surface.tolist()) >= surface
    assert (_depth(exact, shape.free_surface, h, a) < 1.01).all()
    assert len(shape.free_surface) <= len(surface) + 0.1 * len(surface)


def test_exact_3d_lattice_makes_a_working_fem_mesh(comm):
    exact, _, _ = _column_3d(0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FlatSimplexWarning)
        shape = alpha_shape(exact, RemeshSettings(min_measure=1e-3)) if comm.rank == 0 else None
    fm = create_fem_mesh(comm, exact, shape)
    one = compat.form(dolfinx.fem.Constant(fm.mesh, 1.0) * ufl.dx(domain=fm.mesh))
    volume = comm.allreduce(dolfinx.fem.assemble_scalar(one), op=MPI.SUM)
    expected = comm.bcast(None if shape is None else
                          circumradius_and_measure(exact.x, shape.cells)[1].sum(), root=0)
    assert volume == pytest.approx(expected, rel=1e-12)
    u = dolfinx.fem.Function(fm.V)
    u.interpolate(lambda x: x[2])
    values = np.zeros(exact.n)
    fm.from_function(u, values)
    assert np.abs(values[fm.particles] - exact.x[fm.particles, 2]).max() < 1e-12


def test_many_flat_simplices_warn_once(monkeypatch):
    monkeypatch.setattr(mesher, "_flat_warning_given", False)
    exact = _column_3d(0.0)[0]
    with warnings.catch_warnings():
        warnings.simplefilter("error", FlatSimplexWarning)
        alpha_shape(_column_3d(0.1)[0])                     # jittered: no warning
        alpha_shape(exact)                                  # ties broken: no flat cell
    # Qhull's own Delaunay of the exact lattice fills its ties with flat cells.
    tri = scipy.spatial.Delaunay(exact.x)
    simplices, neighbors = tri.simplices.astype(np.int64), tri.neighbors.astype(np.int64)
    with pytest.warns(FlatSimplexWarning, match=r"\d+ of the \d+ Delaunay simplices with a fluid node"):
        filter_simplices(exact, simplices, neighbors, RemeshSettings())
    with warnings.catch_warnings():
        warnings.simplefilter("error", FlatSimplexWarning)
        filter_simplices(exact, simplices, neighbors, RemeshSettings())   # once


def test_3d_lattice_ties_make_no_flat_cell_and_generic_points_the_delaunay_cells():
    exact = _column_3d(0.0)[0]
    simplices, neighbors = delaunay(exact.x)
    measure = circumradius_and_measure(exact.x, simplices)[1]
    assert measure.min() > 0.1 * 0.02**3                     # a lattice cube's 1/6 is 0.17
    assert measure.sum() == pytest.approx(scipy.spatial.ConvexHull(exact.x).volume, rel=1e-12)
    for i in range(0, len(simplices), 13):                   # neighbour k lies opposite k
        for k in range(4):
            if neighbors[i, k] >= 0:
                assert set(np.delete(simplices[i], k)) <= set(simplices[neighbors[i, k]])
    x = np.random.default_rng(3).random((2000, 3))
    rows = lambda s: set(map(tuple, np.sort(s, axis=1).tolist()))
    assert rows(delaunay(x)[0]) == rows(scipy.spatial.Delaunay(x).simplices)


def _neighbors(simplices):
    """Delaunay-style neighbours (opposite vertex k, -1 on the outside) by facet matching."""
    nb = np.full(simplices.shape, -1, dtype=np.int64)
    owner = {}
    for i, cell in enumerate(simplices):
        for k in range(cell.size):
            key = tuple(sorted(np.delete(cell, k)))
            if key in owner:
                j, m = owner.pop(key)
                nb[i, k], nb[j, m] = j, i
            else:
                owner[key] = (i, k)
    return nb


def _flat_triangle(below):
    """A flat triangle A B C (B the midpoint of AC) under two triangles A B D, B C D, and
    a triangle A C E below it (``below`` its apex, None for no triangle: the hull)."""
    x = [[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [1.0, 1.0]] + ([below] if below else [])
    simplices = [[0, 1, 2], [0, 1, 3], [1, 2, 3]] + ([[0, 2, 4]] if below else [])
    cloud = ParticleCloud(np.array(x), 1.0)
    simplices = np.array(simplices, dtype=np.int64)
    return cloud, simplices, _neighbors(simplices)


@pytest.mark.filterwarnings("ignore::pfem_dolfinx.mesher.FlatSimplexWarning")
def test_enclosed_flat_triangle_is_no_boundary():
    cloud, simplices, neighbors = _flat_triangle([1.0, -1.0])
    shape = filter_simplices(cloud, simplices, neighbors, RemeshSettings())
    assert len(shape.cells) == 3                            # the flat one is not a cell
    assert shape.free_surface.tolist() == [0, 2, 3, 4]      # B, inside, is not
    assert len(shape.boundary_facets) == 4 and len(shape.isolated) == 0


@pytest.mark.filterwarnings("ignore::pfem_dolfinx.mesher.FlatSimplexWarning")
@pytest.mark.parametrize("below", [[1.0, -3.0], None], ids=["big-neighbour", "hull"])
def test_flat_triangle_touching_the_outside_opens_the_boundary(below):
    # Below the flat triangle: a triangle too big for the alpha shape, or nothing.
    cloud, simplices, neighbors = _flat_triangle(below)
    shape = filter_simplices(cloud, simplices, neighbors, RemeshSettings())
    assert len(shape.cells) == 2
    assert shape.free_surface.tolist() == [0, 1, 2, 3]
    edges = set(map(tuple, np.sort(shape.boundary_facets, axis=1).tolist()))
    assert edges == {(0, 1), (1, 2), (0, 3), (2, 3)}


@pytest.mark.filterwarnings("ignore::pfem_dolfinx.mesher.FlatSimplexWarning")
@pytest.mark.parametrize("close_cracks", [True, False])
def test_an_enclosed_flat_triangle_closes_its_crack_as_a_cell(close_cracks):
    # B 1e-7 above the line AC: the triangle A B C is flat (area 1e-7, below
    # min_measure h^2 = 1e-6) but not degenerate; enclosed by the water it is kept as a
    # cell, so the pressure acts across it (RemeshSettings.close_cracks).
    cloud, simplices, neighbors = _flat_triangle([1.0, -1.0])
    cloud.x[1, 1] = 1e-7
    shape = filter_simplices(cloud, simplices, neighbors, RemeshSettings(close_cracks=close_cracks))
    assert len(shape.cells) == (4 if close_cracks else 3)
    assert shape.free_surface.tolist() == [0, 2, 3, 4]      # B is inside either way
    assert len(shape.boundary_facets) == 4


@pytest.mark.filterwarnings("ignore::pfem_dolfinx.mesher.FlatSimplexWarning")
def test_a_flat_triangle_at_the_free_surface_is_no_cell():
    cloud, simplices, neighbors = _flat_triangle(None)
    cloud.x[1, 1] = 1e-7
    shape = filter_simplices(cloud, simplices, neighbors, RemeshSettings())
    assert len(shape.cells) == 2                            # it is the boundary, not a crack


def test_close_cracks_must_be_true_or_false():
    with pytest.raises(ValueError, match="close_cracks must be"):
        RemeshSettings(close_cracks="no")


def test_3d_ties_at_a_wall_do_not_change_with_a_particle_added_far_from_it():
    # The lift that breaks the wall lattice's cospherical ties was a function of the
    # position relative to the cloud's centre and mean spacing: a particle inserted in
    # the water re-split wall squares far from it, the contact cells on them passed or
    # failed the alpha test the other way, and a gmsh box of water at rest gained 4 %
    # of its volume in a step and moved. Delaunay is local: so must the tie-break be.
    h = 0.04
    water = geometry.box([h, h, h], [0.32, 0.24, 0.2], h, jitter=0.25, seed=5)
    cloud = ParticleCloud.concatenate([water, geometry.tank([0.36, 0.28, 0.32], h, layers=2)])
    centre = np.array([0.18, 0.14, 0.11])
    added = cloud.copy()
    added.add(ParticleCloud(centre[None, :] + 0.1 * h, h))
    rows = lambda c, s: {tuple(sorted(map(tuple, np.round(c.x[k], 9).tolist())))
                         for k in s.cells if np.linalg.norm(c.x[k] - centre, axis=1).min() > 3 * h}
    settings, up = RemeshSettings(), np.array([0.0, 0.0, 1.0])
    before, after = rows(cloud, alpha_shape(cloud, settings, up)), rows(added, alpha_shape(added, settings, up))
    assert len(before) > 1000
    assert after == before
