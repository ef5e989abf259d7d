"""The fractional-step fluid solver and the simulation loop: physics with tolerances."""

import warnings
from types import SimpleNamespace

import dolfinx
import numpy as np
import pytest
from mpi4py import MPI

from pfem_dolfinx import Kind, ParticleCloud, RemeshSettings, geometry
from pfem_dolfinx import fluid as fluid_module
from pfem_dolfinx.fluid import FluidSettings, FractionalStep
from pfem_dolfinx.mesher import FlatSimplexWarning
from pfem_dolfinx.simulation import (CoarseWallWarning, DenseFluidWarning, SparseFluidWarning,
                                     Simulation, TimeSettings)

from conftest import lattice_tank_3d

G = 9.81


def _tank(h=0.04, width=0.4, depth=0.32, length=None, jitter=0.0):
    fluid = geometry.box([h, h], [width, depth], h, jitter=jitter, seed=3)
    walls = geometry.tank([(length or width) + h, depth + 4 * h], h, layers=2)
    return ParticleCloud.concatenate([fluid, walls])


def _column_collapse(h=0.025):
    """A column against the left wall of a tank, h = 0.025: it collapses at once."""
    return ParticleCloud.concatenate([geometry.box([h, h], [0.15, 0.3], h),
                                      geometry.tank([0.5, 0.4], h, layers=2)])


def _simulation(comm, cloud, fluid=None, dt=5e-3, remesh=None, **kwargs):
    # The tests' viscous inclines run at the dt they give (mu = 10 Pa s at h = 0.02 m:
    # the viscous bound would take 2e-3 s down to 1.2e-3); for water it never binds.
    return Simulation(comm, cloud, fluid or FluidSettings(), remesh or RemeshSettings(),
                      TimeSettings(dt_max=dt, courant=1.0, viscous_number=0.0), **kwargs)


def _run(comm, cloud, steps, fluid=None, dt=5e-3, remesh=None, **kwargs):
    sim = _simulation(comm, cloud, fluid, dt, remesh, **kwargs)
    sim.run(np.inf, max_steps=steps, progress_every=0)
    return sim


@pytest.mark.parametrize("fluid", [
    FluidSettings(),
    FluidSettings(projection="lagged"),
    FluidSettings(pressure_operator="laplacian", projection="lagged", max_iterations=60),
    FluidSettings(remesh_projection=True),
], ids=["implicit", "lagged", "laplacian", "remesh_projection"])
def test_hydrostatic_tank(comm, fluid):
    h, depth = 0.04, 0.32
    sim = _run(comm, _tank(h, depth=depth), 20, fluid)
    c = sim.cloud
    floor = (c.kind == Kind.WALL) & np.isclose(c.x[:, 1], 0.0) & (c.x[:, 0] > 0.1) & (c.x[:, 0] < 0.3)
    assert c.p[floor].mean() == pytest.approx(1000 * G * depth, rel=0.02)
    fluid_v = np.linalg.norm(c.v[c.kind == Kind.FLUID], axis=1)
    assert fluid_v.max() < 1e-3 * np.sqrt(G * depth)
    assert sim.history[-1]["p_max_over_neighbours"] < 1.1   # no peak stands alone


@pytest.mark.parametrize("remesh_projection", [False, True], ids=["plain", "remesh_projection"])
def test_hydrostatic_tank_3d(comm, remesh_projection):
    # The exact lattice of geometry.box: its cospherical cubes must be split without
    # flat cells (cracks pushed water at rest at 1 g), and the air wedges at the walls
    # above the water line must not weigh on the surface (they pushed it at 0.25 g).
    depth = 0.24
    sim = Simulation(comm, lattice_tank_3d(top=depth),
                     FluidSettings(gravity=(0.0, 0.0, -G), remesh_projection=remesh_projection),
                     RemeshSettings(min_measure=1e-3), TimeSettings(dt_max=5e-3))
    sim.run(np.inf, max_steps=40, progress_every=0)
    c = sim.cloud
    floor = ((c.kind == Kind.WALL) & np.isclose(c.x[:, 2], 0.0)
             & (np.abs(c.x[:, 0] - 0.18) < 0.1) & (np.abs(c.x[:, 1] - 0.14) < 0.06))
    assert c.p[floor].mean() == pytest.approx(1000 * G * depth, rel=0.02)   # p = 0 at the top row
    assert np.linalg.norm(c.v[c.kind == Kind.FLUID], axis=1).max() < 1e-3 * np.sqrt(G * depth)
    assert max(abs(r["total_volume"] / sim.volume0 - 1) for r in sim.history) < 1e-6
    assert all(r["retries"] == 0 for r in sim.history)


def test_resting_column_keeps_its_volume_over_50_steps(comm):
    # A little jitter: on an exact lattice the fluid particle at the tank's corner lies
    # on the circle of the three corner wall particles, and which way Delaunay breaks
    # that tie (wall-only cell dropped or not) changes the volume by h^2/2.
    sim = _run(comm, _tank(0.05, width=0.3, depth=0.3, jitter=0.02), 50, dt=4e-3)
    drift = max(abs(r["total_volume"] / sim.volume0 - 1) for r in sim.history)
    assert drift < 1e-3
    assert all(r["iterations"] <= 3 for r in sim.history[5:])


def test_free_falling_blob_keeps_its_shape_and_falls_with_g(comm):
    h, dt, steps = 0.02, 2e-3, 25
    blob = geometry.box([0, 0], [0.1, 0.1], h)
    sim = _run(comm, blob, steps, dt=dt)
    c = sim.cloud
    # Semi-implicit Euler (v first, then x) moves by g dt^2 n (n + 1) / 2 after n steps.
    drop = G * dt**2 * steps * (steps + 1) / 2
    assert np.allclose(c.x[:, 1] - blob.x[:, 1], -drop, atol=1e-6)
    assert np.allclose(c.x[:, 0], blob.x[:, 0], atol=1e-6)
    assert np.abs(c.p).max() < 1e-3 * 1000 * G * h


def test_symmetric_dam_break_stays_symmetric(comm):
    h = 0.02
    fluid = geometry.box([0.3, h], [0.5, 0.2], h)
    walls = geometry.tank([0.8, 0.3], h, layers=2)
    sim = _run(comm, ParticleCloud.concatenate([fluid, walls]), 15, dt=4e-3)
    x = sim.cloud.x[sim.cloud.kind == Kind.FLUID]
    left, right = 0.4 - x[:, 0].min(), x[:, 0].max() - 0.4
    assert right > 0.1 + 0.5 * h          # it did spread
    assert abs(left - right) < 0.05 * h
    assert abs(x[:, 0].mean() - 0.4) < 0.01 * h


def test_flying_droplet_follows_a_parabola_and_rejoins(comm):
    h, dt = 0.04, 4e-3
    pool = _tank(h, width=0.6, depth=0.16)
    start, velocity = np.array([0.3, 0.45]), np.array([0.5, 0.0])
    droplet = ParticleCloud([start], h, v=[velocity])
    sim = Simulation(comm, ParticleCloud.concatenate([pool, droplet]), FluidSettings(),
                     RemeshSettings(), TimeSettings(dt_max=dt, courant=1.0))
    index = sim.cloud.n - 1
    flying_steps = 0
    for n in range(1, 80):
        info = sim.step()
        if info.isolated and index in comm.bcast(_isolated(sim), root=0):
            flying_steps = n
            t = n * dt
            x_exact = start[0] + velocity[0] * t
            y_exact = start[1] - G * dt**2 * n * (n + 1) / 2
            assert sim.cloud.x[index] == pytest.approx([x_exact, y_exact], abs=1e-9)
            assert sim.flying[index] and sim.flying.size == sim.cloud.n
        elif flying_steps:
            break
    assert flying_steps > 10, "the droplet should fly for a while"
    assert index not in _isolated(sim), "the droplet should have rejoined the pool"


def test_a_fluid_denser_than_its_h_is_said(comm):
    # A cloud at h / 2 labelled h (second-order gmsh nodes, or h of another cloud): the
    # alpha shape, merging and insertion all measure in h, and water at rest moved at
    # 0.11 sqrt(g H) without a word (a helper's audit). Said at the line that made it.
    h = 0.04
    dense = ParticleCloud(geometry.box([h, h], [0.3, 0.3], h / 2).x, h)
    walls = geometry.tank([0.34, 0.4], h / 2, layers=2)
    with pytest.warns(DenseFluidWarning, match=r"0.5 times their h .*below 0.6") as said:
        _simulation(comm, ParticleCloud.concatenate([dense, walls]))
    assert {w.filename for w in said if w.category is DenseFluidWarning} == {__file__}
    with warnings.catch_warnings():
        warnings.simplefilter("error", DenseFluidWarning)
        _simulation(comm, _tank(h, jitter=0.3))   # a jittered lattice is not


@pytest.mark.parametrize("alpha", [0.5, 0.7])
def test_an_alpha_too_small_for_the_cloud_is_said(comm, alpha):
    # On a square lattice a cell's circumradius is h / sqrt(2): with alpha 0.5-0.70
    # (allowed) almost no cell passed, and the column fell as spray without a word.
    h = 0.04
    with pytest.warns(SparseFluidWarning, match=rf"of the \d+ fluid particles are in no cell .*alpha = {alpha:g}") as said:
        _simulation(comm, _tank(h), remesh=RemeshSettings(alpha=alpha))
    assert {w.filename for w in said if w.category is SparseFluidWarning} == {__file__}
    with warnings.catch_warnings():
        warnings.simplefilter("error", SparseFluidWarning)
        _simulation(comm, _tank(h), remesh=RemeshSettings(alpha=0.72))


def test_a_spray_with_no_mesh_flies_and_rests_where_it_lands(comm):
    # Six droplets 4 h apart: no cell of the alpha shape has a fluid node. Before, the
    # first step stopped with "the fluid mesh is empty"; a spray between leaving the
    # pool and landing is a state of the flow, so each step is a ballistic one.
    h, dt = 0.02, 5e-3
    start = np.array([[0.1 + 4 * h * i, 0.2 + 4 * h * j] for i in range(3) for j in range(2)])
    spray = ParticleCloud(start, h, v=np.tile([0.3, 0.0], (6, 1)))
    # Far sparser than h: said, as h may be wrong, but a spray is a state to start from.
    with pytest.warns(SparseFluidWarning, match="median nearest distance is 4 times their h") as said:
        sim = _simulation(comm, ParticleCloud.concatenate([spray, geometry.tank([0.6, 0.4], h,
                                                                              layers=2)]), dt=dt)
    # Named at the line that made the Simulation (_simulation, here), not inside it.
    assert {w.filename for w in said if w.category is SparseFluidWarning} == {__file__}
    sim.run(np.inf, max_steps=20, progress_every=0)
    n = sim.step_count
    assert n == 20 and all(row["iterations"] == 0 for row in sim.history)
    expected = start + [0.3 * n * dt, -G * dt**2 * n * (n + 1) / 2]
    assert sim.cloud.x[:6] == pytest.approx(expected, abs=1e-12)
    assert abs(sim.history[-1]["volume_drift"]) < 1e-12
    # The lone droplets land on the floor, whose alpha-shape cells hold them at p = 0:
    # steps take them nearer than wall_distance h to it, and they are put back there
    # with no velocity into the floor. The upper row lands on the lower one, and some
    # merge with it. Before, the floor removed them all, and the run ran out of fluid
    # at t = 0.2-0.4 s; none goes through it.
    sim.run(0.6, progress_every=0)
    fluid = sim.cloud.kind == Kind.FLUID
    assert 3 <= fluid.sum() < 6 and sum(row["pushed"] for row in sim.history) > 20
    assert sum(row["escaped"] for row in sim.history) == 0
    walls = sim.cloud.x[~fluid]
    gaps = np.linalg.norm(sim.cloud.x[fluid][:, None] - walls[None], axis=2).min(axis=1)
    assert (gaps >= 0.5 * h).all() and (sim.cloud.x[fluid, 1] > 0).all()


def test_walls_coarser_than_the_fluid_are_said(comm):
    # Walls at twice the fluid's h (a user's mistake the set-up did not name): the
    # contact cells pass larger, and a column's volume changed up to 3 times as much a
    # remesh. The fluid's h and finer walls say nothing.
    h = 0.02
    water = geometry.box([h, h], [0.2, 0.2], h)
    with pytest.warns(CoarseWallWarning, match="2 times the fluid's h = 0.02") as said:
        _simulation(comm, ParticleCloud.concatenate([water, geometry.tank([0.4, 0.4], 2 * h, layers=2)]))
    # It names the line that made the Simulation (here _simulation's), not simulation.py's.
    assert [w.filename for w in said if w.category is CoarseWallWarning] == [__file__]
    with warnings.catch_warnings():
        warnings.simplefilter("error", CoarseWallWarning)
        for wall_h in (h, h / 2):
            _simulation(comm, ParticleCloud.concatenate([water, geometry.tank([0.4, 0.4], wall_h,
                                                                              layers=2)]))


def test_fluid_started_at_the_wall_refinement_spacing_is_not_coarse_walls(comm):
    # The wall refinement has the fluid by the walls at wall_refinement times their
    # spacing, by design: water started at h / 2 in a tank at h with 0.5 was told to
    # make the walls at h / 2 (which would halve the refined spacing). Twice the
    # refined spacing still says it.
    h = 0.02
    water = geometry.box([h, h], [0.2, 0.2], h / 2)
    refined = RemeshSettings(wall_refinement=0.5)
    with warnings.catch_warnings():
        warnings.simplefilter("error", CoarseWallWarning)
        _simulation(comm, ParticleCloud.concatenate([water, geometry.tank([0.4, 0.4], h, layers=2)]),
                    remesh=refined)
    with pytest.warns(CoarseWallWarning, match="4 times the fluid's h = 0.01"):
        _simulation(comm, ParticleCloud.concatenate([water, geometry.tank([0.4, 0.4], 2 * h,
                                                                          layers=2)]),
                    remesh=refined)


def test_two_droplets_that_meet_in_the_air_keep_their_water(comm):
    # Two droplets closing at 2 m/s, in no cell: after one step they are 0.1 h apart
    # and merge. The one kept takes the other's mass (before, that water was gone: a
    # drift of -50 %); a mesh particle's mass is taken from the mesh again anyway.
    h, dt = 0.02, 5e-3
    drops = ParticleCloud(np.array([[0.3, 0.3], [0.3 + 0.6 * h, 0.3]]), h,
                          v=np.array([[1.0, 0.0], [-1.0, 0.0]]))
    sim = _simulation(comm, ParticleCloud.concatenate([drops, geometry.tank([0.6, 0.6], h)]),
                      dt=dt)
    sim.run(np.inf, max_steps=3, progress_every=0)
    assert sim.history[0]["removed"] == 1
    assert (sim.cloud.kind == Kind.FLUID).sum() == 1
    assert sim.cloud.mass[0] == pytest.approx(2 * 1000.0 * h**2, rel=1e-12)
    assert all(abs(row["volume_drift"]) < 1e-12 for row in sim.history)


def test_a_cloud_with_no_fluid_left_stops(comm):
    # Droplets over a gap in the floor fall below it and are removed as escaped: with
    # nothing left, the run stops by name.
    h = 0.02
    spray = ParticleCloud(np.array([[0.3 + 4 * h * i, 0.1] for i in range(3)]), h)
    floor = [geometry.wall(ends, h, layers=2) for ends in ([[0.0, 0.0], [0.2, 0.0]],
                                                          [[0.6, 0.0], [0.8, 0.0]])]
    with pytest.warns(SparseFluidWarning):
        sim = _simulation(comm, ParticleCloud.concatenate([spray, *floor]))
    with pytest.raises(RuntimeError, match="no fluid particle is left"):
        sim.run(1.0, progress_every=0)
    assert 0.14 < sim.t < 0.3




