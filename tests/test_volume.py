"""Volume recovery: free-surface normals, the move to a target measure, the dam break."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from pfem_dolfinx import Kind, ParticleCloud, RemeshSettings, alpha_shape, geometry
from pfem_dolfinx.fluid import FluidSettings
from pfem_dolfinx.mesher import circumradius_and_measure
from pfem_dolfinx.simulation import Simulation, TimeSettings
from pfem_dolfinx.volume import (free_surface_normals, recover_volume, signed_measure,
                                 time_to_inversion)


def _measure(x, cells):
    return circumradius_and_measure(x, cells)[1].sum()


def _disk(h=0.05, radius=0.5):
    lattice = geometry.box([-radius, -radius], [radius, radius], h, jitter=0.1, seed=2)
    inside = np.linalg.norm(lattice.x, axis=1) <= radius
    return ParticleCloud(lattice.x[inside], h)


@pytest.mark.parametrize("cloud", [
    geometry.box([0, 0], [1, 1], 0.05, jitter=0.1, seed=1),
    geometry.box([0, 0, 0], [1, 1, 1], 0.1, jitter=0.05, seed=1),
    _disk(),
], ids=["square", "cube", "disk"])
def test_normals_are_unit_and_point_outward(cloud):
    shape = alpha_shape(cloud)
    nodes, normals, weight = free_surface_normals(cloud.x, shape.free_surface_facets, shape.cells)
    centre = cloud.x.mean(axis=0)
    assert set(nodes.tolist()) == set(shape.free_surface.tolist())
    assert np.allclose(np.linalg.norm(normals, axis=1), 1.0)
    assert ((cloud.x[nodes] - centre) * normals).sum(axis=1).min() > 0


def test_disk_normals_are_radial():
    cloud = _disk()
    shape = alpha_shape(cloud)
    nodes, normals, weight = free_surface_normals(cloud.x, shape.free_surface_facets, shape.cells)
    radial = cloud.x[nodes] / np.linalg.norm(cloud.x[nodes], axis=1)[:, None]
    assert (normals * radial).sum(axis=1).mean() > 0.97
    assert weight.sum() == pytest.approx(np.pi, rel=0.05)


def test_weights_are_the_derivative_of_the_measure():
    cloud = geometry.box([0, 0], [1, 1], 0.05, jitter=0.1, seed=4)
    shape = alpha_shape(cloud)
    nodes, normals, weight = free_surface_normals(cloud.x, shape.free_surface_facets, shape.cells)
    eps = 1e-7
    moved = cloud.x.copy()
    moved[nodes] += eps * normals
    slope = (_measure(moved, shape.cells) - _measure(cloud.x, shape.cells)) / eps
    assert slope == pytest.approx(weight.sum(), rel=1e-5)


def _pool(h=0.05, jitter=0.1):
    """A jittered box of water in a tank of wall particles."""
    fluid = geometry.box([h, h], [0.6, 0.4], h, jitter=jitter, seed=5)
    walls = geometry.tank([0.6 + h, 0.6], h, layers=2)
    return ParticleCloud.concatenate([fluid, walls])


@pytest.mark.parametrize("change", [-0.02, 0.01])
def test_recover_volume_reaches_the_target_and_never_moves_walls(change):
    cloud = _pool()
    shape = alpha_shape(cloud, RemeshSettings())
    before = _measure(cloud.x, shape.cells)
    target = (1 + change) * before
    x, recovery = recover_volume(cloud, shape, target, max_offset=0.5, dead_band=0.0)
    assert _measure(x, shape.cells) == pytest.approx(target, rel=1e-6)
    assert recovery.moved == pytest.approx(target - before, rel=1e-5)
    assert not recovery.capped
    moved = np.flatnonzero((x != cloud.x).any(axis=1))
    assert moved.size > 0
    assert (cloud.kind[moved] == Kind.FLUID).all()
    assert set(moved.tolist()) <= set(shape.free_surface.tolist())
    # No cell inverted.
    assert (np.sign(signed_measure(x, shape.cells)) == np.sign(signed_measure(cloud.x, shape.cells))).all()


def test_recover_volume_respects_the_offset_cap():
    cloud = _pool()
    shape = alpha_shape(cloud, RemeshSettings())
    before = _measure(cloud.x, shape.cells)
    x, recovery = recover_volume(cloud, shape, 0.8 * before, max_offset=0.1)
    step = np.linalg.norm(x - cloud.x, axis=1) / cloud.h
    assert step.max() <= 0.1 + 1e-12
    assert recovery.capped and recovery.offset == pytest.approx(0.1)
    # It went the right way, as far as the cap let it: about 0.1 h times the free surface.
    assert 0.5 * 0.1 * 0.05 * 0.6 < before - _measure(x, shape.cells) < 0.1 * 0.05 * 1.5


def test_the_2d_default_offset_gives_a_bridged_gap_back_in_one_step():
    # 5 % of the pool is 0.4 h of its free surface: what the alpha shape adds when
    # water lands on a wall. The 2-D default cap takes it back at once, 3-D's does not.
    cloud = _pool()
    shape = alpha_shape(cloud, RemeshSettings())
    before = _measure(cloud.x, shape.cells)
    settings = RemeshSettings()
    assert (settings.recovery_offset(2), settings.recovery_offset(3)) == (1.0, 0.1)
    x, recovery = recover_volume(cloud, shape, 0.95 * before, max_offset=settings.recovery_offset(2))
    assert _measure(x, shape.cells) == pytest.approx(0.95 * before, rel=1e-6)
    assert not recovery.capped
    assert (np.sign(signed_measure(x, shape.cells)) == np.sign(signed_measure(cloud.x, shape.cells))).all()
    _, capped = recover_volume(cloud, shape, 0.95 * before, max_offset=settings.recovery_offset(3))
    assert capped.capped


@pytest.mark.parametrize("error", [0.0, 1.4])
def test_recover_volume_is_a_no_op_within_the_dead_band(error):
    # 1.4 h^2: what a lattice's cocircular corners flip in and out (water at rest).
    cloud = _pool()
    shape = alpha_shape(cloud, RemeshSettings())
    target = _measure(cloud.x, shape.cells) + error * 0.05**2
    x, recovery = recover_volume(cloud, shape, target, dead_band=1.5)
    assert np.array_equal(x, cloud.x) and recovery.moved == 0.0 and recovery.iterations == 0


def test_recover_volume_goes_all_the_way_past_the_dead_band():
    cloud = _pool()
    shape = alpha_shape(cloud, RemeshSettings())
    target = _measure(cloud.x, shape.cells) + 1.6 * 0.05**2
    x, recovery = recover_volume(cloud, shape, target, max_offset=0.5, dead_band=1.5)
    assert _measure(x, shape.cells) == pytest.approx(target, rel=1e-9)


def test_particles_not_in_the_mesh_never_move():
    h = 0.05
    drop = ParticleCloud([[0.3, 0.55]], h)
    cloud = ParticleCloud.concatenate([_pool(h), drop])
    shape = alpha_shape(cloud, RemeshSettings())
    assert cloud.n - 1 in shape.isolated
    x, recovery = recover_volume(cloud, shape, 0.98 * _measure(cloud.x, shape.cells))
    assert recovery.moved < 0
    assert np.array_equal(x[-1], cloud.x[-1])


def test_bad_volume_recovery_settings_name_the_problem():
    with pytest.raises(ValueError, match="volume_recovery_offset"):
        RemeshSettings(volume_recovery_offset=0.0)
    with pytest.raises(ValueError, match="volume_recovery_offset"):
        RemeshSettings(volume_recovery_offset=1.5)
    with pytest.raises(ValueError, match="volume_recovery must be"):
        RemeshSettings(volume_recovery="yes")


def _dam_break(comm, recovery: bool, steps: int = 40, resolution: float = 16):
    """The demo's dam break, coarse (h = a/16: the dead band of 1.5 h^2 is 0.3 % of
    the volume there) and short."""
    path = Path(__file__).parents[1] / "demos" / "dam_break.py"
    spec = importlib.util.spec_from_file_location("dam_break_demo", path)
    demo = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(demo)
    a = 0.146
    cloud = demo.make_cloud(a, a / resolution)
    sim = Simulation(comm, cloud, FluidSettings(rho=1000.0, mu=1e-3, gravity=(0.0, -9.81)),
                     RemeshSettings(alpha=1.4, volume_recovery=recovery),
                     TimeSettings(dt_max=5e-3, courant=1.0))
    sim.run(np.inf, max_steps=steps, progress_every=0)
    drift = max(abs(r["total_volume"] / sim.volume0 - 1) for r in sim.history)
    return sim, cloud, drift


def test_dam_break_keeps_its_volume_with_recovery_and_not_without(comm):
    sim, start, drift_with = _dam_break(comm, True)
    _, _, drift_without = _dam_break(comm, False)
    assert drift_with < 5e-3
    assert drift_without > 1.5e-2
    # The alpha shape gains volume at the front: the recovery takes it back.
    assert sum(r["volume_recovered"] for r in sim.history) < -1e-2 * sim.volume0
    walls = start.kind == Kind.WALL
    assert np.array_equal(sim.cloud.x[sim.cloud.kind == Kind.WALL], start.x[walls])
    assert all(r["retries"] == 0 for r in sim.history)


def _lattice_column_3d(h=0.02):
    """An exact lattice column in a 3-D tank: flat tetrahedra and slivers galore."""
    column = geometry.box([h, h, h], [0.1, 0.08, 0.2], h)
    walls = geometry.tank([0.3, 0.08 + h, 0.25], h, layers=2)
    return ParticleCloud.concatenate([column, walls])


def test_3d_column_keeps_its_volume_with_recovery_and_not_without(comm):
    # An exact lattice column in 3-D: its free surface is full of slivers, which must
    # not stop the recovery (they did: the column drifted to -2 % with it on).
    cloud = _lattice_column_3d()
    drift = {}
    for recovery in (True, False):
        sim = Simulation(comm, cloud, FluidSettings(gravity=(0.0, 0.0, -9.81)),
                         RemeshSettings(min_measure=1e-3, volume_recovery=recovery),
                         TimeSettings(dt_max=2.5e-3, courant=1.0))
        sim.run(np.inf, max_steps=30, progress_every=0)
        drift[recovery] = np.array([abs(r["total_volume"] / sim.volume0 - 1) for r in sim.history])
    # Measured with the inversion bound on dt and the dry walls' hydrostatic pressure
    # (0.5.2, 1 rank): with the recovery mean 0.21 %, largest 0.72 %; without mean
    # 0.55 %. With p = 0 at dry walls (before the twenty-second session), 1 and 2 ranks:
    # with it 0.31-0.34 % and 0.97-1.08 %, without 0.99-1.01 % (0.9.0 on 2 ranks: 0.88 %).
    assert drift[True].mean() < 6e-3 and drift[True].max() < 2e-2
    assert drift[False].mean() > 3e-3 and drift[False].max() > 1e-2
    assert drift[True].mean() < 0.5 * drift[False].mean()


def test_time_to_inversion_finds_the_first_root():
    # A triangle's apex moving down through its base at 1 m/s from height 1: t = 1.
    x = np.array([[0.0, 0.0], [1.0, 0.0], [0.3, 1.0]])
    v = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, -1.0]])
    assert time_to_inversion(x, v, np.array([[0, 1, 2]]), 2.0) == pytest.approx(1.0, rel=1e-3)
    assert time_to_inversion(x, v, np.array([[2, 1, 0]]), 2.0) == pytest.approx(1.0, rel=1e-3)
    assert time_to_inversion(x, v, np.array([[0, 1, 2]]), 0.5) == np.inf
    assert time_to_inversion(x, -v, np.array([[0, 1, 2]]), 2.0) == np.inf   # it grows
    # A tetrahedron's apex at height 1 moving down at 2 m/s: t = 0.5.
    x3 = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0.2, 0.2, 1.0]])
    v3 = np.zeros((4, 3))
    v3[3, 2] = -2.0
    assert time_to_inversion(x3, v3, np.array([[0, 1, 2, 3]]), 1.0) == pytest.approx(0.5, rel=1e-3)


@pytest.mark.parametrize("gdim", [2, 3])
def test_time_to_inversion_matches_a_brute_force_search(gdim):
    import scipy.spatial

    rng = np.random.default_rng(gdim)
    x = rng.random((300, gdim))
    v = rng.normal(size=(300, gdim))
    cells = scipy.spatial.Delaunay(x).simplices
    found = time_to_inversion(x, v, cells, 0.1)
    orientation = np.sign(signed_measure(x, cells))
    times = np.linspace(0.0, 0.1, 20001)[1:]
    first = next(t for t in times if (np.sign(signed_measure(x + t * v, cells)) != orientation).any())
    assert found == pytest.approx(first, abs=1e-5)


def test_predicted_inversion_spares_the_3d_column_its_retries(comm):
    # The exact lattice column of the test above: its slivers turn inside out within
    # Eq. (33)'s dt, and each such step was solved twice.
    cloud = _lattice_column_3d()
    attempts = {}
    for margin in (0.8, 0.0):
        sim = Simulation(comm, cloud, FluidSettings(gravity=(0.0, 0.0, -9.81)),
                         RemeshSettings(min_measure=1e-3),
                         TimeSettings(dt_max=2.5e-3, courant=1.0, inversion_margin=margin))
        sim.run(0.12, progress_every=0)
        attempts[margin] = sum(r["retries"] for r in sim.history)
    # The counts hang on how Qhull breaks the lattice's ties, which moves with the
    # dolfinx version and the rank count. Measured to t = 0.12 s, failed attempts with
    # the bound against without: 0.5.2 4/15 (1 rank) and 0/13 (2 ranks), 0.9.0 1/9
    # and 2/15.
    assert attempts[0.8] <= 0.4 * attempts[0.0] and attempts[0.0] >= 6


@pytest.mark.parametrize("gdim", [2, 3])
def test_the_owner_of_each_boundary_facet_is_found_with_its_opposite_vertex(gdim):
    # Against a search over every cell, for the facets of a random Delaunay mesh.
    import itertools

    import scipy.spatial

    from pfem_dolfinx.volume import _opposite_vertices

    rng = np.random.default_rng(7)
    x = rng.random((60, gdim))
    cells = scipy.spatial.Delaunay(x).simplices.astype(np.int64)
    facets = np.array([np.delete(cell, k) for cell in cells for k in range(gdim + 1)])
    unique, count = np.unique(np.sort(facets, axis=1), axis=0, return_counts=True)
    boundary = unique[count == 1][:, ::-1]      # any vertex order
    expected = [np.setdiff1d(cells[np.isin(cells, f).sum(axis=1) == gdim][0], f)[0]
                for f in boundary]
    assert _opposite_vertices(boundary, cells).tolist() == expected
    # A facet of no cell is an error that says so.
    known = {tuple(f) for f in unique}
    stray = next(f for f in itertools.combinations(range(60), gdim) if f not in known)
    with pytest.raises(ValueError, match="1 free-surface facet"):
        _opposite_vertices(np.vstack([boundary, stray]), cells)
