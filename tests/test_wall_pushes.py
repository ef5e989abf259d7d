"""Fluid particles that come nearer a wall than ``wall_distance * h`` are put back out
along the wall's normal, their velocity into the wall taken away
(pfem_dolfinx.cloud_health.wall_pushes); before, they were removed with their water."""

import numpy as np
import pytest

from pfem_dolfinx import Kind, ParticleCloud, RemeshSettings, geometry
from pfem_dolfinx.cloud_health import cloud_checks, crossed_walls, wall_pushes
from pfem_dolfinx.fluid import FluidSettings
from pfem_dolfinx.simulation import Simulation, TimeSettings

H = 0.1


def _pushed(walls, points, velocities, escaped=None, settings=None):
    fluid = ParticleCloud(np.asarray(points, float), H, v=np.asarray(velocities, float))
    cloud = ParticleCloud.concatenate([fluid, walls])
    mask = np.zeros(cloud.n, bool) if escaped is None else np.r_[escaped, [False] * walls.n]
    index, x, v = wall_pushes(cloud, settings or RemeshSettings(), mask)
    return cloud, index, x, v


def test_a_particle_near_a_floor_is_put_back_with_no_velocity_into_it():
    floor = geometry.wall([[0.0, 0.0], [1.0, 0.0]], H, layers=2)     # normals +y
    # Within 0.5 h of a floor particle: 0.02 h along the floor from it.
    points = [[0.42, 0.03], [0.22, 0.03], [0.62, 0.07], [0.82, 0.02]]
    velocities = [[0.2, -0.5], [0.2, 0.5], [0.2, -0.5], [0.2, -0.5]]
    cloud, index, x, v = _pushed(floor, points, velocities, escaped=[False] * 3 + [True])
    # The first two: to 0.5 h over the floor; the third is far enough, the last escaped.
    assert index.tolist() == [0, 1]
    assert x == pytest.approx(np.array([[0.42, 0.05], [0.22, 0.05]]), abs=1e-9)
    assert v == pytest.approx(np.array([[0.2, 0.0], [0.2, 0.5]]), abs=1e-15)
    # Where it now is, the removal's test clears it.
    moved = cloud.copy()
    moved.x[index] = x
    gaps = np.linalg.norm(moved.x[:3, None] - floor.x[None], axis=2).min(axis=1)
    assert (gaps >= 0.5 * H).all()


def test_a_particle_in_a_corner_is_put_back_from_both_faces():
    tank = geometry.tank([1.0, 0.8], H, layers=2)
    _, index, x, v = _pushed(tank, [[0.02, 0.03]], [[-0.3, -0.4]])
    assert index.tolist() == [0]
    gaps = np.linalg.norm(x[0] - tank.x, axis=1)
    assert gaps.min() >= 0.5 * H and (x[0] > 0).all()
    # Pushed along the corner's normal, the average of its faces': nothing left along it.
    corner = np.array([1.0, 1.0]) / np.sqrt(2.0)
    assert x[0] - [0.02, 0.03] == pytest.approx(np.linalg.norm(x[0] - [0.02, 0.03]) * corner)
    assert v[0] @ corner == pytest.approx(0.0, abs=1e-12)


def test_a_droplet_between_two_wall_particles_is_put_back_over_the_surface():
    # Through the middle of the gap between two floor particles a droplet is never
    # nearer than 0.5 h to either: behind the floor's plane it is put back over it.
    floor = geometry.wall([[0.0, 0.0], [1.0, 0.0]], H, layers=2)
    points = [[0.45, 0.02], [0.55, -0.01], [0.65, -0.02], [0.25, -0.04]]
    velocities = [[0.1, -1.0]] * 4
    _, index, x, v = _pushed(floor, points, velocities, escaped=[False] * 3 + [True])
    # The first is in front of the floor (and 0.54 h from its particles), the last
    # escaped (0.4 h deep: it goes).
    assert index.tolist() == [1, 2]
    assert x == pytest.approx(np.array([[0.55, 0.05], [0.65, 0.05]]), abs=1e-9)
    assert v == pytest.approx(np.array([[0.1, 0.0], [0.1, 0.0]]), abs=1e-15)


def test_a_particle_that_crossed_a_wall_in_the_step_is_put_back_not_removed():
    floor = geometry.wall([[0.0, 0.0], [1.0, 0.0]], H, layers=2)
    # Deeper than behind_wall's tolerance (0.25 h) now: over the floor at the start
    # of the step, under its first layer at the end; and one under it all along.
    end = [[0.45, -0.06], [0.52, -0.12], [0.35, -0.06]]
    start = np.array([[0.45, 0.03], [0.52, 0.06], [0.35, -0.08]])
    fluid = ParticleCloud(np.asarray(end, float), H, v=np.tile([0.0, -1.0], (3, 1)))
    cloud = ParticleCloud.concatenate([fluid, floor])
    start = np.vstack([start, floor.x])
    assert crossed_walls(cloud, start)[:3].tolist() == [True, True, False]
    escaped, (index, x, v), remove = cloud_checks(cloud, RemeshSettings(), start=start)
    assert escaped[:3].tolist() == [False, False, True]
    assert index.tolist() == [0, 1] and 2 in remove and not {0, 1} & set(remove)
    assert x[:, 1] == pytest.approx([0.05, 0.05], abs=1e-9) and (v[:, 1] == 0).all()
    # Without the start positions the first two are escaped, as before.
    assert cloud_checks(cloud, RemeshSettings())[0][:3].tolist() == [True, True, True]
    with pytest.raises(ValueError, match="start must have the cloud's shape"):
        crossed_walls(cloud, start[:3])