@pytest.mark.parametrize("gdim, count", [(2, 1), (2, 2), (3, 1), (3, 3)])
def test_a_fluid_too_small_for_a_cell_flies_under_gravity(comm, gdim, count):
    # Fewer fluid particles than a simplex has nodes (gdim + 1): no fluid cell can be
    # made, so every step is a ballistic one, as for the paper's isolated particles,
    # and each particle keeps the volume h^d it started with.
    h, dt = (0.05, 5e-3) if gdim == 2 else (0.1, 5e-3)
    # At least 3 h from every wall: no cell with the wall's particles either.
    start = np.array([[0.3 + h * k] + [0.4] * (gdim - 2) + [0.4] for k in range(count)])
    drops = ParticleCloud(start, h, v=np.tile([0.5] + [0.0] * (gdim - 1), (count, 1)))
    tank = (geometry.tank([0.6, 0.6], h, layers=2) if gdim == 2
            else geometry.tank([0.8, 0.8, 0.6], h))
    gravity = (0.0,) * (gdim - 1) + (-G,)
    sim = _simulation(comm, ParticleCloud.concatenate([drops, tank]), FluidSettings(gravity=gravity), dt=dt)
    assert sim.volume0 == pytest.approx(count * h**gdim, rel=1e-12)
    sim.run(np.inf, max_steps=20, progress_every=0)
    n = sim.step_count
    assert all(row["isolated"] == count and row["iterations"] == 0 for row in sim.history)
    expected = start.copy()
    expected[:, 0] += 0.5 * n * dt
    expected[:, -1] -= G * dt**2 * n * (n + 1) / 2       # the time loop's symplectic Euler
    assert sim.cloud.x[:count] == pytest.approx(expected, abs=1e-12)
    assert sim.cloud.v[:count, -1] == pytest.approx([-G * n * dt] * count, rel=1e-12)
    assert abs(sim.history[-1]["volume_drift"]) < 1e-12


def test_water_thrown_out_of_the_tank_is_accounted_for_and_not_made_again(comm, shared_tmp):
    # Two droplets thrown high over the rims of a tank of water at rest fly (they
    # touch nothing) until they are below every wall, escape and are removed. The
    # volume they take with them, h^2 each, is counted as escaped; the volume recovery
    # must not put it back into the tank (2 h^2 is past its dead band of 1.5 h^2), and
    # the drift, which counts it, does not move when they go.
    h = 0.04
    pool = _tank(h, width=0.4, depth=0.16)
    droplets = ParticleCloud([[0.3, 0.5], [0.1, 0.5]], h, v=[[2.0, 1.0], [-2.0, 1.0]])
    sim = Simulation(comm, ParticleCloud.concatenate([pool, droplets]), FluidSettings(),
                     RemeshSettings(), TimeSettings(dt_max=5e-3, courant=1.0))
    fluid_in_pool = int((pool.kind == Kind.FLUID).sum())
    lines = []
    sim.run(np.inf, max_steps=100, progress_every=100, log=lambda line, flush=False: lines.append(line))
    assert sum(r["escaped"] for r in sim.history) == 2
    # The progress line says how much escaped beside the drift, which counts it back.
    if comm.rank == 0:
        assert f"(escaped {100 * 2 * h**2 / sim.volume0:.2f} %)" in lines[0]
    assert int((sim.cloud.kind == Kind.FLUID).sum()) == fluid_in_pool
    assert sim.volume_escaped == pytest.approx(2 * h**2, rel=1e-9)   # their initial h^2 each
    before = next(r for r in sim.history if r["escaped"])   # its volumes still hold them
    last = sim.history[-1]
    assert last["step"] > before["step"] + 5
    # The tank's water: the same but for the cell of h^2 / 2 that its lattice corners
    # flip in and out (where rounding decides; not at the same step on 2 ranks). With
    # the escaped water made again, it grows by 2 h^2.
    assert abs(last["volume"] - before["volume"]) < 0.75 * h**2
    assert abs(last["volume_drift"] - before["volume_drift"]) < 0.75 * h**2 / sim.volume0
    # A restart after the escape keeps the account (the recovery's target depends on
    # it) and continues exactly as the run that was not stopped.
    settings = (FluidSettings(), RemeshSettings(), TimeSettings(dt_max=5e-3, courant=1.0))
    first = Simulation(comm, ParticleCloud.concatenate([pool, droplets]), *settings)
    first.run(np.inf, max_steps=before["step"] + 2, progress_every=0)
    first.checkpoint(shared_tmp / "escaped.npz")
    again = Simulation(comm, pool, *settings)
    again.restore(shared_tmp / "escaped.npz")
    assert again.volume_escaped == first.volume_escaped == pytest.approx(2 * h**2, rel=1e-9)
    again.run(np.inf, max_steps=sim.step_count - again.step_count, progress_every=0)
    assert again.t == sim.t and again.volume_escaped == sim.volume_escaped
    for name, array in sim.cloud.as_dict().items():
        assert np.array_equal(array, getattr(again.cloud, name)), name


def test_the_fluid_masses_add_up_to_the_mesh_volume(comm):
    # Walls hold no water: each cell's volume goes to its fluid nodes only, so a
    # particle that only touches a wall carries the cells it makes with it (a droplet
    # grazing a rim kept a third of them before), and the masses of the fluid in the
    # mesh add up to rho times the mesh's volume.
    sim = Simulation(comm, _column_collapse(), FluidSettings(), RemeshSettings(),
                     TimeSettings(dt_max=5e-3, courant=1.0))
    for _ in range(8):
        info = sim.step()
        in_mesh = (sim.cloud.kind == Kind.FLUID) & ~sim.flying
        # Before this step's removals and insertions, which the row's volume predates.
        if info.removed or info.inserted:
            continue
        assert sim.cloud.mass[in_mesh].sum() / 1000.0 == pytest.approx(info.volume, rel=1e-12)


def _isolated(sim):
    from pfem_dolfinx import alpha_shape

    return set(alpha_shape(sim.cloud, sim.remesh, sim._up()).isolated.tolist())


def test_kept_operator_converges_to_the_same_solution(comm):
    # The operator only sets how fast the iterations go; the residual is assembled
    # where the nodes are. With a tight tolerance both runs land on the same state.
    cloud = _column_collapse()
    runs = [_run(comm, cloud, 8, FluidSettings(reuse_operator=reuse, tolerance=1e-7,
                                                 pressure_tolerance=1e-7), dt=4e-3)
            for reuse in (True, False)]
    kept, fresh = runs
    assert np.abs(kept.cloud.x - fresh.cloud.x).max() < 1e-9
    assert np.abs(kept.cloud.p - fresh.cloud.p).max() < 1e-5 * 1000 * G * 0.3
    assert kept.history[-1]["total_volume"] == pytest.approx(fresh.history[-1]["total_volume"],
                                                             rel=1e-7)


def test_inexact_increments_reach_the_same_state_in_fewer_cg_iterations(comm, monkeypatch):
    # Later increments solved to the pressure tolerance, not two orders below it: the
    # same state to the KSP tolerance, for fewer CG iterations.
    cg = {True: 0, False: 0}
    solve = FractionalStep.solve

    def counted(self, *args, **kwargs):
        x, v, p, result = solve(self, *args, **kwargs)
        cg[self.settings.inexact_increments] += result.ksp_iterations
        return x, v, p, result

    monkeypatch.setattr(FractionalStep, "solve", counted)
    cloud = _column_collapse()
    inexact, each = (_run(comm, cloud, 8, FluidSettings(inexact_increments=flag), dt=4e-3)
                     for flag in (True, False))
    assert [r["iterations"] for r in inexact.history] == [r["iterations"] for r in each.history]
    assert np.abs(inexact.cloud.x - each.cloud.x).max() < 1e-6 * 0.3
    assert np.abs(inexact.cloud.p - each.cloud.p).max() < 1e-4 * 1000 * G * 0.3
    assert cg[True] < 0.9 * cg[False]   # 125 against 164 measured (0.76)


@pytest.mark.parametrize("remesh", [RemeshSettings(), RemeshSettings(wall_refinement=0.5)],
                         ids=["defaults", "wall_refinement"])
def test_one_rank_and_all_ranks_agree(comm, remesh):
    cloud = _column_collapse()
    here = _run(comm, cloud, 12, dt=4e-3, remesh=remesh)
    alone = _run(MPI.COMM_SELF, cloud, 12, dt=4e-3, remesh=remesh)
    assert here.cloud.n == alone.cloud.n
    for a, b in zip(here.history, alone.history):
        assert a["total_volume"] == pytest.approx(b["total_volume"], rel=1e-8)
        assert a["iterations"] == b["iterations"]
    assert np.abs(here.cloud.x - alone.cloud.x).max() < 1e-9


@pytest.mark.parametrize("remesh", [RemeshSettings(), RemeshSettings(wall_refinement=0.5)],
                         ids=["defaults", "wall_refinement"])
def test_restart_continues_exactly(comm, shared_tmp, remesh):
    cloud = _tank(0.04, width=0.16, depth=0.24, length=0.5)
    whole = _run(comm, cloud, 10, dt=4e-3, remesh=remesh)
    first = _run(comm, cloud, 5, dt=4e-3, remesh=remesh)
    path = shared_tmp / "state.npz"
    first.checkpoint(path)
    second = _simulation(comm, cloud, dt=4e-3, remesh=remesh)
    second.restore(path)
    second.run(np.inf, max_steps=5, progress_every=0)
    assert second.step_count == whole.step_count and second.t == whole.t
    for name, array in whole.cloud.as_dict().items():
        assert np.array_equal(array, getattr(second.cloud, name)), name
    if remesh.refines_near_walls():   # the band was filled, and the restart kept it
        assert whole.cloud.n > cloud.n and (whole.cloud.h < 0.04).any()


def test_checkpoint_is_complete_or_absent(comm, shared_tmp):
    sim = _run(comm, _tank(0.05, width=0.2, depth=0.2), 2)
    path = shared_tmp / "ck.npz"
    sim.checkpoint(path)
    assert path.exists() and not list(shared_tmp.glob(".ck.npz.tmp*"))
    with np.load(path) as data:
        assert int(data["step"]) == 2 and len(data["x"]) == sim.cloud.n


def test_a_run_that_asks_for_checkpoints_ends_with_one(comm, shared_tmp):
    # Fewer steps than checkpoint_every: the end of the run is still written, so the
    # run can be continued from where it stopped.
    path = shared_tmp / "end.npz"
    sim = _simulation(comm, _tank(0.05, width=0.2, depth=0.2))
    sim.run(np.inf, max_steps=3, progress_every=0, checkpoint_every=100, checkpoint_path=path)
    comm.barrier()
    with np.load(path) as data:
        assert int(data["step"]) == 3 and float(data["t"]) == sim.t
    # With progress on, the log says where each checkpoint went.
    lines = []
    sim.run(np.inf, max_steps=2, progress_every=1, checkpoint_every=100, checkpoint_path=path,
            log=lambda line, flush=False: lines.append(line))
    if comm.rank == 0:
        assert lines[-1].endswith(f"checkpoint written to {path}") and "step     5" in lines[-1]
        # Under mpirun, the first line says how to stop a run whose steps outlast
        # mpirun's grace after Ctrl-C.
        hint = [line for line in lines if "kill -USR1" in line]
        assert hint == ([lines[0]] if comm.size > 1 else [])


def test_a_run_with_a_checkpoint_path_ends_with_a_checkpoint(comm, shared_tmp):
    # Before, with checkpoint_every=0 only a stopped run wrote it, though the
    # docstring said "and at the end of the run".
    path = shared_tmp / "only_at_the_end.npz"
    sim = _simulation(comm, _tank(0.05, width=0.2, depth=0.2))
    sim.run(np.inf, max_steps=2, progress_every=0, checkpoint_path=path)
    comm.barrier()
    with np.load(path) as data:
        assert int(data["step"]) == 2 and float(data["t"]) == sim.t


@pytest.mark.parametrize("where, message", [
    ("folder", r"checkpoint_path '.*' is a folder; give the file to write, e.g. '.*run.npz'"),
    ("empty", "checkpoint_path is empty"),
    ("number", r"checkpoint_path must be a str or a path, got 5 \(int\)"),
    ("inside a file", r"checkpoint_path '.*afile/run.npz' lies inside '.*afile', which is a file"),
])
def test_a_bad_checkpoint_path_is_refused_before_the_first_step(comm, shared_tmp, where, message):
    # Before: IsADirectoryError on the temporary file's rename, "PosixPath('.') has an
    # empty name" or a TypeError, each after step 1 (or hundreds of steps later); inside
    # a file, a FileExistsError from making its folder at the first checkpoint.
    if comm.rank == 0:
        (shared_tmp / "afile").write_text("")
    comm.barrier()
    path = {"folder": shared_tmp, "empty": "", "number": 5,
            "inside a file": shared_tmp / "afile" / "run.npz"}[where]
    sim = _simulation(comm, _tank(0.05, width=0.2, depth=0.2))
    with pytest.raises(ValueError, match=message):
        sim.run(np.inf, max_steps=2, progress_every=0, checkpoint_every=1, checkpoint_path=path)
    assert sim.step_count == 0


def test_a_cloud_that_differs_between_ranks_is_a_clear_error(comm):
    cloud = _tank(0.05, width=0.2, depth=0.2)
    _simulation(comm, cloud)                 # the same everywhere: accepted
    cloud.x[0, 0] += 1e-3 * comm.rank        # as a jitter drawn without a seed would
    if comm.size == 1:
        _simulation(comm, cloud)
        return
    with pytest.raises(ValueError, match=r"cloud on rank\(s\) \[1\] differs from rank 0's"):
        _simulation(comm, cloud)


@pytest.mark.parametrize("made, message", [
    (lambda rank: dict(fluid=FluidSettings(rho=1000.0 + rank)),
     r"FluidSettings differs between ranks: rho is 1001.0 on rank\(s\) \[1\] and 1000.0 on rank 0"),
    (lambda rank: dict(fluid=FluidSettings(petsc_options={"ksp_type": "cg", "ksp_rtol": 10.0 ** -(5 + rank)})),
     r"FluidSettings differs between ranks: petsc_options is .*1e-06.* on rank\(s\) \[1\]"),
    (lambda rank: dict(remesh=RemeshSettings(alpha=1.4 if rank == 0 else 1.3)),
     r"RemeshSettings differs between ranks: alpha is 1.3 on rank\(s\) \[1\] and 1.4 on rank 0"),
    # None on one rank is the defaults: the same as them on the other, or not.
    (lambda rank: dict(time_settings=None if rank == 0 else TimeSettings(dt_max=1e-3)),
     r"TimeSettings differs between ranks: dt_max is 0.001 on rank\(s\) \[1\] and 0.005 on rank 0"),
], ids=["rho", "petsc_options", "alpha", "dt_max"])
def test_settings_that_differ_between_ranks_are_an_error_on_every_rank(comm, no_hang, made, message):
    # Before, each rank ran its own settings: the ranks' matrices disagreed, and the
    # solves hung or gave nonsense.
    cloud = _tank(0.05, width=0.2, depth=0.2)
    if comm.size == 1:      # one rank agrees with itself: accepted
        Simulation(comm, cloud, **made(0))
        return
    with pytest.raises(ValueError, match=message):
        Simulation(comm, cloud, **made(min(comm.rank, 1)))


