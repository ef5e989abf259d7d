"""Several fluids in one cloud: density and viscosity per particle, physics with tolerances."""

import dolfinx
import numpy as np
import pytest
import ufl
from mpi4py import MPI

from pfem_dolfinx import Kind, ParticleCloud, RemeshSettings, compat, create_fem_mesh, geometry, io
from pfem_dolfinx.fluid import Fluid, FluidSettings, _cell_properties
from pfem_dolfinx.mesher import circumradius_and_measure
from pfem_dolfinx.cloud_health import insertions
from pfem_dolfinx.simulation import Simulation, TimeSettings

from conftest import lattice_tank_3d, rank0_shape

G = 9.81
WATER, HEAVY, LIGHT = Fluid(1000.0, 1e-3), Fluid(2000.0, 1e-3), Fluid(700.0, 1e-3)


def _run(comm, cloud, steps, fluid, dt=5e-3, remesh=None):
    # At the dt given (the viscous bound would shorten the mu = 10 inclines' 2e-3 s).
    sim = Simulation(comm, cloud, fluid, remesh or RemeshSettings(),
                     TimeSettings(dt_max=dt, courant=1.0, viscous_number=0.0))
    sim.run(np.inf, max_steps=steps, progress_every=0)
    return sim


def _moved(cloud, dx):
    cloud = cloud.copy()
    cloud.x[:, 0] += dx
    return cloud


def _tank(material=0, dx=0.0, body=0, h=0.04, width=0.4, depth=0.32):
    """A water column at rest in a tank, as in test_fluid.py, moved by ``dx``."""
    fluid = geometry.box([h, h], [width, depth], h, material=material)
    walls = geometry.tank([width + h, depth + 4 * h], h, layers=2, body=body)
    return _moved(ParticleCloud.concatenate([fluid, walls]), dx)


def _floor_pressure(cloud, x0, x1):
    floor = ((cloud.kind == Kind.WALL) & np.isclose(cloud.x[:, 1], 0.0)
             & (cloud.x[:, 0] > x0) & (cloud.x[:, 0] < x1))
    return cloud.p[floor].mean()


def _fluid_speed(cloud, where=None):
    mask = cloud.kind == Kind.FLUID
    if where is not None:
        mask &= where
    return np.linalg.norm(cloud.v[mask], axis=1).max()


# -- hydrostatics -------------------------------------------------------------------------
def test_two_tanks_of_two_fluids_each_carry_their_own_weight(comm):
    depth, gap = 0.32, 0.7
    cloud = ParticleCloud.concatenate([_tank(0, 0.0, body=0), _tank(1, gap, body=1)])
    sim = _run(comm, cloud, 20, FluidSettings(fluids=(WATER, HEAVY)))
    c = sim.cloud
    for dx, fluid in ((0.0, WATER), (gap, HEAVY)):
        assert _floor_pressure(c, dx + 0.1, dx + 0.3) == pytest.approx(fluid.rho * G * depth, rel=0.02)
    assert _fluid_speed(c) < 1e-3 * np.sqrt(G * depth)


def _layers(h=0.04, width=0.4, depth=0.32):
    """Light fluid (700) over heavy (1000) in a tank: rows up to 0.16 and from 0.20 up."""
    lower = geometry.box([h, h], [width, 0.16], h, material=0)
    upper = geometry.box([h, 0.20], [width, depth], h, material=1)
    walls = geometry.tank([width + h, depth + 4 * h], h, layers=2)
    return ParticleCloud.concatenate([lower, upper, walls])