@pytest.mark.parametrize("over_the_top, put_back", [(0.3, True), (0.7, False)])
def test_water_that_goes_over_a_rim_is_not_put_back_inside(over_the_top, put_back):
    # Over the left wall of a tank, from the wet side to beyond its outer layer, in one
    # step. Within 0.75 h of the top particle it lies over the inner face's top
    # particle, so it is behind that face at the end. Its path went through the face's
    # plane 0.3 h above the top particle (through the wall's top half-cell: it hit
    # the rim) or 0.7 h above it (over the wall): only the first is put back inside.
    h = 0.02
    tank = geometry.tank([0.4, 0.3], h, layers=2)
    top = tank.x[:, 1].max()
    y = top + over_the_top * h
    fluid = ParticleCloud(np.array([[-0.03, y]]), h, v=np.array([[-2.0, 0.0]]))
    cloud = ParticleCloud.concatenate([fluid, tank])
    start = cloud.x.copy()
    start[0] = [0.02, y]
    assert crossed_walls(cloud, start)[0] == put_back
    escaped, (index, x, _), remove = cloud_checks(cloud, RemeshSettings(), start=start)
    if put_back:
        assert index.tolist() == [0] and x[0, 0] > 0 and 0 not in remove
    else:
        # Past the rim on the dry side: escaped, as water that went over the top.
        assert escaped[0] and 0 in remove and 0 not in index

@pytest.mark.parametrize("x0", [0.2, 0.205, 0.21, 0.2149])
def test_a_droplet_lands_on_the_floor_wherever_it_falls(comm, x0):
    # Before, the one falling through the middle of two floor particles (x0 = 0.21)
    # went through the floor and was removed as escaped: the run ran out of fluid.
    h = 0.02
    drop = ParticleCloud(np.array([[x0, 0.1]]), h, v=np.array([[0.0, -1.0]]))
    sim = Simulation(comm, ParticleCloud.concatenate([drop, geometry.tank([0.6, 0.4], h)]),
                     FluidSettings(), RemeshSettings(),
                     TimeSettings(dt_max=5e-3, courant=1.0, viscous_number=0.0))
    sim.run(0.3, progress_every=0)
    assert sim.cloud.kind[0] == Kind.FLUID and sum(row["escaped"] for row in sim.history) == 0
    assert sim.cloud.x[0, 0] == pytest.approx(x0, abs=1e-12)
    assert 0.0 <= sim.cloud.x[0, 1] <= 0.5 * h * (1 + 1e-6)
    assert sum(row["pushed"] for row in sim.history) > 5


def test_the_velocity_into_a_moving_wall_is_that_relative_to_it():
    floor = geometry.wall([[0.0, 0.0], [1.0, 0.0]], H, layers=1)
    floor.v[:] = [0.0, -1.0]                                  # the floor moves away
    _, index, x, v = _pushed(floor, [[0.42, 0.03]], [[0.0, -0.5]])
    assert index.tolist() == [0] and v[0] == pytest.approx([0.0, -0.5])
    floor.v[:] = [0.0, 1.0]                                   # the floor comes up
    _, _, _, v = _pushed(floor, [[0.42, 0.03]], [[0.0, -0.5]])
    assert v[0] == pytest.approx([0.0, 1.0])


def test_near_a_body_or_a_wall_with_no_normal_the_particle_still_goes():
    bare = geometry.tank([1.0, 0.8], H, layers=2)
    bare.normal[:] = 0.0
    body = geometry.box([0.6, 0.3], [1.0, 0.5], H, kind=Kind.RIGID, body=1)
    # Near the bare floor, under the body, and far from both.
    fluid = ParticleCloud(np.array([[0.42, 0.03], [0.72, 0.27], [0.3, 0.25]]), H)
    cloud = ParticleCloud.concatenate([fluid, bare, body])
    escaped, (index, _, _), remove = cloud_checks(cloud, RemeshSettings())
    assert not escaped.any() and index.size == 0 and remove.tolist() == [0, 1]
    # wall_distance = 0: neither pushed nor removed.
    escaped, (index, _, _), remove = cloud_checks(cloud, RemeshSettings(wall_distance=0.0))
    assert index.size == 0 and remove.size == 0


def test_a_drop_thrown_at_a_wall_runs_down_it(comm):
    # Twelve particles at 1.5 m/s into the right wall. Removed at the wall, it had 4
    # particles left after 38 steps and none after 75.
    h = 0.02
    drop = geometry.box([0.40, 0.20], [0.44, 0.26], h)
    drop.v[:, 0] = 1.5
    cloud = ParticleCloud.concatenate([drop, geometry.tank([0.5 + h, 0.4], h, layers=2)])
    sim = Simulation(comm, cloud, FluidSettings(), RemeshSettings(), TimeSettings(dt_max=4e-3))
    lowest = []
    for _ in range(80):
        sim.step()
        fluid = sim.cloud.kind == Kind.FLUID
        gaps = np.linalg.norm(sim.cloud.x[fluid][:, None] - sim.cloud.x[~fluid][None], axis=2)
        assert gaps.min() >= 0.5 * h * (1 - 1e-9)
        lowest.append(sim.cloud.x[fluid, 1].min())
    assert sum(row["pushed"] for row in sim.history) > 0
    assert fluid.sum() >= 5                # merged as the drop piles up at the wall
    assert lowest[-1] < 0.5 * lowest[0]    # down the wall to the floor