@pytest.mark.parametrize("given, message", [
    (lambda rank: dict(t_end=0.01 * (1 + rank)),
     r"run: t_end differs between ranks: 0.02 on rank\(s\) \[1\] and 0.01 on rank 0"),
    (lambda rank: dict(t_end=0.01, max_steps=2 + rank),
     r"run: max_steps differs between ranks: 3 on rank\(s\) \[1\] and 2 on rank 0"),
    (lambda rank: dict(t_end=0.01 if rank == 0 else float("nan")),
     r"run: t_end must be a number, got nan \(on rank\(s\) \[1\] of"),
], ids=["t_end", "max_steps", "nan on one rank"])
def test_run_arguments_that_differ_between_ranks_are_an_error_on_every_rank(comm, no_hang, given,
                                                                             message):
    # Before, the ranks ran different numbers of steps and the others waited for ever
    # in the next one's collectives.
    sim = _simulation(comm, _tank(0.05, width=0.2, depth=0.2))
    if comm.size == 1:      # one rank agrees with itself
        sim.run(progress_every=0, **given(0))
        assert sim.step_count >= 1
        return
    with pytest.raises(ValueError, match=message):
        sim.run(progress_every=0, **given(min(comm.rank, 1)))
    assert sim.step_count == 0


def test_settings_the_same_on_every_rank_are_accepted(comm):
    # The same values made apart on each rank, a dict in another order, and None for
    # the defaults beside the defaults.
    order = ({"ksp_type": "cg", "pc_type": "jacobi"}, {"pc_type": "jacobi", "ksp_type": "cg"})
    fluid = FluidSettings(rho=np.float32(1000.0), petsc_options=order[comm.rank % 2])
    sim = Simulation(comm, _tank(0.05, width=0.2, depth=0.2), fluid,
                     None if comm.rank == 0 else RemeshSettings(), TimeSettings())
    assert sim.fluid.rho == 1000.0


@pytest.mark.parametrize("mistake", ["no cloud", "nan"])
def test_a_set_up_error_on_one_rank_is_every_ranks_error(comm, no_hang, mistake):
    # Before, under mpirun: the cloud built on rank 0 alone (no bcast) or a NaN in one
    # rank's copy raised on that rank, and the others waited for ever in the
    # comparison of the clouds.
    last = comm.size - 1
    cloud = _tank(0.05, width=0.2, depth=0.2)
    if comm.rank == last:
        if mistake == "no cloud":
            cloud = None
        else:
            cloud.x[3, 0] = np.nan
    error, message = {"no cloud": (TypeError, r"cloud must be a ParticleCloud, got NoneType; "
                                              r"build it on every rank, .*comm.bcast\(cloud"),
                      "nan": (ValueError, r"x has 1 non-finite .* particle\(s\) \[3\]")}[mistake]
    with pytest.raises(error, match=message) as raised:
        _simulation(comm, cloud)
    if comm.size > 1:    # the same error everywhere, which says where it came from
        assert str(raised.value).endswith(f"(on rank(s) [{last}] of {comm.size})")
        assert comm.allgather(str(raised.value)) == [str(raised.value)] * comm.size


def test_an_extractor_that_raises_on_one_rank_raises_on_every_rank(comm, no_hang):
    # Before, the error reached rank 0 only, and the other ranks waited for ever.
    def probe(sim):
        if sim.comm.rank == 0 and sim.step_count == 2:
            raise ValueError("probe failed here")
        return {"probe": 1.0}

    sim = _simulation(comm, _tank(0.05, width=0.2, depth=0.2), extractors=[probe])
    with pytest.raises(ValueError, match="probe failed here"):
        sim.run(np.inf, max_steps=3, progress_every=0)
    assert sim.step_count == 2
    sim.extractors = []              # the ranks are still in step: the run goes on
    sim.run(np.inf, max_steps=1, progress_every=0)
    assert sim.step_count == 3


def test_an_extractor_column_that_differs_between_ranks_is_named(comm, no_hang):
    # A rank's part of a sum (dolfinx's assemble_scalar without the allreduce) put
    # rank 0's part in the CSV, and each rank's history held its own.
    def rank_part(sim):
        fluid = np.flatnonzero(sim.cloud.kind == Kind.FLUID)
        return {"volume_part": float(sim.cloud.x[fluid[sim.comm.rank::sim.comm.size], 1].sum()),
                "front": float(sim.cloud.x[fluid, 0].max()), "nan": float("nan")}

    sim = _simulation(comm, _tank(0.05, width=0.2, depth=0.2), extractors=[rank_part])
    if comm.size == 1:
        sim.run(np.inf, max_steps=1, progress_every=0)
        return
    with pytest.raises(ValueError, match=r"extractor column 'volume_part' differs between the "
                                         r"ranks \(rank 0: .*, rank 1: .*\): the CSV would hold"):
        sim.run(np.inf, max_steps=1, progress_every=0)


def test_an_extractor_that_returns_no_dict_is_named(comm):
    def front(sim):
        return sim.cloud.x[:, 0].max()      # a number, not {"front": ...}

    with pytest.raises(TypeError, match=r"extractor 0 \(front\) returned float"):
        _run(comm, _tank(0.05, width=0.2, depth=0.2), 1, extractors=[front])
    with pytest.raises(TypeError, match="extractors must be callables"):
        _simulation(comm, _tank(0.05, width=0.2, depth=0.2), extractors=[{"front": 1.0}])


def _csv_rows(path):
    import csv

    with open(path, newline="") as f:
        return list(csv.reader(f))


def test_diagnostics_columns_are_written_by_name(comm, shared_tmp):
    # Before, every row was written in its own keys' order under the first row's
    # header: the values of a and b were swapped from the second row on.
    def swapping(sim):
        return {"a": 1.0, "b": 2.0} if sim.step_count == 1 else {"b": 2.0, "a": 1.0}

    sim = _simulation(comm, _tank(0.05, width=0.2, depth=0.2), extractors=[swapping])
    sim.output(shared_tmp / "by_name")
    sim.run(np.inf, max_steps=3, progress_every=0)
    comm.barrier()
    header, *rows = _csv_rows(shared_tmp / "by_name" / "pfem_diagnostics.csv")
    a, b = header.index("a"), header.index("b")
    assert len(rows) == 3 and all((r[a], r[b]) == ("1.0", "2.0") for r in rows)
    assert all(len(r) == len(header) for r in rows)


def test_diagnostics_columns_that_change_are_refused_by_name(comm, shared_tmp):
    # Before: a column that came later gave rows one field longer than the header.
    def late(sim):
        return {} if sim.step_count == 1 else {"front": 0.1}

    sim = _simulation(comm, _tank(0.05, width=0.2, depth=0.2), extractors=[late])
    sim.output(shared_tmp / "late")
    with pytest.raises(ValueError, match=r"step 2: the diagnostics columns differ from the "
                                         r"header of .*: new \['front'\], missing \[\]"):
        sim.run(np.inf, max_steps=3, progress_every=0)
    comm.barrier()
    header, *rows = _csv_rows(shared_tmp / "late" / "pfem_diagnostics.csv")
    assert len(rows) == 1 and "front" not in header     # the row was not written
    assert len(sim.history) == 1


def test_a_run_continued_with_other_extractors_is_refused_by_name(comm, shared_tmp):
    # Before: the continued rows had a column more than the header of the CSV they went on.
    front = lambda sim: {"front": 0.1}
    depth = lambda sim: {"depth": 0.2}
    path, out = shared_tmp / "continued.npz", shared_tmp / "continued"
    first = _simulation(comm, _tank(0.05, width=0.2, depth=0.2), extractors=[front])
    first.output(out)
    first.run(np.inf, max_steps=2, progress_every=0, checkpoint_path=path)
    again = _simulation(comm, _tank(0.05, width=0.2, depth=0.2), extractors=[front, depth])
    again.restore(path)
    again.output(out)
    with pytest.raises(ValueError, match=r"step 3: .*new \['depth'\], missing \[\]"):
        again.run(np.inf, max_steps=1, progress_every=0)
    comm.barrier()
    assert len(_csv_rows(out / "pfem_diagnostics.csv")) == 3    # header and steps 1, 2


def test_output_opened_after_some_steps_starts_the_folder_anew(comm, shared_tmp):
    # Before: a new simulation that made steps before calling output() was taken for
    # a restored one, and kept another run's CSV rows and ParaView steps up to its own
    # step count in the folder, as if they were its own.
    out = shared_tmp / "reused"
    earlier = _simulation(comm, _tank(0.05, width=0.2, depth=0.2))
    earlier.output(out, every=1)
    earlier.run(np.inf, max_steps=4, progress_every=0)
    sim = _simulation(comm, _tank(0.05, width=0.2, depth=0.2))
    sim.run(np.inf, max_steps=2, progress_every=0)        # no output yet
    sim.output(out, every=1)
    sim.run(np.inf, max_steps=2, progress_every=0)
    comm.barrier()
    header, *rows = _csv_rows(out / "pfem_diagnostics.csv")
    assert [int(r[header.index("step")]) for r in rows] == [3, 4]
    assert len(list(out.glob("pfem_mesh_*.vtu"))) == 2
    # A second output() call into the folder it writes goes on with it.
    sim.output(out, every=1)
    sim.run(np.inf, max_steps=1, progress_every=0)
    comm.barrier()
    header, *rows = _csv_rows(out / "pfem_diagnostics.csv")
    assert [int(r[header.index("step")]) for r in rows] == [3, 4, 5]
    assert len(list(out.glob("pfem_mesh_*.vtu"))) == 3


@pytest.mark.parametrize("value, described", [
    (np.zeros(3), r"an array of shape \(3,\)"),
    ([1.0, 2.0], "a list of 2 entries"),
    ("high", "a str 'high'"),
    (None, "a NoneType"),
])
def test_an_extractor_column_that_is_not_a_number_is_refused_in_its_step(comm, value, described):
    # Before, an array was accepted every step, and the run failed at its first
    # checkpoint ("can only convert an array of size 1 to a Python scalar", from the
    # history's JSON), naming neither the extractor nor the column.
    def probe(sim):
        return {"depth": np.float32(0.2), "wet": np.bool_(True), "probe": value if sim.step_count == 2 else 0.0}

    sim = _simulation(comm, _tank(0.05, width=0.2, depth=0.2), extractors=[probe])
    with pytest.raises(TypeError, match=f"extractor 0 \\(probe\\) column 'probe' is {described}; "
                                        "a column is one number a step"):
        sim.run(np.inf, max_steps=3, progress_every=0)
    assert sim.step_count == 2 and len(sim.history) == 1


def _front(sim):
    return {"front": sim.cloud.x[:, 0].max()}


@pytest.mark.parametrize("extractors, message", [
    (_front, r"extractors must be a list of callables f\(sim\) -> dict, got function; "
             r"write extractors=\[_front\]"),
    (None, "extractors must be a list of callables .*, got NoneType; leave it out, or give"),
    ({"front": 1.0}, "extractors must be a list of callables .*, got dict"),
])
def test_extractors_that_are_not_a_list_are_refused(comm, extractors, message):
    # Before: "'function' object is not iterable", "'NoneType' object is not iterable".
    with pytest.raises(TypeError, match=message):
        _simulation(comm, _tank(0.05, width=0.2, depth=0.2), extractors=extractors)


def test_a_file_that_is_not_a_fitting_checkpoint_is_a_clear_error(comm, shared_tmp):
    sim = _simulation(comm, _tank(0.05, width=0.2, depth=0.2))
    junk, other, deep = shared_tmp / "junk.npz", shared_tmp / "other.npz", shared_tmp / "3d.npz"
    empty = shared_tmp / "empty.npz"
    if comm.rank == 0:
        junk.write_text("not numpy")
        empty.write_bytes(b"")
        np.savez(other, a=np.zeros(3))
    comm.barrier()
    with pytest.raises(ValueError, match="is not a pfem-dolfinx checkpoint: it is empty"):
        sim.restore(empty)
    # Text: numpy took it for a pickle, and its message advised allow_pickle=True.
    for path, message in ((junk, r"is not a pfem-dolfinx checkpoint: it is not an .npz "
                                 r"archive \(it starts with b'not nu'\)"),
                          (other, r"is not a pfem-dolfinx checkpoint: it has no \['x', 't'")):
        with pytest.raises(ValueError, match=message):
            sim.restore(path)
    column = _simulation(comm, lattice_tank_3d(), FluidSettings(gravity=(0.0, 0.0, -G)))
    column.checkpoint(deep)
    with pytest.raises(ValueError, match="checkpoint's cloud is 3-D, this simulation is 2-D"):
        sim.restore(deep)
    with pytest.raises(FileNotFoundError):
        sim.restore(shared_tmp / "missing.npz")
    with pytest.raises(TypeError, match="a checkpoint path is a str or a path, got int 123"):
        sim.restore(123)      # numpy's own TypeError named neither the path nor the call
    assert sim.step_count == 0 and sim.t == 0.0     # nothing changed