def test_light_fluid_over_heavy_fluid_weighs_both_layers(comm):
    # Each particle stands for the fluid half-way to its neighbours, so the interface
    # is mid-way between the heavy fluid's top row (y = 0.16) and the light fluid's
    # bottom row (0.20): H1 = 0.18, H2 = 0.14 (0.16 and 0.16 would be 1.4 % lower).
    depth = 0.32
    sim = _run(comm, _layers(), 20, FluidSettings(fluids=(WATER, LIGHT)))
    c = sim.cloud
    expected = G * (WATER.rho * 0.18 + LIGHT.rho * 0.14)
    # The cells of the band between the rows take (rho1 + rho2) / 2, which is the same
    # weight: measured to 1e-10.
    assert _floor_pressure(c, 0.1, 0.3) == pytest.approx(expected, rel=1e-6)
    # Measured: 3e-11 sqrt(g H), as for one fluid (5e-3 with the mean of the nodes).
    assert _fluid_speed(c) < 1e-6 * np.sqrt(G * depth)
    assert sim.history[-1]["p_max_over_neighbours"] < 1.1


@pytest.mark.parametrize("remesh_projection", [False, True], ids=["plain", "remesh_projection"])
def test_layered_fluid_stays_at_rest(comm, remesh_projection):
    # Before, a current ran along the interface and grew: 2e-2 sqrt(g H) after 1 s,
    # 0.1-0.3 after 2 s. Now hydrostatic rest is an exact discrete state (measured:
    # 6e-10 sqrt(g H) after 2 s, the particles within 1e-8 h of where they started).
    # With the remesh projection too (5e-10), because it skips the first step: there
    # p = 0 leaves the layers' weight out of balance, which it took for remesh
    # divergence and turned into a current (1.8e-4 sqrt(g H) after 2 s).
    depth, h = 0.32, 0.04
    cloud = _layers(h=h, depth=depth)
    sim = Simulation(comm, cloud, FluidSettings(fluids=(WATER, LIGHT),
                                                remesh_projection=remesh_projection),
                     RemeshSettings(), TimeSettings(dt_max=5e-3, courant=1.0))
    sim.run(2.0, progress_every=0)
    c = sim.cloud
    assert _fluid_speed(c) < 1e-6 * np.sqrt(G * depth)
    assert c.n == cloud.n and np.abs(c.x - cloud.x).max() < 1e-6 * h
    assert np.array_equal(c.material, cloud.material)
    # What the solve did to the volume (the remesh may add or drop half a corner cell
    # of the tank, whose Delaunay diagonal is a tie: 0.57 % either way, one fluid too).
    assert abs(sum(row["volume_solve"] for row in sim.history)) < 1e-8 * sim.volume0


# -- viscosity per particle -----------------------------------------------------------------
_ANGLE = np.pi / 6
_SLOPE = np.array([np.cos(_ANGLE), np.sin(_ANGLE)])


def _incline(material, dx, body, h=0.02):
    """A block resting on a no-slip wall inclined at 30 degrees (test_fluid.py), at x + dx.

    Jittered: on an exact lattice Delaunay breaks cocircular ties by the whole cloud,
    so one block would not be triangulated the same alone and beside another.
    """
    rotation = np.array([[np.cos(_ANGLE), -np.sin(_ANGLE)], [np.sin(_ANGLE), np.cos(_ANGLE)]])
    block = geometry.box([0.1, h], [0.3, 0.1], h, jitter=0.05, seed=4, material=material)
    block.x = block.x @ rotation.T
    line = np.array([[0.0, 0.0], [0.8, 0.0]]) @ rotation.T
    return _moved(ParticleCloud.concatenate([block, geometry.wall(line, h, layers=2, body=body)]), dx)


def _slides(comm, cloud, fluid, offsets, h=0.02):
    """For the block at each offset: mean and bottom-row along-slope velocity over g sin t."""
    # The volume recovery's target is the whole cloud's volume, so it would couple
    # blocks that the solve keeps apart: off, to compare one block with two.
    sim = _run(comm, cloud, 20, fluid, dt=2e-3, remesh=RemeshSettings(volume_recovery=False))
    c = sim.cloud
    free = float(np.dot(fluid.gravity, _SLOPE)) * sim.t
    out = []
    for dx in offsets:
        water = (c.kind == Kind.FLUID) & (np.abs(c.x[:, 0] - dx - 0.3) < 0.5)
        along = c.v[water] @ _SLOPE
        height = (c.x[water] - [dx, 0.0]) @ np.array([-_SLOPE[1], _SLOPE[0]])
        mean = np.sum(c.mass[water] * along) / np.sum(c.mass[water])
        out.append((mean / free, along[height < 1.5 * h].mean() / free))
    return out


