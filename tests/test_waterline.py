"""The waterline: water at rest in a tank whose wall particles do not stand at the
heights of the water's rows (pfem_dolfinx/waterline.py)."""

import numpy as np
import pytest
G = 9.81

from pfem_dolfinx import Kind, ParticleCloud, RemeshSettings, alpha_shape, geometry
from pfem_dolfinx.fluid import FluidSettings
from pfem_dolfinx.simulation import Simulation, TimeSettings
from pfem_dolfinx.waterline import dry_wall_pressure, surface_force

H = 0.04
DEPTH = 0.32


def _tank_2d(height):
    """Water on the lattice up to DEPTH in a tank ``height`` high: for 0.5 the side
    walls' spacing is 0.0417, and their particles stand at 0.2917 and 0.3333 about
    the water line."""
    water = geometry.box([H, H], [0.4, DEPTH], H)
    return ParticleCloud.concatenate([water, geometry.tank([0.4 + H, height], H, layers=2)])


def _at_rest(comm, cloud, fluid, remesh=None, steps=40):
    sim = Simulation(comm, cloud, fluid, remesh or RemeshSettings(), TimeSettings(dt_max=5e-3))
    sim.run(np.inf, max_steps=steps, progress_every=0)
    c = sim.cloud
    speed = np.linalg.norm(c.v[c.kind == Kind.FLUID], axis=1).max() / np.sqrt(G * DEPTH)
    return sim, speed


@pytest.mark.parametrize("height", [0.49, 0.50, 0.51, 0.52])
def test_water_at_rest_stays_at_rest_whatever_the_wall_spacing(comm, height):
    # 0.52 puts the wall particles at the rows' heights; the others do not. With p = 0
    # at the dry wall particle above the water line the corner water moved (0.49 and
    # 0.50: 8.5e-2 and 2.0e-1 sqrt(g H) after 40 steps), and with that cell dropped
    # instead, the free surface ran down to a wall particle under the water (0.51:
    # 1.5e-2). Now 2-5e-10.
    sim, speed = _at_rest(comm, _tank_2d(height), FluidSettings(gravity=(0.0, -G)))
    assert speed < 1e-3
    c = sim.cloud
    floor = (c.kind == Kind.WALL) & np.isclose(c.x[:, 1], 0.0) & (np.abs(c.x[:, 0] - 0.22) < 0.1)
    assert c.p[floor].mean() == pytest.approx(1000 * G * DEPTH, rel=0.02)
    assert all(r["retries"] == 0 for r in sim.history)


def test_the_papers_zero_pressure_at_dry_walls_moves_that_water(comm):
    # What the hydrostatic pressure of dry wall nodes fixes: the same tank with the
    # paper's p = 0 on every node wetted only by the free surface, and the dry cells
    # dropped as before.
    _, speed = _at_rest(comm, _tank_2d(0.50), FluidSettings(gravity=(0.0, -G), dry_wall_pressure="zero"),
                        RemeshSettings(keep_dry_wall_cells=False))
    assert speed > 0.02


def test_water_at_rest_in_3d_whatever_the_wall_spacing(comm):
    # A tank 0.42 m high at h = 0.04: the side walls' particles miss the water line
    # (with p = 0 there, the 3-D default until the twenty-second session: 0.34 sqrt(g H)
    # after 40 steps, 2 steps retried, 7.9 % drift).
    water = geometry.box([H, H, H], [0.32, 0.24, 0.24], H)
    cloud = ParticleCloud.concatenate([water, geometry.tank([0.32 + H, 0.24 + H, 0.42], H, layers=2)])
    sim, _ = _at_rest(comm, cloud, FluidSettings(gravity=(0.0, 0.0, -G)),
                      RemeshSettings(min_measure=1e-3))
    c = sim.cloud
    assert np.linalg.norm(c.v[c.kind == Kind.FLUID], axis=1).max() < 1e-3 * np.sqrt(G * 0.24)
    assert all(r["retries"] == 0 for r in sim.history)


def _corner():
    """The tank 0.5 m high of the tests above, its alpha shape, and the free-surface
    particle (0.04, 0.32) at the left wall."""
    cloud = _tank_2d(0.50)
    shape = alpha_shape(cloud, RemeshSettings(), np.array([0.0, 1.0]))
    water = int(np.argmin(np.linalg.norm(cloud.x - [0.04, DEPTH], axis=1)))
    return cloud, shape, water


def test_a_dry_wall_node_holds_the_hydrostatic_pressure_of_its_height():
    cloud, shape, water = _corner()
    rho = np.where(cloud.kind == Kind.FLUID, 1000.0, np.nan)
    p = dry_wall_pressure(cloud, shape, rho, (0.0, -G))
    dry = np.flatnonzero(p)
    # The wall particles at 0.3333 and 0.375 on both walls: the two cells of the
    # corner particle and the wall above it (a wedge that the paper's p = 0 let the
    # water climb) hold the water's hydrostatic pressure, negative above the water
    # line; the one at 0.2917 has a cell with an interior fluid node and is solved for.
    assert len(dry) == 4 and (cloud.kind[dry] == Kind.WALL).all()
    assert np.allclose(p[dry], -1000 * G * (cloud.x[dry, 1] - DEPTH))
    assert set(dry) <= set(shape.atmospheric)