@pytest.mark.parametrize("damage", ["truncated", "bad array", "bad history"])
def test_a_truncated_or_corrupt_checkpoint_is_a_clear_error(comm, shared_tmp, damage):
    # Before: zipfile.BadZipFile ("File is not a zip file") from np.load, or "Bad CRC-32
    # for file 'v.npy'" later, from reading the array.
    import zipfile

    sim = _run(comm, _tank(0.05, width=0.2, depth=0.2), 1)
    path = shared_tmp / f"{damage.replace(' ', '_')}.npz"
    sim.checkpoint(path)
    comm.barrier()
    if comm.rank == 0:
        data = bytearray(path.read_bytes())
        if damage == "truncated":
            del data[len(data) // 2:]
        else:       # the last byte of one array's data: the archive itself is whole
            members = zipfile.ZipFile(path).infolist()
            k = [m.filename for m in members].index("v.npy" if damage == "bad array" else "history.npy")
            data[members[k + 1].header_offset - 1] ^= 0xFF
        path.write_bytes(bytes(data))
    comm.barrier()
    fresh = _simulation(comm, _tank(0.05, width=0.2, depth=0.2))
    message = {"truncated": "is not a pfem-dolfinx checkpoint .numpy could not read it",
               "bad array": "is not a pfem-dolfinx checkpoint: its array 'v' could not be read",
               "bad history": "is not a pfem-dolfinx checkpoint: its array 'history' could not"}
    with pytest.raises(ValueError, match=message[damage]):
        fresh.restore(path)
    assert fresh.step_count == 0 and fresh.t == 0.0     # nothing changed


def _edited(data: dict) -> dict:
    """Hand edits of a checkpoint, each by what it breaks."""
    n = len(data["x"])
    nan_at_3 = np.arange(n)[:, None] == 3
    return {
        "v short": dict(v=data["v"][:-1]),
        "kind short": dict(kind=data["kind"][:-1]),
        "x flat": dict(x=data["x"][:, 0]),
        "x nan": dict(x=np.where(nan_at_3, np.nan, data["x"])),
        "v nan": dict(v=np.where(nan_at_3, np.nan, data["v"])),
        "t negative": dict(t=np.array(-1.0)),
        "t nan": dict(t=np.array(np.nan)),
        "t two": dict(t=np.array([1.0, 2.0])),
        "step fraction": dict(step=np.array(2.5)),
        "dt negative": dict(dt_limit=np.array(-1e-3)),
        "volume0 zero": dict(volume0=np.array(0.0)),
        "history dict": dict(history=np.frombuffer(__import__("zlib").compress(b'{"a": 1}'), np.uint8)),
        "no v": dict(v=None),
        "no kind": dict(kind=None),
    }


_EDIT_MESSAGES = {
    "v short": r"the checkpoint's v has shape \(\d+, 2\), expected \(\d+, 2\) like x",
    "kind short": r"the checkpoint's kind has shape",
    "x flat": r"the checkpoint's 'x' has shape \(\d+,\); it must have 2 axes",
    "x nan": r"the checkpoint's x has 1 non-finite .* particle\(s\) \[3\]",
    "v nan": r"the checkpoint's v has 1 non-finite .* particle\(s\) \[3\]",
    "t negative": r"the checkpoint's 't' must be a time >= 0, got -1.0",
    "t nan": r"the checkpoint's 't' must be a time >= 0, got nan",
    "t two": r"the checkpoint's 't' must be a time >= 0, got an array of shape \(2,\)",
    "step fraction": r"the checkpoint's 'step' must be a step count, a whole number >= 0, got 2.5",
    "dt negative": r"the checkpoint's 'dt_limit' must be a time step > 0, got -0.001",
    "volume0 zero": r"the checkpoint's 'volume0' must be a volume > 0, got 0.0",
    "history dict": r"the checkpoint's 'history' must be a list of diagnostics rows \(dicts\), got dict",
    "no v": r"is not a pfem-dolfinx checkpoint: it has no \['v'\]",
    "no kind": r"is not a pfem-dolfinx checkpoint: it has no \['kind'\]",
}


def test_a_hand_edited_checkpoint_is_refused_by_key(comm, shared_tmp):
    # Before: t = NaN, step = -3 and dt_limit = -1e-3 ran on (the last stepped back in
    # time), volume0 = 0 was a ZeroDivisionError in the first step, a history of a dict
    # an AttributeError there, a missing 'v' a KeyError, and the cloud's errors did not
    # say they came from the file.
    sim = _run(comm, _tank(0.05, width=0.2, depth=0.2), 2)
    path = shared_tmp / "good.npz"
    sim.checkpoint(path)
    comm.barrier()
    with np.load(path) as data:
        good = {key: data[key] for key in data.files}
    fresh = _simulation(comm, _tank(0.05, width=0.2, depth=0.2))
    for label, change in _edited(good).items():
        edited = {key: value for key, value in {**good, **change}.items() if value is not None}
        bad = shared_tmp / f"{label.replace(' ', '_')}.npz"
        if comm.rank == 0:
            np.savez(bad, **edited)
        comm.barrier()
        with pytest.raises(ValueError, match=_EDIT_MESSAGES[label]):
            fresh.restore(bad)
        assert fresh.step_count == 0 and fresh.t == 0.0, label     # nothing changed
    fresh.restore(path)                      # the checkpoint as written still restores
    assert fresh.step_count == 2 and fresh.t == sim.t


@pytest.mark.parametrize("kwargs, message", [
    (dict(rho=0.0), "rho must be a positive"),
    (dict(mu=-1e-3), "mu must be a positive"),
    (dict(gravity=(0.0,)), "gravity must have 2 or 3"),
    (dict(gravity=(0.0, float("nan"))), "gravity must have 2 or 3 finite"),
    (dict(tau="kratos"), "tau must be one of"),
    (dict(tau_inertia=0.0), "tau_inertia must be a positive"),
    (dict(tau_inertia=float("nan")), "tau_inertia must be a positive"),
    (dict(retry_tau_inertia=0.0), "retry_tau_inertia must be a positive"),
    (dict(retry_tau_inertia="2"), "retry_tau_inertia must be a positive"),
    (dict(pressure_operator="exact"), "pressure_operator must be one of"),
    (dict(max_iterations=0), "max_iterations must be an integer"),
    (dict(tolerance=2.0), "tolerance must be in"),
    (dict(pressure_tolerance=0.0), "pressure_tolerance must be in"),
    (dict(pressure_tolerance=float("nan")), "pressure_tolerance must be in"),
    (dict(pressure_tolerance=1.0), "pressure_tolerance must be in"),
    (dict(projection="none"), "projection must be"),
    (dict(pressure_operator="laplacian"), "projection='implicit' needs"),
    (dict(remesh_projection="yes"), "remesh_projection must be True or False"),
])
def test_bad_fluid_settings_name_the_problem(kwargs, message):
    with pytest.raises(ValueError, match=message):
        FluidSettings(**kwargs)


def test_the_bounded_tau_takes_0_8_of_kratos_inertial_term_in_2d_and_2_in_3d():
    # 1/tau = 8 mu/(3 h^2) + c rho/dt: c = 0.8 in 2-D, below Kratos' PFEM fluid
    # elements' 1 (fewer single-node peaks, docs/measured.md), 2 in 3-D (the column's
    # drift); a step that does not converge is retried with c = 2 first.
    assert FluidSettings(gravity=(0.0, -9.81)).tau_inertia_factor() == 0.8
    assert FluidSettings(gravity=(0.0, 0.0, -9.81)).tau_inertia_factor() == 2.0
    assert FluidSettings(tau_inertia=2).tau_inertia_factor() == 2.0
    assert FluidSettings().retry_tau_inertia == 2.0


def test_a_step_solved_with_another_c_equals_the_settings_with_that_c(comm, monkeypatch):
    # The retry's c is a constant of the compiled forms: the same step with the
    # override and with settings that carry that c gives the same state.
    cloud = _column_collapse()
    solve, states = FractionalStep.solve, []
    for settings, override in [(FluidSettings(tau_inertia=2.0), None), (FluidSettings(), 2.0),
                               (FluidSettings(), None)]:
        monkeypatch.setattr(FractionalStep, "solve", lambda self, *args, tau_inertia=None, **kw:
                            solve(self, *args, tau_inertia=override or tau_inertia, **kw))
        sim = _run(comm, cloud, 2, settings)
        states.append((sim.cloud.x.copy(), sim.cloud.p.copy()))
    (x2, p2), (x_override, p_override), (x_default, p_default) = states
    assert np.allclose(x_override, x2, rtol=0, atol=1e-12)
    assert np.allclose(p_override, p2, rtol=0, atol=1e-6 * np.abs(p2).max())
    # and c matters: the default 0.8 is another tau
    assert np.abs(p_default - p2).max() > 1e-4 * np.abs(p2).max()


@pytest.mark.parametrize("stiffer, tau, expected", [(2.0, "bounded", [None, 2.0]),
                                                    (None, "bounded", [None, None]),
                                                    (0.5, "bounded", [None, None]),
                                                    (2.0, "paper", [None, None])],
                         ids=["retry_with_c_2", "no_such_retry", "not_smaller", "paper_tau"])
def test_a_step_that_does_not_converge_is_first_retried_with_a_larger_c(comm, monkeypatch,
                                                                        stiffer, tau, expected):
    # The first attempt is made to fail; the retry keeps the dt and takes the larger
    # c (faster iterations), or, without retry_tau_inertia, the lagged projection.
    solve, calls = FractionalStep.solve, []

    def failing_once(self, *args, tau_inertia=None, **kw):
        calls.append((tau_inertia, args[6], args[7]))
        x, v, p, result = solve(self, *args, tau_inertia=tau_inertia, **kw)
        if len(calls) == 1:
            result.converged, result.failure = False, "not converged in 20 iterations"
        return x, v, p, result

    monkeypatch.setattr(FractionalStep, "solve", failing_once)
    sim = _run(comm, _column_collapse(), 1, FluidSettings(retry_tau_inertia=stiffer, tau=tau))
    assert [c for c, _, _ in calls] == expected
    assert calls[0][1] == calls[1][1]     # the same dt
    assert calls[1][2] == (None if expected[1] else "lagged")
    assert sim.history[0]["retries"] == 1


@pytest.mark.parametrize("kwargs, message", [
    (dict(dt_max=0.0), "dt_max must be positive"),
    (dict(courant=1.5), "courant must be in"),
    (dict(dt_min=1.0), "dt_min must be in"),
    (dict(retries=-1), "retries must be"),
    (dict(growth=1.0), "growth must be"),
    (dict(inversion_margin=1.0), "inversion_margin must be in"),
    (dict(inversion_margin=float("nan")), "inversion_margin must be in"),
])
def test_bad_time_settings_name_the_problem(kwargs, message):
    with pytest.raises(ValueError, match=message):
        TimeSettings(**kwargs)


@pytest.mark.parametrize("kwargs, message", [
    (dict(remove_distance=-0.1), "remove_distance"),
    (dict(remove_distance=1.0), "remove_distance"),
    (dict(insert_factor=1.0), "insert_factor"),
    (dict(wall_distance=-0.5), "wall_distance"),
    (dict(insert_at_walls=1), "insert_at_walls"),
    (dict(wall_refinement=0.0), "wall_refinement"),
    (dict(wall_refinement=1.5), "wall_refinement"),
    (dict(wall_refinement=float("nan")), "wall_refinement"),
    (dict(wall_refinement_band=0.0), "wall_refinement_band"),
    (dict(wall_refinement_band=float("inf")), "wall_refinement_band"),
])
def test_bad_cloud_health_settings_name_the_problem(kwargs, message):
    with pytest.raises(ValueError, match=message):
        RemeshSettings(**kwargs)


def test_settings_take_numpy_numbers_as_numbers():
    # Before: "rho must be a positive number, got 1000.0" for np.float32(1000), and the
    # same for np.int64 in the integer fields. They are kept as Python numbers.
    from pfem_dolfinx.fluid import Fluid

    fluid = FluidSettings(rho=np.float32(1000), mu=np.float64(1e-3), max_iterations=np.int64(20),
                          tolerance=np.float32(1e-4), gravity=np.array([0.0, -G]))
    assert (fluid.rho, fluid.max_iterations, fluid.gravity) == (1000.0, 20, (0.0, -G))
    assert type(fluid.rho) is float and type(fluid.max_iterations) is int
    assert FluidSettings(fluids=[Fluid(np.float32(800), np.int64(1))]).fluids[0] == Fluid(800.0, 1.0)
    assert RemeshSettings(alpha=np.int64(2), keep_dry_wall_cells=np.bool_(True)).alpha == 2.0
    assert RemeshSettings(alpha=np.float32(1.4)).alpha == pytest.approx(1.4)
    times = TimeSettings(dt_max=np.float32(4e-3), retries=np.int64(3))
    assert type(times.dt_max) is float and times.retries == 3


@pytest.mark.parametrize("make, kwargs, message", [
    (TimeSettings, dict(dt_max="5e-3"), r"TimeSettings.dt_max must be a positive number, got '5e-3' \(str\)"),
    (TimeSettings, dict(dt_max=None), r"TimeSettings.dt_max must be a positive number, got None"),
    (TimeSettings, dict(dt_max=True), r"TimeSettings.dt_max must be a positive number, got True \(bool\)"),
    (TimeSettings, dict(courant="0.5"), "TimeSettings.courant must be a number in"),
    (TimeSettings, dict(growth=None), "TimeSettings.growth must be a number above 1"),
    (TimeSettings, dict(inversion_margin="0.8"), "TimeSettings.inversion_margin must be"),
    (TimeSettings, dict(retries=True), "TimeSettings.retries must be a non-negative integer, got True"),
    (FluidSettings, dict(rho=True), r"FluidSettings.rho must be a positive number, got True \(bool\)"),
    (FluidSettings, dict(tolerance="1e-4"), "FluidSettings.tolerance must be a number in"),
    (FluidSettings, dict(tolerance=None), "FluidSettings.tolerance must be a number in"),
    (FluidSettings, dict(max_iterations=True), "FluidSettings.max_iterations must be an integer"),
    (FluidSettings, dict(pressure_tolerance="1e-3"), "FluidSettings.pressure_tolerance must be"),
    (FluidSettings, dict(gravity=None), "FluidSettings.gravity must be a tuple of 2 or 3"),
    (FluidSettings, dict(gravity=-G), "FluidSettings.gravity must be a tuple of 2 or 3"),
    (FluidSettings, dict(gravity=("0", "-9.81")), "FluidSettings.gravity must be a tuple of 2 or 3"),
    (FluidSettings, dict(fluids=None), "FluidSettings.fluids must be a tuple or list of Fluid"),
    (FluidSettings, dict(free_surface_pressure="no"), "free_surface_pressure must be True or False"),
    (FluidSettings, dict(reuse_operator="no"), "reuse_operator must be True or False"),
    (FluidSettings, dict(reuse_preconditioner=1), "reuse_preconditioner must be True or False"),
    (FluidSettings, dict(inexact_increments=None), "inexact_increments must be True or False"),
    (FluidSettings, dict(petsc_options=None), "FluidSettings.petsc_options must be a dict"),
    (FluidSettings, dict(petsc_options=[("ksp_type", "cg")]), "petsc_options must be a dict"),
    (FluidSettings, dict(petsc_prefix=3), "FluidSettings.petsc_prefix must be a str"),
    (RemeshSettings, dict(alpha=True), "RemeshSettings.alpha must be a positive number, got True"),
    (RemeshSettings, dict(insert_factor=False), "RemeshSettings.insert_factor must be"),
    (RemeshSettings, dict(volume_recovery_offset=True), "volume_recovery_offset must be"),
    (RemeshSettings, dict(wall_distance="0.5"), "RemeshSettings.wall_distance must be a number"),
    (RemeshSettings, dict(keep_dry_wall_cells="no"), "keep_dry_wall_cells must be True, False or None"),
], ids=lambda v: v.__name__ if isinstance(v, type) else None)
def test_settings_of_the_wrong_type_name_the_field(make, kwargs, message):
    # Before: TypeErrors that named no field ("must be real number, not str"), bools
    # taken as 1 and 0, and keep_dry_wall_cells="no" taken as True.
    with pytest.raises(ValueError, match=message):
        make(**kwargs)


def test_pressure_tolerance_defaults_depend_on_the_dimension_and_a_given_one_wins():
    assert FluidSettings().pressure_stop() == 1e-3
    assert FluidSettings(gravity=(0.0, 0.0, -G), tolerance=2e-4).pressure_stop() == 2e-4
    assert FluidSettings(pressure_tolerance=5e-5).pressure_stop() == 5e-5


def test_the_pressure_ksp_tolerance_follows_the_pressure_tolerance_and_a_given_one_wins(comm):
    from pfem_dolfinx.fluid import FractionalStep

    assert FluidSettings().pressure_ksp_rtol() == pytest.approx(1e-5)
    assert FluidSettings(gravity=(0.0, 0.0, -G)).pressure_ksp_rtol() == pytest.approx(1e-6)
    ksp = FractionalStep(comm, FluidSettings())._pressure_ksp()
    assert ksp.getTolerances()[0] == pytest.approx(1e-5)
    ksp.destroy()
    given = FluidSettings(petsc_options={"ksp_rtol": 1e-9})
    ksp = FractionalStep(comm, given)._pressure_ksp()
    assert ksp.getTolerances()[0] == pytest.approx(1e-9)
    ksp.destroy()


def test_given_petsc_options_go_on_top_of_the_default_ones(comm):
    # Given alone, one option replaced them all: {"ksp_view": None} ran GMRES with ILU,
    # PETSc's own defaults, instead of CG with block-Jacobi/ICC.
    from pfem_dolfinx.fluid import PRESSURE_KSP_OPTIONS, FractionalStep

    settings = FluidSettings(petsc_options={"ksp_max_it": 50})
    assert settings.pressure_options() == {**PRESSURE_KSP_OPTIONS, "ksp_max_it": 50}
    ksp = FractionalStep(comm, settings)._pressure_ksp()
    assert (ksp.getType(), ksp.getPC().getType()) == ("cg", "bjacobi")
    assert ksp.getTolerances()[1:] == pytest.approx((1e-14, ksp.getTolerances()[2], 50))
    ksp.destroy()
    ksp = FractionalStep(comm, FluidSettings(petsc_options={"ksp_type": "minres"}))._pressure_ksp()
    assert (ksp.getType(), ksp.getPC().getType()) == ("minres", "bjacobi")
    ksp.destroy()


def test_each_solver_gets_its_own_petsc_options_and_the_command_line_wins(comm):
    from petsc4py import PETSc

    from pfem_dolfinx.fluid import FractionalStep

    # Before, the first solver's options stayed in PETSc's database and every later
    # solver with the same prefix ran with them.
    gmres = FractionalStep(comm, FluidSettings(petsc_options={"ksp_type": "gmres", "pc_type": "jacobi"}))
    plain = FractionalStep(comm, FluidSettings())
    for solver, (ksp_type, pc_type) in ((gmres, ("gmres", "jacobi")), (plain, ("cg", "bjacobi")),
                                        (gmres, ("gmres", "jacobi"))):
        ksp = solver._pressure_ksp()
        assert (ksp.getType(), ksp.getPC().getType()) == (ksp_type, pc_type)
        ksp.destroy()
    assert not any(name.startswith("pfem_pressure_") for name in PETSc.Options().getAll())
    # A name already in the database (the command line, PETSC_OPTIONS) wins, and stays.
    PETSc.Options().setValue("pfem_pressure_ksp_type", "minres")
    try:
        ksp = gmres._pressure_ksp()
        assert ksp.getType() == "minres" and ksp.getPC().getType() == "jacobi"
        ksp.destroy()
        assert PETSc.Options().getString("pfem_pressure_ksp_type") == "minres"
    finally:
        PETSc.Options().delValue("pfem_pressure_ksp_type")


@pytest.mark.parametrize("options, message", [
    ({"ksp_type": "nonexistent"}, "Unable to find requested KSP type nonexistent"),
    ({"pc_type": "nonexistent"}, "Unknown type"),
    ({"ksp_rtol": "abc"}, "were refused by PETSc"),
])
def test_petsc_options_that_petsc_refuses_stop_the_set_up(comm, options, message):
    from pfem_dolfinx.fluid import FractionalStep

    with pytest.raises(ValueError, match=message):
        FractionalStep(comm, FluidSettings(petsc_options=options))


def test_cloud_health_defaults_depend_on_the_dimension_and_given_values_win():
    assert RemeshSettings().cloud_health(2) == (0.5, 0.5, 2.0)
    assert RemeshSettings().cloud_health(3) == (0.2, 0.2, 3.0)
    given = RemeshSettings(remove_distance=0.3, insert_factor=0)
    assert given.cloud_health(2) == (0.3, 0.5, 0.0)
    assert given.cloud_health(3) == (0.3, 0.2, 0.0)
    assert RemeshSettings().inserts_at_walls(2) and not RemeshSettings().inserts_at_walls(3)
    assert RemeshSettings(insert_at_walls=True).inserts_at_walls(3)
    assert not RemeshSettings(insert_at_walls=False).inserts_at_walls(2)


class _ContactShape:
    """One cell of a floor wall node and two fluid nodes, no node on the free surface."""
    cells = np.array([[0, 1, 2]])
    atmospheric = free_surface = np.zeros(0, dtype=np.int64)


def _contact_cell(height):
    cloud = ParticleCloud([[0.5, 0.0], [0.0, height], [1.0, height]], 0.1,
                          kind=[Kind.WALL, Kind.FLUID, Kind.FLUID], material=[0, 1, 1])
    cloud.v[1:] = [2.0, 0.0]
    return cloud


def test_a_grown_cell_of_the_contact_layer_gets_a_particle():
    from pfem_dolfinx.cloud_health import insertions

    cloud = _contact_cell(1.0)
    new = insertions(cloud, _ContactShape(), 2.0, at_walls=True, wall_distance=0.5)
    assert new.n == 1
    assert np.allclose(new.x[0], [0.5, 2 / 3])
    # The velocity interpolated at the centroid counts the no-slip wall node's zero;
    # the material is the fluid's, which the wall node has no vote in.
    assert np.allclose(new.v[0], [4 / 3, 0.0]) and new.material[0] == 1
    assert insertions(cloud, _ContactShape(), 2.0, at_walls=False, wall_distance=0.5) is None


def test_no_particle_goes_into_a_contact_cell_at_the_free_surface_or_near_the_wall():
    from pfem_dolfinx.cloud_health import insertions

    at_surface = _ContactShape()
    # As an AlphaShape has it: a free-surface node is atmospheric too.
    at_surface.free_surface = at_surface.atmospheric = np.array([2])
    assert insertions(_contact_cell(1.0), at_surface, 2.0, True, 0.5) is None
    # Flat against the floor: the centroid is 0.053 from the wall node, below
    # 1.2 * 0.5 h = 0.06, and the next step would take the particle back out.
    assert insertions(_contact_cell(0.08), _ContactShape(), 2.0, True, 0.5) is None
    assert insertions(_contact_cell(0.08), _ContactShape(), 2.0, True, 0.4).n == 1


def _floor_pockets(sim, a):
    """Floor wall nodes wetted only by free-surface particles (atmospheric) in the mesh
    the next step will use, with more than 6 h of water above them and floor wetted by
    the body of the water further on: the free surface of an air pocket shut in under
    the flow, which makes a pressure blob when it closes. Under a surge tongue that
    rides on the floor's contact cells ahead of the nose, with nothing wetted beyond
    it, the air is open to the atmosphere ahead. The front is that of the water in the
    mesh: a droplet flying ahead of it would take the floor under the surge tip into
    the count."""
    from pfem_dolfinx import alpha_shape

    cloud = sim.cloud
    h = cloud.h.max()
    fluid = cloud.kind == Kind.FLUID
    water = fluid & ~sim.flying
    front = cloud.x[water & (cloud.x[:, 1] < 0.5 * a), 0].max()
    on_floor = (cloud.kind == Kind.WALL) & (np.abs(cloud.x[:, 1]) < 1e-9)
    floor = np.flatnonzero(on_floor & (cloud.x[:, 0] > 3 * h) & (cloud.x[:, 0] < front - 4 * h))
    shape = alpha_shape(cloud, sim.remesh, np.array([0.0, 1.0]))
    wetted = np.zeros(cloud.n, dtype=bool)
    wetted[shape.cells.ravel()] = True
    wetted[shape.atmospheric] = False
    wetted &= on_floor
    pockets = 0
    for i in np.intersect1d(floor, shape.atmospheric):
        above = water & (np.abs(cloud.x[:, 0] - cloud.x[i, 0]) < h)
        shut = (wetted & (cloud.x[:, 0] > cloud.x[i, 0])).any()
        pockets += int(shut and above.any() and cloud.x[above, 1].max() > 6 * h)
    return pockets


def test_the_dam_break_opens_no_air_pocket_under_the_flow(comm):
    # The benchmark case (a/38, tank 4a) to t = 0.25 s, while the flow stretches along
    # the no-slip floor. Without insertion in the contact layer 49 of its 208 steps
    # had such a pocket (by the measure before it told shut pockets from a tongue
    # open ahead; 76 steps by this one, 21 with the paper's p = 0 at dry wall nodes),
    # and closing them made pressure blobs up to 2.27 rho g 2a (5 steps over 3 kPa);
    # with it none, and at most 0.87 rho g 2a.
    a = 0.146
    h = a / 38
    cloud = ParticleCloud.concatenate([geometry.box([h, h], [a, 2 * a], h),
                                       geometry.tank([4 * a + h, 3 * a], h, layers=2)])
    sim = Simulation(comm, cloud, FluidSettings(gravity=(0.0, -G)),
                     RemeshSettings(alpha=1.4, backend="auto"),
                     TimeSettings(dt_max=5e-3, courant=1.0))
    pockets = 0
    while sim.t < 0.25:
        sim.step(0.25)
        pockets += _floor_pockets(sim, a)
    assert pockets == 0
    assert max(r["p_max"] for r in sim.history) < 1.5 * 1000.0 * G * 2 * a


def _toe_acceleration(comm, resolution, dt=1e-4):
    a = 0.146
    h = a / resolution
    cloud = ParticleCloud.concatenate([geometry.box([h, h], [a, 2 * a], h),
                                       geometry.tank([2 * a + h, 3 * a], h, layers=2)])
    sim = Simulation(comm, cloud, FluidSettings(gravity=(0.0, -G)),
                     RemeshSettings(alpha=1.4, backend="triangle"), TimeSettings(dt_max=dt))
    sim.step(dt)
    c = sim.cloud
    bottom = np.flatnonzero((c.kind == Kind.FLUID) & (c.x[:, 1] < 1.5 * h))
    toe = bottom[np.argmax(c.x[bottom, 0])]
    return c.v[toe, 0] / sim.t / G


def test_the_toe_of_the_dam_break_starts_with_a_logarithmic_singularity(comm):
    # Where the column's free surface meets the floor, the initial pressure near the
    # corner is p = -(2 rho g / pi) xi ln(xi) + O(xi) along the floor (xi the distance
    # from the corner; harmonic, p = 0 on the free surface, dp/dy = -rho g on the
    # floor), so the horizontal acceleration grows like (2 g / pi) ln(1 / xi): every
    # halving of h starts the toe faster by the same amount, (2 / pi) ln 2 g = 0.44 g
    # in the limit (measured 0.34-0.37 g from a/19 to a/154). The toe's first
    # acceleration does not converge in h; its position does, as the singular region
    # shrinks with h (README, the two resolutions).
    # On Triangle's mesh of the lattice: it splits every square the same way, where
    # Qhull breaks the cocircular ties case by case and the toe's own cell decides its
    # acceleration (0.34 and 0.17 g for the two halvings; with a 0.01 h jitter, which
    # both backends mesh alike, 0.15-0.55 g, by the seed).
    pytest.importorskip("triangle")
    coarse, middle, fine = (_toe_acceleration(comm, r) for r in (19, 38, 77))
    first, second = middle - coarse, fine - middle
    assert 0.25 < first < 0.55 and 0.25 < second < 0.55
    assert abs(second / first - 1) < 0.25


def _kicked_tank(comm, remesh_projection):
    """A settled tank in which one interior particle is given 0.5 m/s downwards, as a
    splash merging with the pool leaves one: v^n is not divergence-free there."""
    # Jittered: on an exact lattice every square is a cocircular tie, and rounding picks
    # its diagonal differently on 1 and 2 ranks.
    sim = _run(comm, _tank(jitter=0.1), 20, FluidSettings(remesh_projection=remesh_projection))
    c = sim.cloud
    fluid = np.flatnonzero(c.kind == Kind.FLUID)
    node = fluid[np.argmin(np.linalg.norm(c.x[fluid] - [0.2, 0.16], axis=1))]
    c.v[node] = [0.0, -0.5]
    sim.step()
    disturbance = np.abs(c.p[fluid] - 1000.0 * G * (0.32 - c.x[fluid, 1])).max()
    return disturbance, c.v[node].copy(), sim.history[-1]["p_remesh_max"]


def test_the_remesh_projection_takes_the_divergence_of_v_n_out_of_the_pressure(comm):
    # Without the projection the step's pressure stops the divergent motion: the
    # pressure around the node moves 0.94 kPa off hydrostatic. With it a velocity
    # correction does that before Step 1, the pressure moves 0.35 kPa, the impulse is
    # reported (0.94 kPa over the step), and the node ends with nearly the same
    # velocity (0.367 against 0.404 m/s down).
    plain, v_plain, none = _kicked_tank(comm, False)
    projected, v_projected, impulse = _kicked_tank(comm, True)
    assert none == 0.0
    assert projected < 0.5 * plain
    assert impulse == pytest.approx(plain, rel=0.3)
    assert np.linalg.norm(v_projected - v_plain) < 0.1 * 0.5


def test_a_pair_closer_than_the_remove_distance_is_merged():
    # Two fluid particles 0.4 h apart in a lattice of spacing h: merged with the 2-D
    # default (0.5 h), kept with 0.2 h.
    from pfem_dolfinx.cloud_health import removals

    h = 0.1
    cloud = ParticleCloud.concatenate([geometry.box([0.0, 0.0], [0.5, 0.5], h),
                                       ParticleCloud([[0.24, 0.2]], h)])
    escaped = np.zeros(cloud.n, bool)
    removed = removals(cloud, RemeshSettings(), escaped)
    assert removed.tolist() == [cloud.n - 1]
    kept = removals(cloud, RemeshSettings(remove_distance=0.2), escaped)
    assert kept.size == 0


def test_no_fluid_is_a_clear_error(comm):
    with pytest.raises(ValueError, match="no fluid particles"):
        Simulation(comm, geometry.tank([1.0, 1.0], 0.1))


@pytest.mark.parametrize("change, message", [
    (lambda c: c.v.__setitem__((3, 0), np.inf), r"v has 1 non-finite .* particle\(s\) \[3\]"),
    (lambda c: c.p.__setitem__(2, np.nan), r"p has 1 non-finite .* particle\(s\) \[2\]"),
    (lambda c: c.h.__setitem__(4, 0.0), "h must be positive, got 0.0 at particle 4"),
    (lambda c: c.x.__setitem__((1, 1), np.nan), r"x has 1 non-finite .* particle\(s\) \[1\]"),
], ids=["inf v", "nan p", "zero h", "nan x"])
def test_a_cloud_changed_in_place_is_checked_by_the_simulation(comm, change, message):
    # Before, a NaN velocity set after the cloud was made ended in "pressure KSP
    # failed (reason -9) even with dt = 0" after six retries.
    cloud = _tank(0.05, width=0.2, depth=0.2)
    change(cloud)
    with pytest.raises(ValueError, match=message):
        Simulation(comm, cloud)


def test_fluid_beside_every_wall_is_a_clear_error_and_fluid_above_the_tank_is_not(comm):
    # The tank spans x in [-0.1, 0.36] (two layers of 0.05 m): a particle at x = 5 m
    # would fall past every wall, one high above the tank falls into it.
    cloud = _tank(0.05, width=0.2, depth=0.2)
    high = cloud.copy()
    high.x[5] = [0.1, 5.0]
    Simulation(comm, high)
    cloud.x[5] = [5.0, 5.0]
    with pytest.raises(ValueError, match=r"1 fluid particle\(s\) start beside every wall, e.g. particle 5"):
        Simulation(comm, cloud)


def test_fluid_far_denser_than_its_h_is_a_clear_error(comm):
    # h ten times the spacing (a unit slip): the first step merged the fluid away and
    # said only "no fluid particle is left".
    h = 0.04
    tank = geometry.tank([0.5, 0.4], h, layers=2)
    dense = geometry.box([h, h], [0.2, 0.2], h / 10)
    dense.h[:] = h
    with pytest.raises(ValueError, match=r"median nearest distance is 0.1 times their h"):
        Simulation(comm, ParticleCloud.concatenate([dense, tank]))


def test_fluid_that_starts_against_a_wall_is_a_clear_error(comm):
    # The first step's cloud health would remove it with its water: a box a quarter
    # spacing off the floor lost 11 of 36 particles, 4.5 % of its volume.
    h = 0.04
    tank = geometry.tank([0.5, 0.4], h, layers=2)
    low = ParticleCloud.concatenate([geometry.box([h, 0.25 * h], [0.2, 0.2], h), tank])
    with pytest.raises(ValueError, match=r"fluid particle\(s\) start closer to a wall than "
                                         r"wall_distance = 0.5 h, e.g. particle 0"):
        Simulation(comm, low)
    # Past half a spacing the first step keeps it (a lattice h off is the usual start).
    Simulation(comm, ParticleCloud.concatenate([geometry.box([h, 0.6 * h], [0.2, 0.2], h), tank]))


@pytest.mark.parametrize("where", ["between the layers", "beyond the wall", "below the floor"])
def test_fluid_that_starts_behind_a_wall_is_a_clear_error(comm, where):
    # During a run such particles escaped and are removed; at the start they are a
    # set-up mistake, and removing them would silently take water away.
    h = 0.04
    corner = {"between the layers": [1.0 + 0.5 * h, 0.4], "beyond the wall": [1.0 + 1.6 * h, 0.4],
              "below the floor": [0.5, -3 * h]}[where]
    stray = geometry.box(corner, [corner[0] + 0.5 * h, corner[1] + 0.5 * h], h)
    cloud = ParticleCloud.concatenate([geometry.box([h, h], [0.4, 0.4], h), stray,
                                       geometry.tank([1.0, 1.0], h, layers=2)])
    with pytest.raises(ValueError, match=r"start inside or behind a wall .* particle \d+ at"):
        Simulation(comm, cloud, FluidSettings(gravity=(0.0, -G)))


@pytest.mark.parametrize("kwargs, message", [
    (dict(t_end=float("nan")), "t_end must be a number"),
    (dict(t_end="1"), "t_end must be a number"),
    (dict(t_end=np.inf), "t_end = inf needs max_steps"),
    (dict(t_end=1.0, max_steps=-1), "max_steps must be None or an integer"),
    (dict(t_end=1.0, max_steps=2.5), "max_steps must be None or an integer"),
    (dict(t_end=1.0, progress_every=-5), "progress_every must be an integer"),
    (dict(t_end=1.0, checkpoint_every=10), "checkpoint_every=10 needs a checkpoint_path"),
])
def test_bad_run_arguments_name_the_problem_before_any_step(comm, kwargs, message):
    sim = _simulation(comm, _tank(0.05, width=0.2, depth=0.2))
    with pytest.raises(ValueError, match=message):
        sim.run(**kwargs)
    assert sim.step_count == 0


def test_a_step_to_a_time_not_ahead_is_a_clear_error(comm):
    # Before: six retries at dt = 0 (or dt = -1, "a cell turned inside out"), then
    # "did not converge even with dt=0".
    sim = _run(comm, _tank(0.05, width=0.2, depth=0.2), 1)
    for t_end in (sim.t, 0.0, -1.0, float("nan"), "1", None):
        with pytest.raises(ValueError, match=r"step: t_end \(.*\) must be a time after the present"):
            sim.step(t_end)
    assert sim.step_count == 1
    sim.step(sim.t + 1e-3)
    assert sim.step_count == 2


@pytest.mark.parametrize("kwargs, message", [
    (dict(every=-1), "every must be an integer >= 0"),
    (dict(every=2.5), "every must be an integer >= 0"),
    (dict(png_every=-4), "png_every must be an integer >= 0"),
])
def test_bad_output_arguments_name_the_problem(comm, shared_tmp, kwargs, message):
    sim = _simulation(comm, _tank(0.05, width=0.2, depth=0.2))
    with pytest.raises(ValueError, match=message):
        sim.output(shared_tmp / "never", **kwargs)
    assert not (shared_tmp / "never").exists()


def test_output_into_a_file_is_a_clear_error_on_every_rank(comm, shared_tmp):
    # Before, rank 0 alone raised FileExistsError from mkdir; on 2 ranks the other
    # rank went on into the first step and waited there for ever.
    in_the_way = shared_tmp / "results"
    if comm.rank == 0:
        in_the_way.write_text("not a folder")
    comm.barrier()
    sim = _simulation(comm, _tank(0.05, width=0.2, depth=0.2))
    with pytest.raises((ValueError, RuntimeError), match="is a file, not a folder"):
        sim.output(in_the_way)
    # And a folder inside that file: mkdir's NotADirectoryError, which the README's
    # "catch ValueError" missed.
    with pytest.raises((ValueError, RuntimeError), match="lies inside .*which is a file"):
        sim.output(in_the_way / "out")
    assert in_the_way.read_text() == "not a folder"
    # A folder that cannot be made: mkdir's own message named none.
    with pytest.raises((OSError, RuntimeError), match="Simulation.output cannot make the folder ./proc/pfem."):
        sim.output("/proc/pfem")


def test_arguments_in_the_wrong_place_are_named(comm):
    # Before: "'RemeshSettings' object has no attribute 'gdim'" from the set-up.
    with pytest.raises(TypeError, match="fluid must be a FluidSettings or None, got RemeshSettings"):
        Simulation(comm, _tank(), RemeshSettings())
    with pytest.raises(TypeError, match="cloud must be a ParticleCloud, got list"):
        Simulation(comm, [[0.1, 0.1]], FluidSettings())
    with pytest.raises(TypeError, match="time_settings must be a TimeSettings or None, got FluidSettings"):
        Simulation(comm, _tank(), FluidSettings(), RemeshSettings(), FluidSettings())
    with pytest.raises(TypeError, match="comm must be a Comm"):
        Simulation(_tank(), comm)


def test_gravity_of_the_wrong_dimension_is_a_clear_error(comm):
    with pytest.raises(ValueError, match=r"2-D but gravity has 3.*gravity=\(0.0, -9.81\)"):
        Simulation(comm, _tank(), FluidSettings(gravity=(0.0, 0.0, -G)))
    # The default is 2-D: a 3-D cloud with FluidSettings() is told what to give.
    with pytest.raises(ValueError, match=r"3-D but gravity has 2 entries \(FluidSettings' default is "
                                         r"2-D\): give FluidSettings\(gravity=\(0.0, 0.0, -9.81\)\)"):
        Simulation(comm, lattice_tank_3d(0.04), FluidSettings())


@pytest.mark.parametrize("remesh_projection", [False, True], ids=["plain", "remesh_projection"])
def test_slip_tank_is_hydrostatic(comm, remesh_projection):
    h, depth = 0.04, 0.32
    fluid = geometry.box([h, h], [0.4, depth], h)
    walls = geometry.tank([0.4 + h, depth + 4 * h], h, layers=2, slip=True)
    sim = _run(comm, ParticleCloud.concatenate([fluid, walls]), 20,
               FluidSettings(remesh_projection=remesh_projection))
    c = sim.cloud
    floor = (c.kind == Kind.WALL) & np.isclose(c.x[:, 1], 0.0) & (c.x[:, 0] > 0.1) & (c.x[:, 0] < 0.3)
    assert c.p[floor].mean() == pytest.approx(1000 * G * depth, rel=0.02)
    assert np.linalg.norm(c.v, axis=1).max() < 1e-3 * np.sqrt(G * depth)


def _slip_bowl(h=0.03, R=0.3, depth=0.18):
    """Water at rest in a half-circle slip bowl of radius R, vertices h apart (every
    wall particle a bend of h / R = 5.7 degrees)."""
    angle = np.linspace(np.pi, 2 * np.pi, int(round(np.pi * R / h)) + 1)
    bowl = geometry.wall(R * np.column_stack([np.cos(angle), np.sin(angle)]), h, layers=2,
                         slip=True)
    x, y = np.meshgrid(np.arange(-R, R + h / 2, h), np.arange(-R, -R + depth, h) + h / 2)
    points = np.column_stack([x.ravel(), y.ravel()])
    points = points[np.hypot(points[:, 0], points[:, 1]) < R - 0.75 * h]
    return ParticleCloud.concatenate([ParticleCloud(points, h), bowl])


@pytest.mark.parametrize("reaction", [True, False], ids=["wall_reaction", "without_it"])
def test_water_at_rest_in_a_slip_bowl_stays_at_rest(comm, reaction, monkeypatch):
    # At a bend the wall pushes along both of its facets' normals, with the water's
    # pressure on each; the strong slip condition keeps only the part along the
    # node's averaged normal. Without the part along the wall that it drops
    # (_SlipWalls.wall_reaction), the water above each bend slid down the bowl:
    # 1.1e-2 sqrt(g H) after 40 steps, growing; with it, 1.5e-7 (1 and 2 ranks).
    if not reaction:
        monkeypatch.setattr(fluid_module._SlipWalls, "wall_reaction",
                            lambda self, p: np.zeros_like(self.reaction.x.array))
    cloud = _slip_bowl()
    assert cloud.slip[cloud.kind == Kind.WALL].all()
    sim = _run(comm, cloud, 40)
    c = sim.cloud
    water = c.kind == Kind.FLUID
    depth = c.x[water, 1].max() + 0.3
    speed = np.linalg.norm(c.v[water], axis=1).max() / np.sqrt(G * depth)
    if not reaction:
        assert speed > 3e-3
        return
    assert speed < 1e-3
    assert all(r["retries"] == 0 for r in sim.history)
    inner = np.isclose(np.hypot(c.x[:, 0], c.x[:, 1]), 0.3)      # the wetted layer
    bottom = (c.kind == Kind.WALL) & inner & (np.abs(c.x[:, 0]) < 0.05)
    surface = c.x[water, 1].max()
    assert c.p[bottom].mean() == pytest.approx(1000 * G * (surface - c.x[bottom, 1].mean()), rel=0.05)


def test_a_dry_slip_wall_particle_keeps_no_slip_velocity(comm):
    # A slip wall particle carries the slip the solve gave it while it is a node of
    # the mesh. Dry (out of the mesh), it kept that velocity and brought it back as
    # its v^n when the water returned: a sloshing slip tank or bowl gained energy
    # every period (KE peaks 3.3 to 30 in 5 s, h = 0.012 m). Its velocity is cut to
    # the part the wall prescribes, along its normal (zero for a wall at rest).
    h, depth = 0.04, 0.32
    fluid = geometry.box([h, h], [0.4, depth], h)
    walls = geometry.tank([0.4 + h, depth + 4 * h], h, layers=2, slip=True)
    cloud = ParticleCloud.concatenate([fluid, walls])
    dry = np.flatnonzero(cloud.slip & np.isclose(cloud.x[:, 0], 0.0)
                         & (cloud.x[:, 1] > depth + 2.5 * h))
    assert dry.size
    cloud.v[dry] = (0.0, 1.0)                   # along the wall: a stale slip
    sim = _run(comm, cloud, 1)
    assert np.abs(sim.cloud.v[dry]).max() == 0.0


@pytest.mark.parametrize("slip", [True, False], ids=["slip", "no_slip"])
def test_water_translating_over_a_wall_onto_fresh_slip_nodes_stays_a_translation(comm, slip):
    # Without gravity a block moving at U along a slip floor is an exact solution:
    # p = 0 and v = U everywhere. The floor nodes ahead of it are dry, at rest; wetted,
    # a slip node started from that rest (the patch's inertia along the wall held
    # it back): 381 Pa at step 1 (rho U^2 = 1000 Pa) and v_x in [0.78, 1.19] U after
    # 100 steps. A no-slip floor only shears the bottom row (mu = 1e-3 Pa s).
    h, U = 0.02, 1.0
    block = geometry.box([0.1, h], [0.3, 0.12], h)
    block.v[:] = (U, 0.0)
    cloud = ParticleCloud.concatenate([block, geometry.tank([1.2, 0.3], h, layers=2, slip=slip)])
    sim = _run(comm, cloud, 30, FluidSettings(gravity=(0.0, 0.0)), dt=2e-3)
    c = sim.cloud
    water = c.kind == Kind.FLUID
    assert sim.cloud.x[water, 0].min() > 0.1 + 0.5 * U * sim.t      # it did move on
    assert max(r["p_max"] for r in sim.history) < 1.0
    assert np.abs(c.v[water] - (U, 0.0)).max() < (1e-9 if slip else 2e-3) * U


def test_water_translating_past_the_edges_of_a_3d_slip_tank_stays_a_translation(comm):
    # 2 h from the side walls the mesh bridges the gap, and its wall facets cut across
    # the tank's floor edges: those slip nodes are held for the step. Held at rest they
    # were no-slip points the block slid past: p_max 952 Pa (rho U^2 = 1 kPa), 4 kPa on
    # a held node at step 1, v_x in [0.79, 1.19] U after 20 steps. Held at their water's
    # velocity they are not.
    h, U = 0.03, 1.0
    block = geometry.box([0.1, 0.06, h], [0.25, 0.18, 0.12], h)
    block.v[:] = (U, 0.0, 0.0)
    cloud = ParticleCloud.concatenate([block, geometry.tank([0.9, 0.24, 0.3], h, layers=2, slip=True)])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FlatSimplexWarning)    # the exact lattice
        sim = _run(comm, cloud, 20, FluidSettings(gravity=(0.0, 0.0, 0.0)), dt=2e-3)
    c = sim.cloud
    water = c.kind == Kind.FLUID
    assert max(r["p_max"] for r in sim.history) < 1.0
    assert np.abs(c.v[water] - (U, 0.0, 0.0)).max() < 1e-9 * U