def test_viscous_and_water_blocks_side_by_side_slide_as_they_do_alone(comm):
    gravity, gap = (0.0, -G), 1.0
    viscous, water = Fluid(1000.0, 10.0), Fluid(1000.0, 1e-3)
    both = _slides(comm, ParticleCloud.concatenate([_incline(0, 0.0, 0), _incline(1, gap, 1)]),
                   FluidSettings(fluids=(viscous, water), gravity=gravity), (0.0, gap))
    alone_viscous = _slides(comm, _incline(0, 0.0, 0), FluidSettings(mu=10.0, gravity=gravity), (0.0,))[0]
    alone_water = _slides(comm, _incline(0, gap, 0), FluidSettings(mu=1e-3, gravity=gravity), (gap,))[0]
    # Measured: differences below 1e-5 of the values.
    assert both[0] == pytest.approx(alone_viscous, rel=1e-4)
    assert both[1] == pytest.approx(alone_water, rel=1e-4)
    # And the two differ as viscosity makes them: the no-slip wall holds the viscous
    # block's bottom row back (0.61 of the free value), the water's keeps up.
    assert both[0][1] < 0.75
    assert both[1][1] > 0.95 and both[1][0] > 0.95


# -- where rho and mu come from -------------------------------------------------------------
def test_cell_values_are_the_mean_of_the_materials_they_hold_on_every_rank(comm):
    h = 0.05
    fluid = geometry.box([h, h], [0.6, 0.4], h, jitter=0.1, seed=2)
    cloud = ParticleCloud.concatenate([fluid, geometry.tank([0.6 + h, 0.6], h, layers=2)])
    rng = np.random.default_rng(5)
    cloud.material[:] = rng.integers(0, 3, cloud.n)       # walls too: they must not count
    settings = FluidSettings(fluids=(Fluid(1000.0, 1e-3), Fluid(800.0, 0.5), Fluid(3000.0, 2.0)))
    material = np.where(cloud.kind == Kind.FLUID, cloud.material, -1)
    shape = rank0_shape(comm, cloud)
    fem = create_fem_mesh(comm, cloud, shape)
    Q = compat.cellwise_functionspace(fem.mesh)
    rho, mu = dolfinx.fem.Function(Q), dolfinx.fem.Function(Q)
    present = _cell_properties(fem, settings, cloud.x, material, rho, mu)
    x = ufl.SpatialCoordinate(fem.mesh)
    measured = np.array([dolfinx.fem.assemble_scalar(compat.form(f * ufl.dx))
                         for f in (rho, mu, rho * x[0], mu * x[1])])
    measured = comm.allreduce(measured, op=MPI.SUM)
    expected = None
    if comm.rank == 0:   # from the alpha shape's cells, independently of dolfinx's order
        cells = shape.cells
        area = circumradius_and_measure(cloud.x, cells)[1]
        centroid = cloud.x[cells].mean(axis=1)
        rho_k, mu_k = settings.properties()
        # A wall node holds the material of the nearest fluid particle of the mesh.
        nodes = np.unique(cells)
        fluid_nodes, wall_nodes = nodes[material[nodes] >= 0], nodes[material[nodes] < 0]
        distance = np.linalg.norm(cloud.x[wall_nodes][:, None] - cloud.x[fluid_nodes][None], axis=2)
        held_by = material.copy()
        held_by[wall_nodes] = material[fluid_nodes[distance.argmin(axis=1)]]
        held = np.stack([(held_by[cells] == k).any(axis=1) for k in range(3)], axis=1)
        cell_rho = held @ rho_k / held.sum(axis=1)
        cell_mu = held @ mu_k / held.sum(axis=1)
        assert (held.sum(axis=1) > 1).any() and (held.sum(axis=1) == 1).any()
        expected = np.array([area @ cell_rho, area @ cell_mu, area @ (cell_rho * centroid[:, 0]),
                             area @ (cell_mu * centroid[:, 1])])
    expected = comm.bcast(expected, root=0)
    assert measured == pytest.approx(expected, rel=1e-12)
    assert present.tolist() == [1000.0, 800.0, 3000.0]
    for f in (rho, mu):
        compat.petsc_vec(f).destroy()