def test_the_traction_of_a_free_surface_facet_where_p_is_not_zero():
    cloud, shape, water = _corner()
    facet = next(f for f in shape.free_surface_facets if water in f and (cloud.kind[f] == Kind.WALL).any())
    wall = int(facet[facet != water][0])
    p = np.zeros(cloud.n)
    p[wall] = -100.0
    force = surface_force(cloud, shape, p)
    # int_F p N_i n = |F| (p_i + p_i + p_j) / 6, n out of the water (away from the cell).
    edge = cloud.x[wall] - cloud.x[water]
    length = np.linalg.norm(edge)
    outward = np.array([edge[1], -edge[0]]) / length
    assert outward[1] > 0
    assert np.allclose(force[water], length * (-100.0) / 6 * outward)
    assert np.allclose(force[wall], length * (-200.0) / 6 * outward)
    assert np.count_nonzero(force.any(axis=1)) == 2
    assert not surface_force(cloud, shape, np.zeros(cloud.n)).any()


def test_the_dry_wall_settings():
    assert RemeshSettings().keeps_dry_wall_cells(2) and RemeshSettings().keeps_dry_wall_cells(3)
    assert not RemeshSettings(keep_dry_wall_cells=False).keeps_dry_wall_cells(2)
    assert FluidSettings().dry_walls() == "hydrostatic"
    assert FluidSettings(gravity=(0.0, 0.0, -G)).dry_walls() == "hydrostatic"
    assert FluidSettings(tau="paper").dry_walls() == "zero"
    assert FluidSettings(tau="paper", dry_wall_pressure="hydrostatic").dry_walls() == "hydrostatic"
    with pytest.raises(ValueError, match="dry_wall_pressure must be one of"):
        FluidSettings(dry_wall_pressure="none")


@pytest.mark.parametrize("gdim", [2, 3])
@pytest.mark.parametrize("gap", [0.5, 1.5, 2.5])
def test_a_droplet_beside_a_wall_falls_as_it_would_in_the_air(comm, gdim, gap):
    # A lone fluid particle within the contact distance of a side wall makes cells with
    # the wall's particles, which only it wets. Their dry-wall pressure extrapolated
    # from it was the hydrostatic pressure of water that is not there, and held it up:
    # thrown upwards at 0.5 m/s it stopped and stayed in the air (x = 0.5-2.5 h from
    # the wall, 2-D and 3-D). Its cells are all at p = 0 now, and it flies.
    h, dt, steps, v0 = 0.04, 5e-3, 20, 0.5
    start = [gap * h] + [0.3] * (gdim - 2) + [0.4]
    drop = ParticleCloud([start], h, v=[[0.0] * (gdim - 1) + [v0]])
    tank = (geometry.tank([0.6, 0.8], h, layers=2) if gdim == 2
            else geometry.tank([0.6, 0.6, 0.8], h, layers=2))
    gravity = (0.0,) * (gdim - 1) + (-G,)
    sim = Simulation(comm, ParticleCloud.concatenate([drop, tank]), FluidSettings(gravity=gravity),
                     RemeshSettings(), TimeSettings(dt_max=dt))
    sim.run(np.inf, max_steps=steps, progress_every=0)
    assert any(row["isolated"] == 0 for row in sim.history)   # it was in the mesh
    rise = v0 * steps * dt - G * dt**2 * steps * (steps + 1) / 2   # the loop's symplectic Euler
    assert sim.cloud.x[0, -1] - start[-1] == pytest.approx(rise, abs=1e-5)
    assert sim.cloud.v[0, -1] == pytest.approx(v0 - G * steps * dt, abs=1e-4)
    assert sim.cloud.x[0, :-1] == pytest.approx(start[:-1], abs=1e-6)


def test_a_film_on_a_wall_that_only_the_free_surface_makes_runs_down_it(comm):
    # A column of particles one spacing from a side wall: every one of them is on the
    # free surface, so the wall beside them is wetted by no pressure unknown, and the
    # film falls freely instead of standing on the hydrostatic pressure of a pool.
    h, dt, steps = 0.04, 5e-3, 10
    film = ParticleCloud([[h, y] for y in np.arange(0.4, 0.6 + h / 2, h)], h)
    tank = geometry.tank([0.6, 0.8], h, layers=2)
    sim = Simulation(comm, ParticleCloud.concatenate([film, tank]), FluidSettings(gravity=(0.0, -G)),
                     RemeshSettings(), TimeSettings(dt_max=dt))
    y0 = film.x[:, 1].copy()
    sim.run(np.inf, max_steps=steps, progress_every=0)
    fall = -G * dt**2 * steps * (steps + 1) / 2
    assert sim.cloud.x[: film.n, 1] - y0 == pytest.approx(np.full(film.n, fall), abs=1e-4)