def test_water_spreading_while_it_moves_over_a_slip_floor_keeps_its_momentum(comm):
    # A frictionless floor pushes only across itself: the water's momentum along it is
    # that of its start, in any frame (Galilean invariance). The floor's particles stay
    # put while the water flows past them, so a floor node's v^n is that of the water
    # arriving from upstream; taken as the node's own, the floor nodes under a layer
    # spreading at 1 m/s gained speed as if they were the water and dragged it along:
    # +14 % of its momentum in 0.3 s (now -2 %).
    h, U = 0.02, 1.0
    block = geometry.box([0.4, h], [0.6, 0.16], h)
    block.v[:] = (U, 0.0)
    cloud = ParticleCloud.concatenate([block, geometry.tank([1.6, 0.3], h, layers=2, slip=True)])
    sim = _simulation(comm, cloud, FluidSettings(gravity=(0.0, -G)), dt=2e-3)

    def momentum():
        water = sim.cloud.kind == Kind.FLUID
        return float(sim.cloud.mass[water] @ sim.cloud.v[water, 0])

    sim.run(np.inf, max_steps=1, progress_every=0)     # the particles' masses from a mesh
    start = momentum()
    sim.run(np.inf, max_steps=149, progress_every=0)
    water = sim.cloud.kind == Kind.FLUID
    assert np.ptp(sim.cloud.x[water, 0]) > 0.9          # it spread, from 0.2 m wide
    assert momentum() == pytest.approx(start, rel=0.04)