def test_every_cell_between_two_layers_has_the_same_rho_walls_too(comm):
    # The band between the heavy fluid's top row and the light fluid's bottom row: the
    # mean of its nodes would give 900 and 800 in neighbouring cells (2:1 and 1:2),
    # and 1000 or 700 where a cell's fluid nodes are of one row and the rest walls.
    cloud = _layers()
    shape = rank0_shape(comm, cloud)
    fem = create_fem_mesh(comm, cloud, shape)
    Q = compat.cellwise_functionspace(fem.mesh)
    rho, mu = dolfinx.fem.Function(Q), dolfinx.fem.Function(Q)
    material = np.where(cloud.kind == Kind.FLUID, cloud.material, -1)
    _cell_properties(fem, FluidSettings(fluids=(WATER, LIGHT)), cloud.x, material, rho, mu)
    y = cloud.x[fem.cell_particles(), 1]
    band = (y.min(axis=1) > 0.15) & (y.max(axis=1) < 0.21)
    values = rho.x.array[compat.cellwise_dofs(Q)]
    walls = (cloud.kind[fem.cell_particles()] != Kind.FLUID).any(axis=1)
    assert comm.allreduce(int((band & walls).sum()), op=MPI.SUM) >= 4
    assert np.all(values[band] == 850.0)
    assert np.all((values[~band] == 1000.0) | (values[~band] == 700.0))
    for f in (rho, mu):
        compat.petsc_vec(f).destroy()


def test_one_rank_and_all_ranks_agree_with_two_fluids(comm):
    h = 0.04
    lower = geometry.box([h, h], [0.2, 0.12], h, material=1)
    upper = geometry.box([h, 0.16], [0.2, 0.28], h, material=0)
    cloud = ParticleCloud.concatenate([lower, upper, geometry.tank([0.48, 0.4], h, layers=2)])
    settings = FluidSettings(fluids=(Fluid(900.0, 1e-3), Fluid(1200.0, 0.1)))
    here = _run(comm, cloud, 8, settings, dt=4e-3)
    alone = _run(MPI.COMM_SELF, cloud, 8, settings, dt=4e-3)
    for a, b in zip(here.history, alone.history):
        assert a["iterations"] == b["iterations"]
        assert a["kinetic"] == pytest.approx(b["kinetic"], rel=1e-6, abs=1e-12)
    assert np.abs(here.cloud.x - alone.cloud.x).max() < 1e-9


def test_masses_and_flying_volume_use_each_particles_own_rho(comm):
    h = 0.04
    pool = _tank(0, h=h, width=0.4, depth=0.16)
    drop = ParticleCloud([[0.2, 0.45]], h)
    cloud = ParticleCloud.concatenate([pool, drop])
    one = Simulation(comm, cloud, FluidSettings())
    cloud.material[-1] = 1
    two = Simulation(comm, cloud, FluidSettings(fluids=(WATER, HEAVY)))
    # The flying drop's mass is its own rho times h^2, and its volume comes back the same.
    assert two.cloud.mass[-1] == pytest.approx(HEAVY.rho * h**2, rel=1e-12)
    assert one.cloud.mass[-1] == pytest.approx(WATER.rho * h**2, rel=1e-12)
    assert two.volume0 == pytest.approx(one.volume0, rel=1e-12)
    assert np.array_equal(two.cloud.mass[:-1], one.cloud.mass[:-1])