def test_a_dam_break_in_a_slip_tank_never_gains_energy(comm):
    # Frictionless walls take no energy, and nothing gives any: kinetic plus potential
    # can only fall (viscosity, the surge's impact at the far wall). With the floor
    # nodes' own velocity as their v^n, the floor sped up under the surge as the water
    # did and pushed it on: up to +5.7 % by t = 0.4 s at a/10; now at most the first
    # step's +0.17 % (the masses taken from the first mesh), and -10.6 % at the end.
    a = 0.146
    h = a / 10
    cloud = ParticleCloud.concatenate([geometry.box([h, h], [a, 2 * a], h),
                                       geometry.tank([5 * a, 3 * a], h, layers=2, slip=True)])
    sim = _simulation(comm, cloud, FluidSettings(gravity=(0.0, -G)))
    sim.run(0.4, progress_every=0)
    energy = [r["kinetic"] + r["potential"] for r in sim.history]
    assert sim.cloud.x[sim.cloud.kind == Kind.FLUID, 0].max() > 4.5 * a     # it reached the far wall
    assert max(energy) < energy[0] * 1.005


def _block_on_incline(h, angle, slip):
    """A block of water resting on a straight wall inclined at ``angle``."""
    rotation = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    block = geometry.box([0.1, h], [0.3, 0.1], h)
    block.x = block.x @ rotation.T
    line = np.array([[0.0, 0.0], [0.8, 0.0]]) @ rotation.T
    return ParticleCloud.concatenate([block, geometry.wall(line, h, layers=2, slip=slip)])


def _slide(comm, angle, slip, gravity):
    """Mean along-slope velocity of the water, of its bottom row, and g along the slope."""
    h, steps, dt = 0.02, 20, 2e-3
    slope = np.array([np.cos(angle), np.sin(angle)])
    # Viscous enough that a no-slip wall holds the bottom row back within the run.
    fluid = FluidSettings(mu=10.0, gravity=gravity)
    sim = _run(comm, _block_on_incline(h, angle, slip=slip), steps, fluid, dt=dt)
    c = sim.cloud
    water = c.kind == Kind.FLUID
    along = c.v[water] @ slope
    height = c.x[water] @ np.array([-slope[1], slope[0]])
    bottom = height < 1.5 * h
    mean = float(np.sum(c.mass[water] * along) / np.sum(c.mass[water]))
    return mean, float(along[bottom].mean()), float(np.dot(gravity, slope)) * sim.t


@pytest.mark.parametrize("angle", [0.0, np.pi / 6])
def test_block_slides_down_a_slip_incline_without_friction(comm, angle):
    # A slip wall pushes only along its normal: the water's momentum along the wall
    # grows with g sin(angle) exactly, and the row at the wall keeps up with the rest.
    gravity = (G * np.sin(np.pi / 12), -G) if angle == 0.0 else (0.0, -G)
    mean, bottom, expected = _slide(comm, angle, True, gravity)
    assert abs(expected) > 0.05
    assert mean == pytest.approx(expected, rel=0.02)
    assert bottom == pytest.approx(expected, rel=0.1)