def test_inserted_particles_take_the_material_of_their_cell():
    # One triangle far larger than h: a particle goes in at its centroid.
    cloud = ParticleCloud([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [3.0, 3.0]], 0.1,
                          material=[2, 2, 0, 1])

    class Shape:
        cells = np.array([[0, 1, 2]])

    new = insertions(cloud, Shape(), RemeshSettings().cloud_health(2)[2])
    assert new.n == 1 and new.material[0] == 2       # two nodes of 2 against one of 0
    cloud.material[:3] = [4, 1, 3]                   # a tie: the node nearest the centroid
    cloud.x[1] = [0.3, 0.3]
    new = insertions(cloud, Shape(), RemeshSettings().cloud_health(2)[2])
    assert new.material[0] == 1


# -- checkpoints and output ------------------------------------------------------------------
def test_checkpoint_keeps_the_material_and_restarts_exactly(comm, shared_tmp):
    settings = FluidSettings(fluids=(WATER, HEAVY))
    cloud = _tank(0, width=0.16, depth=0.24)
    cloud.material[(cloud.kind == Kind.FLUID) & (cloud.x[:, 0] > 0.1)] = 1
    whole = _run(comm, cloud, 6, settings, dt=4e-3)
    first = _run(comm, cloud, 3, settings, dt=4e-3)
    path = shared_tmp / "materials.npz"
    first.checkpoint(path)
    second = Simulation(comm, cloud, settings, RemeshSettings(), TimeSettings(dt_max=4e-3, courant=1.0))
    second.restore(path)
    assert np.array_equal(second.cloud.material, first.cloud.material)
    assert (second.cloud.material == 1).sum() == (cloud.material == 1).sum()
    second.run(np.inf, max_steps=3, progress_every=0)
    for name, array in whole.cloud.as_dict().items():
        assert np.array_equal(array, getattr(second.cloud, name)), name
    # A run of one fluid cannot continue a checkpoint of two.
    single = Simulation(comm, _tank(0, width=0.16, depth=0.24))
    t = single.t
    with pytest.raises(ValueError, match=r"materials.npz: .*material 1 \(\d+ fluid particles\)"):
        single.restore(path)
    assert single.t == t and not (single.cloud.material == 1).any()


def test_old_checkpoints_without_material_load_as_material_0():
    cloud = ParticleCloud([[0.0, 0.0], [1.0, 0.0]], 0.1, material=[3, 1])
    data = cloud.as_dict()
    assert np.array_equal(ParticleCloud.from_dict(data).material, [3, 1])
    del data["material"]
    assert np.array_equal(ParticleCloud.from_dict(data).material, [0, 0])


def test_material_goes_to_the_particle_files(comm, tmp_path):
    if comm.rank != 0:
        return
    cloud = ParticleCloud([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]], 0.1, material=[0, 2, 1])
    series = io.ParaViewSeries(tmp_path, "m")
    series.write(0.0, cloud, np.array([[0, 1, 2]]))
    text = (tmp_path / "m_particles_000000.vtu").read_text()
    assert 'type="Int32" Name="material"' in text


def test_the_cloud_keeps_material_through_its_changes():
    a = geometry.box([0, 0], [0.2, 0.1], 0.1, material=1)
    b = geometry.box([1, 0], [1.2, 0.1], 0.1, material=3)
    c = ParticleCloud.concatenate([a, b])
    assert c.material.dtype == np.int32
    assert np.array_equal(c.material, [1] * a.n + [3] * b.n)
    assert np.array_equal(c.subset([0, a.n]).material, [1, 3])
    c.remove([0])
    assert c.material[0] == 1 and c.n == a.n + b.n - 1
    c.relabel([0], Kind.FLUID, material=5)
    assert c.material[0] == 5 and c.copy().material[0] == 5
    assert (geometry.polygon([[0, 0], [1, 0], [0, 1]], 0.25, material=2).material == 2).all()