def test_no_slip_incline_holds_the_water_back(comm):
    mean, bottom, expected = _slide(comm, np.pi / 6, False, (0.0, -G))
    assert abs(bottom) < 0.75 * abs(expected)   # measured 0.61
    assert abs(mean) < 0.95 * abs(expected)     # measured 0.90


def test_water_shut_in_a_closed_box_gets_a_pressure_reference(comm):
    # No free surface: the pressure is fixed only up to a constant, and without a
    # reference node the pressure matrix is singular (the KSP breaks down).
    h, size = 0.04, 0.32
    fluid = geometry.box([h, h], [size - h, size - h], h)
    box = geometry.tank([size, size], h, layers=2)
    lid = geometry.wall([[size - h, size], [h, size]], h, layers=2, body=1)
    sim = _run(comm, ParticleCloud.concatenate([fluid, box, lid]), 5)
    c = sim.cloud
    assert all(r["retries"] == 0 for r in sim.history)
    water = c.kind == Kind.FLUID
    assert np.linalg.norm(c.v[water], axis=1).max() < 1e-3 * np.sqrt(G * size)
    column = water & np.isclose(c.x[:, 0], 4 * h)
    bottom, top = (c.x[column, 1] == c.x[column, 1].min()), (c.x[column, 1] == c.x[column, 1].max())
    rise = c.p[column][bottom][0] - c.p[column][top][0]
    span = c.x[column, 1].max() - c.x[column, 1].min()
    assert rise == pytest.approx(1000 * G * span, rel=0.05)


def test_time_step_after_a_cut_grows_back_and_survives_a_restart(comm, shared_tmp):
    # A dt_max far too large for the first steps of a 3-D collapse: cells turn inside
    # out, the step is redone with half the dt, and the following steps start from
    # the dt that worked instead of failing at dt_max again.
    h = 0.02
    column = geometry.box([h, h, h], [0.1, 0.06, 0.2], h, jitter=0.1, seed=0)
    walls = geometry.tank([0.3, 0.06 + h, 0.25], h, layers=2)
    cloud = ParticleCloud.concatenate([column, walls])
    make = lambda: Simulation(comm, cloud, FluidSettings(gravity=(0.0, 0.0, -G)),
                              RemeshSettings(min_measure=1e-3),
                              TimeSettings(dt_max=2e-2, courant=1.0, growth=1.5))
    sim = make()
    sim.run(np.inf, max_steps=6, progress_every=0)
    cut = [k for k, r in enumerate(sim.history) if r["retries"] > 0 and r["dt"] < 2e-2]
    assert cut, "the test needs a step that had to cut dt"
    k = cut[0]
    assert sim.history[k + 1]["dt"] <= sim.history[k]["dt"] * (1 + 1e-12)
    path = shared_tmp / "dt_limit.npz"
    sim.checkpoint(path)
    again = make()
    again.restore(path)
    assert again.dt_limit == sim.dt_limit


@pytest.mark.parametrize("module, where", [("simulation", "alpha_shape"),
                                           ("cloud_health", "behind_wall"),
                                           ("simulation", "_nearest_distance")])
def test_an_error_on_one_rank_is_raised_on_every_rank(comm, monkeypatch, module, where):
    # Rank 0 alone triangulates and decides, the helper rank (1) finds the nearest
    # distances and the escaped particles: if one fails alone, the other ranks must
    # not wait for it in the next collective for ever.
    import importlib

    sim = _run(comm, _tank(0.04), 1)

    def broken(*args, **kwargs):
        raise ValueError(f"{where} failed here")

    monkeypatch.setattr(importlib.import_module(f"pfem_dolfinx.{module}"), where, broken)
    with pytest.raises((ValueError, RuntimeError), match=f"{where} failed here"):
        sim.step()


def test_water_flows_around_an_obstacle_and_never_into_it(comm):
    # A column collapses onto a block standing 3 h above the floor (a closed wall):
    # the water splashes up its front and runs under it, and none gets inside.
    h = 0.02
    block = geometry.wall([[0.3, 0.06], [0.3, 0.14], [0.38, 0.14], [0.38, 0.06]], h,
                          layers=2, closed=True, body=1)
    cloud = ParticleCloud.concatenate([geometry.box([h, h], [0.16, 0.3], h),
                                       geometry.tank([0.6, 0.4], h, layers=2), block])
    sim = Simulation(comm, cloud, FluidSettings(), RemeshSettings(), TimeSettings(dt_max=5e-3))
    sim.run(0.35, progress_every=0)
    assert all(r["escaped"] == 0 and r["retries"] == 0 for r in sim.history)
    fluid = sim.cloud.x[sim.cloud.kind == Kind.FLUID]
    in_block = ((fluid > [0.3, 0.06]) & (fluid < [0.38, 0.14])).all(axis=1)
    assert not in_block.any()
    assert (fluid[:, 0] > 0.4).sum() >= 2                   # some ran under it
    assert fluid[:, 1].max() > 0.2                          # and some splashed up its front
    assert max(abs(r["total_volume"] / sim.volume0 - 1) for r in sim.history) < 0.03


def test_the_spacing_near_walls_is_graded_from_the_refined_fraction_to_theirs():
    from pfem_dolfinx.cloud_health import wall_refined_spacing

    h = 0.05
    cloud = _tank(h, width=0.4, depth=0.4)
    cloud.h[cloud.kind == Kind.FLUID] = 0.123          # replaced: the walls carry h
    spacing = wall_refined_spacing(cloud, RemeshSettings(wall_refinement=0.5,
                                                          wall_refinement_band=1.5))
    fluid = cloud.kind == Kind.FLUID
    walls = ~fluid
    gap = np.min(np.linalg.norm(cloud.x[fluid][:, None] - cloud.x[walls][None], axis=2), axis=1)
    # Half the walls' h up to 1.5 of their spacings off them, linear back to theirs
    # at 3 spacings, theirs beyond.
    expected = h * (0.5 + 0.5 * np.clip(gap / (1.5 * h) - 1, 0, 1))
    assert np.allclose(spacing[fluid], expected, rtol=1e-12)
    assert np.array_equal(spacing[walls], cloud.h[walls])
    assert np.isclose(spacing[fluid], 0.5 * h).any() and np.isclose(spacing[fluid], h).any()
    assert ((spacing[fluid] > 0.5 * h + 1e-9) & (spacing[fluid] < h - 1e-9)).any()


def test_wall_refinement_fills_the_band_and_keeps_the_tank_at_rest(comm):
    # Water at rest in a tank with the spacing halved within 2 spacings of the walls and
    # graded back to theirs over 2 more: the insertion fills the band with the finer
    # particles and the water stays at rest, as without the band. (With a step in h at the band's
    # edge instead of the grading, the particles there flipped between the two
    # spacings and the water kept moving at 0.03 sqrt(g H).)
    h, depth = 0.04, 0.32
    sim = _simulation(comm, _tank(h, depth=depth),
                      remesh=RemeshSettings(wall_refinement=0.5, wall_refinement_band=2.0))
    before = int((sim.cloud.kind == Kind.FLUID).sum())
    sim.run(np.inf, max_steps=40, progress_every=0)
    c = sim.cloud
    fluid = c.kind == Kind.FLUID
    low = fluid & (c.x[:, 1] < 1.5 * h) & (c.x[:, 0] > 2 * h) & (c.x[:, 0] < 0.4 - 2 * h)
    # The row of coarse particles at y = h became the finer band: at least 1.5 times
    # as many particles there, all at the fine end of the grading.
    assert low.sum() > 1.5 * (0.4 - 4 * h) / h
    assert np.all(c.h[low] < 0.75 * h)
    assert fluid.sum() > before
    assert np.linalg.norm(c.v[fluid], axis=1).max() < 1e-3 * np.sqrt(G * depth)
    floor = (c.kind == Kind.WALL) & np.isclose(c.x[:, 1], 0.0) & (c.x[:, 0] > 0.1) & (c.x[:, 0] < 0.3)
    assert c.p[floor].mean() == pytest.approx(1000 * G * depth, rel=0.02)
    # The exact lattice loses h^2 / 2 at a tank corner after the first step (a
    # Delaunay tie, as without the band: 0.57 % here); nothing more.
    assert max(abs(r["volume_drift"]) for r in sim.history) < 0.007
    assert all(r["retries"] == 0 for r in sim.history)


def test_wall_refinement_in_3d_is_a_clear_error(comm):
    with pytest.raises(ValueError, match="wall_refinement.*2-D only"):
        Simulation(comm, lattice_tank_3d(top=0.24), FluidSettings(gravity=(0.0, 0.0, -G)),
                   RemeshSettings(wall_refinement=0.5))


def test_the_iterations_vector_products_are_those_of_the_matrices(comm):
    # An iteration that keeps the operator assembles [G; Q^T] p, Q^T p and
    # G^T v + Q pi + L p as vectors; they must be the products of the matrices the
    # operator is built from, or the kept and the rebuilt iterations solve different
    # equations.
    import dolfinx.fem.petsc
    from pfem_dolfinx import compat, create_fem_mesh
    from pfem_dolfinx.fluid import _Step

    sim = _run(comm, _column_collapse(), 3)          # moving water: v and p are not 0
    shape = sim._alpha_shape()
    fem = create_fem_mesh(comm, sim.cloud, shape)
    fixed = sim.cloud.kind != Kind.FLUID
    step = _Step(sim.solver, fem, sim.cloud.x, sim.cloud.v, sim.cloud.p, fixed,
                 np.zeros(sim.cloud.n, dtype=bool), 2e-3, "implicit")
    vec = compat.petsc_vec
    L = dolfinx.fem.petsc.create_matrix(step.forms["stabilised_laplacian"])
    try:
        step.assemble(first=True)                    # the matrices too
        dolfinx.fem.petsc.assemble_matrix(L, step.forms["stabilised_laplacian"])
        L.assemble()
        owned_pair = fem.num_owned * 2 * step.bs
        Bp = step.B.createVecLeft()
        step.B.mult(vec(step.p_j), Bp)
        step._gradients(step.p_j)
        scale = comm.allreduce(float(np.abs(Bp.array).max(initial=0.0)), op=MPI.MAX)
        assert scale > 0
        assert np.abs(step.pair.x.array[:owned_pair] - Bp.array).max(initial=0.0) < 1e-12 * scale
        # The projection half of the momentum vector is Q^T p^j too.
        q_p = step.q_p.reshape(-1, step.bs)[: fem.num_owned]
        assert np.abs(q_p - Bp.array.reshape(-1, 2, step.bs)[:, 1]).max(initial=0.0) < 1e-12 * scale
        b = step._continuity(step.v_j).array.copy()  # -(G^T v + Q pi + L p)
        halves = step.pair.x.array.reshape(-1, 2, step.bs)
        halves[:, 0] = step.v_j.x.array.reshape(-1, step.bs)
        halves[:, 1] = step.pi_j.reshape(-1, step.bs)
        expected, Lp = step.B.createVecRight(), L.createVecLeft()
        step.B.multTranspose(vec(step.pair), expected)
        L.mult(vec(step.p_j), Lp)
        expected.axpy(1.0, Lp)
        scale = comm.allreduce(float(np.abs(expected.array).max(initial=0.0)), op=MPI.MAX)
        assert scale > 0
        assert np.abs(b + expected.array).max(initial=0.0) < 1e-12 * scale
        for v in (Bp, expected, Lp):
            v.destroy()
    finally:
        L.destroy()
        step.destroy()


def test_a_run_to_t_end_does_not_end_on_a_sliver_of_a_step(comm):
    # Water at rest takes dt_max every step. 10.1 of them to t_end: not ten and a
    # tenth (whose p would take up the remesh's divergence over dt / 10), but nine and
    # two of 0.55 dt_max.
    dt = 4e-3
    sim = _simulation(comm, _tank(0.04), dt=dt)
    sim.run(10.1 * dt, progress_every=0)
    dts = [r["dt"] for r in sim.history]
    assert sim.t == pytest.approx(10.1 * dt, abs=1e-15)
    assert dts[:9] == pytest.approx([dt] * 9, rel=1e-12)
    assert dts[9:] == pytest.approx([0.55 * dt] * 2, rel=1e-9)


def test_a_run_of_whole_steps_to_t_end_is_not_split_by_the_rounding_of_t(comm):
    # 10 dt_max to t_end: after nine steps what is left is dt_max and a few 1e-18 s of
    # rounding, which took it for "between one and two steps": two half steps.
    dt = 5e-3
    sim = _simulation(comm, _tank(0.04), dt=dt)
    sim.run(10 * dt, progress_every=0)
    assert sim.step_count == 10
    assert [r["dt"] for r in sim.history] == pytest.approx([dt] * 10, rel=1e-9)
    assert sim.t == pytest.approx(10 * dt, abs=1e-15)


@pytest.mark.parametrize("fluid", [dict(rho=1e-30), dict(mu=1e30)])
def test_a_density_or_viscosity_far_out_of_range_is_refused_not_crawled_through(comm, fluid):
    # The viscous bound 0.03 rho h^2 / mu was 5e-32 s a step: the run went on at t = 0
    # for ever (8,075 steps in two minutes), with no message.
    cloud = _tank(0.04)
    sim = Simulation(comm, cloud, FluidSettings(**fluid), RemeshSettings(), TimeSettings())
    with pytest.raises(ValueError, match=r"viscous bound of the time step.*below TimeSettings.dt_min"):
        sim.run(0.01, progress_every=0)


def _viscous_dam_break(comm, viscous_number):
    h = 0.02
    cloud = ParticleCloud.concatenate([geometry.box([h, h], [0.2, 0.3], h),
                                       geometry.tank([0.6, 0.4], h, layers=2)])
    sim = Simulation(comm, cloud, FluidSettings(mu=100.0, gravity=(0.0, -G)), RemeshSettings(),
                     TimeSettings(viscous_number=viscous_number))
    sim.run(0.03, progress_every=0, log=lambda *args, **kwargs: None)
    return sim


def test_a_viscous_fluid_takes_the_viscous_bound_on_dt_and_no_retries(comm):
    # mu = 100 Pa s at h = 0.02 m: Step 1's explicit viscous term K v^j stops the
    # iterations converging at Eq. (33)'s dt; the bound 0.03 rho h^2 / mu = 1.2e-4 s
    # keeps them converging.
    bounded = _viscous_dam_break(comm, 0.03)
    assert all(r["retries"] == 0 for r in bounded.history)
    assert max(r["dt"] for r in bounded.history) <= 0.03 * 1000.0 * 0.02**2 / 100.0 * (1 + 1e-12)
    unbounded = _viscous_dam_break(comm, 0.0)
    assert sum(r["retries"] for r in unbounded.history) > 0


def test_the_viscous_bound_does_not_touch_water():
    # The dam break at a/38: 0.44 s, 88 times the largest dt it ever takes.
    assert 0.03 * 1000.0 * (0.146 / 38) ** 2 / 1e-3 > 80 * TimeSettings().dt_max
    with pytest.raises(ValueError, match="viscous_number must be"):
        TimeSettings(viscous_number=-1.0)