# -- bad input --------------------------------------------------------------------------------
def test_a_fluid_particle_without_a_fluid_is_a_clear_error(comm):
    cloud = _tank(0, h=0.05, width=0.2, depth=0.2)
    fluid = cloud.kind == Kind.FLUID
    cloud.material[np.flatnonzero(fluid)[:3]] = 2
    with pytest.raises(ValueError, match=r"no Fluid for material 2 \(3 fluid particles\).*has 2"):
        Simulation(comm, cloud, FluidSettings(fluids=(WATER, HEAVY)))
    with pytest.raises(ValueError, match=r"material 2 \(3 fluid particles\).*fluids is empty"):
        Simulation(comm, cloud, FluidSettings())
    cloud.material[fluid] = 0
    cloud.material[~fluid] = 7          # walls carry no material: not checked
    Simulation(comm, cloud, FluidSettings())


@pytest.mark.parametrize("material, message", [
    (-1, "material must be >= 0"),
    ([0, -2], "material must be >= 0, got -2 at particle 1"),
    (0.5, "material must be integers"),
    ([True, False], "material must be integers"),
    ([0, 1, 2], "material has shape"),
])
def test_bad_material_names_the_problem(material, message):
    with pytest.raises(ValueError, match=message):
        ParticleCloud([[0.0, 0.0], [1.0, 0.0]], 0.1, material=material)


def test_whole_floats_are_materials():
    assert np.array_equal(ParticleCloud([[0.0, 0.0], [1.0, 0.0]], 0.1, material=[1.0, 0.0]).material, [1, 0])


@pytest.mark.parametrize("kwargs, message", [
    (dict(rho=-1.0, mu=1e-3), "Fluid.rho must be a positive"),
    (dict(rho=1000.0, mu=0.0), "Fluid.mu must be a positive"),
    (dict(rho=float("nan"), mu=1e-3), "Fluid.rho must be a positive"),
    (dict(rho="water", mu=1e-3), "Fluid.rho must be a positive"),
    (dict(rho=True, mu=1e-3), r"Fluid.rho must be a positive number, got True \(bool\)"),
    (dict(rho=1000.0, mu=None), r"Fluid.mu must be a positive number, got None"),
])
def test_bad_fluid_names_the_problem(kwargs, message):
    with pytest.raises(ValueError, match=message):
        Fluid(**kwargs)


def test_fluids_must_be_fluids():
    with pytest.raises(ValueError, match=r"fluids\[1\] must be a Fluid"):
        FluidSettings(fluids=(WATER, 1000.0))
    settings = FluidSettings(fluids=[WATER, HEAVY])
    assert settings.fluids == (WATER, HEAVY)
    assert FluidSettings(rho=900.0, mu=0.2).materials == (Fluid(900.0, 0.2),)
    rho, mu = settings.properties()
    assert rho.tolist() == [1000.0, 2000.0] and mu.tolist() == [1e-3, 1e-3]


def test_layered_fluid_stays_at_rest_in_3d(comm):
    # The 3-D lattice: its ties split without flat cells, the band between the layers
    # one rho, walls included.
    cloud = lattice_tank_3d(interface=0.14)
    sim = Simulation(comm, cloud, FluidSettings(gravity=(0.0, 0.0, -G), fluids=(WATER, LIGHT)),
                     RemeshSettings(min_measure=1e-3), TimeSettings(dt_max=5e-3))
    sim.run(0.25, progress_every=0)
    speed = np.linalg.norm(sim.cloud.v[sim.cloud.kind == Kind.FLUID], axis=1).max()
    assert speed < 1e-6 * np.sqrt(G * 0.24)
    assert max(abs(r["total_volume"] / sim.volume0 - 1) for r in sim.history) < 1e-9


@pytest.mark.parametrize("name, value", [("rho", 500.0), ("mu", 0.1)])
def test_a_single_fluids_rho_or_mu_beside_fluids_is_refused_not_dropped(name, value):
    # It was not used, without a word: the run was of the fluids' water.
    with pytest.raises(ValueError, match=rf"{name}={value!r} is the single fluid's and is not used"):
        FluidSettings(fluids=(WATER,), **{name: value})
    FluidSettings(fluids=(WATER,), rho=1000.0)      # the default, given: nothing lost