@pytest.mark.parametrize("gdim", [2, 3])
def test_the_wall_reaction_is_the_pressure_on_the_wall_facets_out_of_the_water(gdim):
    # One simplex: its first d nodes a slip wall facet on the plane z = 0 (y = 0 in
    # 2-D), tilted nodes' normals, the water node above. With p = 1 + x the push on
    # node i is int_F p N_i n_F, n_F = -e_d out of the water, |F| (p_i + sum p) / (d (d + 1)).
    from pfem_dolfinx.fem_mesh import create_fem_mesh
    from pfem_dolfinx import compat
    facet = np.array([[0.0, 0.0], [0.1, 0.0]]) if gdim == 2 else \
        np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.1, 0.0]])
    top = np.full((1, gdim), 0.03)
    top[0, -1] = 0.08
    walls = ParticleCloud(facet, 0.1, kind=Kind.WALL, normal=np.eye(gdim)[[-1] * gdim], slip=True)
    cloud = ParticleCloud.concatenate([walls, ParticleCloud(top, 0.1)])
    # The one cell by hand: qhull wants d + 2 points for a 3-D Delaunay.
    fem = create_fem_mesh(MPI.COMM_SELF, cloud, SimpleNamespace(cells=np.arange(gdim + 1)[None]))
    P = compat.blocked_functionspace(fem.V, (2 * gdim,))
    normals = np.zeros((cloud.n, gdim))
    normals[:gdim] = np.eye(gdim)[-1]
    slip = fluid_module._SlipWalls(fem, P, normals, np.zeros(cloud.n, bool))
    p = dolfinx.fem.Function(fem.V)
    p_particle = 1.0 + cloud.x[:, 0]
    fem.to_function(p_particle, p)
    push = np.zeros((cloud.n, gdim))
    push[fem.dof_particle] = slip.wall_reaction(p).reshape(-1, gdim)
    area = 0.1 if gdim == 2 else 0.005
    on = p_particle[:gdim]
    expected = area * (on + on.sum()) / (gdim * (gdim + 1))
    assert push[:gdim, -1] == pytest.approx(-expected, rel=1e-12)
    assert np.abs(push[:gdim, :-1]).max() < 1e-15
    assert np.abs(push[gdim:]).max() == 0.0            # the water node is not slip
    compat.petsc_vec(slip.reaction).destroy()
    slip.projector.destroy()


def test_a_held_slip_wall_particle_moves_with_the_water_that_wets_it():
    # A slip node held for the step (dry, wetted only by the free surface, whose
    # pressure is extrapolated; or where the alpha shape cuts across the wall) is
    # prescribed. Solved along the wall with that pressure, a dry one pumped the contact
    # line and a sloshing slip tank gained energy (93.5 to 99.1 J in 4.6 s, h = 0.012
    # m); held at rest, it braked water sliding on a slip wall (3.5 % of a block's
    # momentum on a slip incline in 20 steps), and cut nodes at a 3-D tank's edge made
    # 952 Pa under a translating block. It takes its fluid neighbours' mean velocity
    # along the wall, and the wall's own across it.
    from pfem_dolfinx.simulation import _held_slip_velocity
    wall = ParticleCloud(np.array([[0.0, 0.0], [0.1, 0.0], [0.2, 0.0]]), 0.1, kind=Kind.WALL,
                         normal=np.tile([0.0, 1.0], (3, 1)), slip=np.array([True, True, False]))
    water = ParticleCloud(np.array([[0.05, 0.08], [0.15, 0.08]]), 0.1)
    cloud = ParticleCloud.concatenate([wall, water])
    cloud.v[:] = [[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [1.0, -0.5], [3.0, 0.5]]
    cells = np.array([[0, 1, 3], [1, 4, 3], [1, 2, 4]])
    # Node 1 slips this step and is solved for; 0 and 2 are held: 2 is no-slip, 0
    # moves with node 3, the one fluid node it shares a cell with.
    normals = np.zeros((cloud.n, 2))
    normals[1] = (0.0, 1.0)
    shape = SimpleNamespace(cells=cells, in_mesh=np.ones(cloud.n, bool))
    nodes, velocity = _held_slip_velocity(cloud, shape, normals)
    assert nodes.tolist() == [0]
    assert velocity.tolist() == [[1.0, 0.0]]           # node 3's, along the wall
    cloud.slip[2] = True
    nodes, velocity = _held_slip_velocity(cloud, shape, normals)
    assert nodes.tolist() == [0, 2]
    assert velocity[1].tolist() == [3.0, 0.0]           # node 4's
    assert _held_slip_velocity(cloud, shape, None)[0].tolist() == [0, 1, 2]   # none slips
    normals[[0, 2]] = (0.0, 1.0)
    assert _held_slip_velocity(cloud, shape, normals) is None


def test_a_flat_cell_that_turns_over_keeps_its_part_of_g():
    # The flat triangle A B C of test_mesher (B 1e-7 above AC) kept in the mesh to close
    # a crack, between A B D, B C D above and A C E below. B is inside: int div w_B
    # sums to 0 over its cells for any mesh, with every cell's signed measure. B then
    # moves 2e-7 down and the flat cell turns over: with |det J| (the plain
    # integral) its part would flip sign, 2 |A B C's part| of spurious push on B.
    from pfem_dolfinx.fem_mesh import create_fem_mesh
    x = np.array([[0.0, 0.0], [1.0, 1e-7], [2.0, 0.0], [1.0, 1.0], [1.0, -1.0]])
    cells = np.array([[0, 1, 2], [0, 1, 3], [1, 2, 3], [0, 2, 4]])
    cloud = ParticleCloud(x, 1.0)
    fem = create_fem_mesh(MPI.COMM_SELF, cloud, SimpleNamespace(cells=cells))
    solver = FractionalStep(MPI.COMM_SELF, FluidSettings(gravity=(0.0, -G)))
    none = np.zeros(cloud.n, bool)
    step = fluid_module._Step(solver, fem, x, cloud.v, np.zeros(cloud.n), none, none, 1e-3,
                              "implicit", flat_measure=(1e-6, cloud.h))
    assert step.flat.sum() == 1
    p = dolfinx.fem.Function(fem.V)
    fem.to_function(np.ones(cloud.n), p)

    def push_on_b():
        g_p = np.zeros((cloud.n, 2))
        g_p[fem.dof_particle] = step._gradients(p)[0].reshape(-1, 2)
        return g_p[1]

    assert np.abs(push_on_b()).max() < 1e-12
    geometry_x = fem.mesh.geometry.x
    b = np.flatnonzero(fem.node_particle == 1)
    geometry_x[b, 1] = -1e-7
    step.orient.x.array[:] = 1.0               # |det J|, as without the turn
    assert np.abs(push_on_b()).max() > 0.5
    step.turn(fem.mesh)
    assert np.abs(push_on_b()).max() < 1e-12
    assert not fluid_module._has_inverted_cells(fem.mesh, step.orientation, step.flat)
    assert fluid_module._has_inverted_cells(fem.mesh, step.orientation)
    step.destroy()


@pytest.mark.parametrize("case", ["0.0057 h off", "0.001 h off", "jittered, flat top", "control"])
@pytest.mark.parametrize("close_cracks", [True, False])
def test_water_at_rest_in_3d_stays_at_rest_off_the_lattice(comm, case, close_cracks):
    # One particle a few thousandths of h off the lattice at the tank's edge (h from the
    # floor and two walls), or the inside jittered by 0.02 h: the near-ties of the
    # lattice make flat tetrahedra (measure 1e-4 to 1e-3 h^3) inside the water. Dropped,
    # they left cracks, and G p pushed the nodes around them with the pressure itself:
    # 5-7e-2 sqrt(g H) in one step, p 7.7 % below rho g depth. The control (0.03 h off)
    # makes no flat tetrahedron.
    h = 0.04
    fluid = geometry.box([h, h, h], [0.2, 0.12, 0.2], h)
    if case == "jittered, flat top":
        top = np.isclose(fluid.x[:, 2], 0.2)
        jittered = geometry.box([h, h, h], [0.2, 0.12, 0.2], h, jitter=0.02, seed=1)
        fluid.x[~top] = jittered.x[~top]
    else:
        offset = {"0.0057 h off": -0.00572, "0.001 h off": -0.001, "control": 0.03}[case]
        corner = np.flatnonzero(np.all(np.isclose(fluid.x, [0.2, h, h]), axis=1))
        fluid.x[corner, 1] += offset * h
    walls = geometry.tank([0.2 + h, 0.12 + h, 0.2 + 4 * h], h, layers=2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FlatSimplexWarning)
        sim = _run(comm, ParticleCloud.concatenate([fluid, walls]), 3,
                   FluidSettings(gravity=(0.0, 0.0, -G)), remesh=RemeshSettings(close_cracks=close_cracks))
    c = sim.cloud
    speed = np.linalg.norm(c.v[c.kind == Kind.FLUID], axis=1).max() / np.sqrt(G * 0.2)
    if close_cracks or case == "control":
        assert speed < 1e-3
        deepest = 0.2 - fluid.x[:, 2].min()
        assert max(r["p_max"] for r in sim.history) == pytest.approx(1000 * G * deepest, rel=0.02)
        assert all(r["retries"] == 0 for r in sim.history)
    else:                                      # the defect the cracks made, still there
        assert speed > 1e-2


@pytest.mark.parametrize("h, width", [(0.04, 0.24), (0.03, 0.24), (0.04, 0.25)],
                         ids=["h0.04", "h0.03", "side-off-h"])
def test_water_at_rest_in_3d_from_a_gmsh_box_stays_at_rest(comm, h, width):
    # The nodes of a tetrahedral gmsh mesh of the water (0.70-1.24 h apart): the first
    # step inserts particles in its larger cells. Three defects moved this water:
    # * the free-surface particles at the walls had cells whose only other pressures
    #   were the dry wall nodes' own, extrapolated from themselves (Debian 12's gmsh
    #   4.8 nodes: 1.9e-3 sqrt(g H) at step 2, 2.9e-2 at step 8);
    # * the insertions re-broke the wall lattice's cospherical ties (Debian 13's gmsh
    #   4.13 nodes: the contact layer took 3.9 % more volume at step 3, 8.9e-2 sqrt(g H)
    #   at step 12);
    # * at h = 0.03 m, or a tank side off a multiple of h, the water's top corner node
    #   was enclosed by the cells to the dry walls above it, which were then solved for
    #   instead of held (-210 instead of -392 Pa): 4e-2 and 7e-2 sqrt(g H).
    size = (0.32, width, 0.24)

    def build(model):
        model.occ.addBox(h, h, h, size[0] - h, size[1] - h, size[2] - h)
        model.occ.synchronize()

    water = geometry.from_gmsh(build, h, 3, comm=comm)
    walls = geometry.tank([size[0] + h, size[1] + h, 0.4], h, layers=2)
    sim = _run(comm, ParticleCloud.concatenate([water, walls]), 12, FluidSettings(gravity=(0.0, 0.0, -G)))
    c = sim.cloud
    assert sum(r["inserted"] for r in sim.history) > 0
    assert np.linalg.norm(c.v[c.kind == Kind.FLUID], axis=1).max() < 1e-3 * np.sqrt(G * size[2])
    volumes = [r["volume"] for r in sim.history]
    assert max(volumes) - min(volumes) < 1e-9 * volumes[0]
    floor = (c.kind == Kind.WALL) & np.isclose(c.x[:, 2], 0.0) & \
        (np.abs(c.x[:, 0] - size[0] / 2) < 0.08) & (np.abs(c.x[:, 1] - size[1] / 2) < 0.06)
    assert c.p[floor].mean() == pytest.approx(1000 * G * size[2], rel=0.02)
    assert all(r["retries"] == 0 for r in sim.history)


@pytest.mark.parametrize("gdim", [2, 3])
def test_water_at_rest_half_a_spacing_from_the_side_walls_stays_at_rest(comm, gdim):
    # Closer than h to a side wall, the water's top row at the wall is enclosed by the
    # cells to the wall particles above the water line: solved for, their pressure
    # was not the hydrostatic one and the water moved (a helper's audit: 7.2e-2
    # sqrt(g H) in 2-D, 0.16 in 3-D). Now they are held, as dry wall nodes.
    h, gap, depth = 0.04, 0.5, 0.24
    if gdim == 2:
        water = geometry.box([gap * h, h], [0.4 - gap * h, depth], h)
        walls = geometry.tank([0.4, depth + 4 * h], h, layers=2)
        gravity = (0.0, -G)
    else:
        water = geometry.box([gap * h, gap * h, h], [0.28 - gap * h, 0.2 - gap * h, depth], h)
        walls = geometry.tank([0.28, 0.2, depth + 4 * h], h, layers=2)
        gravity = (0.0, 0.0, -G)
    sim = _run(comm, ParticleCloud.concatenate([water, walls]), 20, FluidSettings(gravity=gravity))
    c = sim.cloud
    assert np.linalg.norm(c.v[c.kind == Kind.FLUID], axis=1).max() < 1e-3 * np.sqrt(G * depth)
    assert max(abs(r["volume_drift"]) for r in sim.history) < 1e-6
    middle = np.abs(c.x[:, :-1] - water.x[:, :-1].mean(axis=0)) < 0.06
    floor = (c.kind == Kind.WALL) & np.isclose(c.x[:, -1], 0.0) & middle.all(axis=1)
    assert floor.sum() >= 3
    assert c.p[floor].mean() == pytest.approx(1000 * G * depth, rel=0.02)


def _slip_trough_3d(h, radius=0.2, length=0.18, level=0.14):
    """Water at rest in a half-cylinder trough along y (slip, 150 degrees of arc, the
    2-D wall extruded), closed at both ends by flat no-slip plates."""
    angle = np.radians(np.linspace(-75, 75, 61))
    arc = np.stack([radius * np.sin(angle), radius - radius * np.cos(angle)], axis=1)
    section = geometry.wall(arc, h, layers=2, slip=True)
    ys = np.arange(int(round(length / h)) + 1) * h
    # The arc's rows at the two ends meet the plates at a right angle: no slip there.
    arc_walls = ParticleCloud(
        np.concatenate([np.insert(section.x, 1, y, axis=1) for y in ys]), h, kind=Kind.WALL,
        normal=np.concatenate([np.insert(section.normal, 1, 0.0, axis=1) for _ in ys]),
        slip=np.concatenate([section.slip & (0 < j < len(ys) - 1) for j in range(len(ys))]))
    X, Z = (a.ravel() for a in np.meshgrid(np.arange(-radius, radius + 1e-9, h),
                                           np.arange(0.5 * h, 1.2 * radius, h), indexing="ij"))
    inside = (np.hypot(X, Z - radius) < radius - 0.4 * h) & (Z < arc[0, 1] + h)
    plates = [ParticleCloud(np.stack([X[inside], np.full(inside.sum(), y), Z[inside]], axis=1), h,
                            kind=Kind.WALL, normal=np.tile([0.0, side, 0.0], (int(inside.sum()), 1)))
              for y, side in ((0.0, 1.0), (-h, 1.0), (ys[-1], -1.0), (ys[-1] + h, -1.0))]
    grid = np.stack([a.ravel() for a in np.meshgrid(np.arange(-radius, radius + 1e-9, h), ys[1:-1],
                                                    np.arange(h, level + 1e-9, h), indexing="ij")], axis=1)
    water = ParticleCloud(grid[np.hypot(grid[:, 0], grid[:, 2] - radius) < radius - 0.75 * h], h)
    return ParticleCloud.concatenate([water, arc_walls] + plates)


@pytest.mark.parametrize("close_cracks", [True, False])
def test_water_at_rest_in_a_3d_slip_trough_stays_at_rest(comm, close_cracks):
    # The slip nodes' tangential velocities of the first step (1e-7 sqrt(g H), the
    # iterations' tolerance) break the lattice's near-ties by about 1e-7 h: flat
    # tetrahedra down to 1e-10 h^3 inside the water, which the mesh dropped as cracks
    # (7.5e-2 sqrt(g H) by the fifth step).
    cloud = _slip_trough_3d(0.03)
    water = cloud.kind == Kind.FLUID
    depth = cloud.x[water, 2].max() - cloud.x[water, 2].min()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FlatSimplexWarning)
        sim = _run(comm, cloud, 5, FluidSettings(gravity=(0.0, 0.0, -G)),
                   remesh=RemeshSettings(close_cracks=close_cracks))
    c = sim.cloud
    speed = np.linalg.norm(c.v[c.kind == Kind.FLUID], axis=1).max() / np.sqrt(G * depth)
    if close_cracks:
        assert speed < 1e-5
        assert sim.history[-1]["p_max"] == pytest.approx(1000 * G * depth, rel=0.02)
        assert all(r["retries"] == 0 for r in sim.history)
    else:
        assert speed > 1e-2
