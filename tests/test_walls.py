"""Wall normals, slip particles and the behind-wall check (pfem_dolfinx.walls)."""

import numpy as np
import pytest

from pfem_dolfinx import Kind, ParticleCloud, geometry
from pfem_dolfinx import RemeshSettings
from pfem_dolfinx.cloud_health import cloud_checks
from pfem_dolfinx.walls import behind_wall, beside_every_wall, slip_normals, upstream_velocity

H = 0.1


def _escaped_points(walls, points, **kwargs):
    """behind_wall for fluid particles at ``points`` in front of the wall particles."""
    fluid = ParticleCloud(np.asarray(points, dtype=float), H)
    cloud = ParticleCloud.concatenate([fluid, walls])
    mask = behind_wall(cloud, **kwargs)
    assert not mask[fluid.n:].any(), "only fluid particles can escape"
    return mask[:fluid.n].tolist()


@pytest.mark.parametrize("layers", [1, 2])
def test_tank_reports_fluid_between_beyond_and_below_its_walls(layers):
    tank = geometry.tank([1.0, 0.8], H, layers=layers)
    inside = [[0.5, 0.4], [0.5, 0.03], [0.03, 0.4], [0.03, 0.03], [0.97, 0.6], [0.02, 0.0]]
    assert _escaped_points(tank, inside) == [False] * len(inside)
    outside = [[-0.05, 0.4], [1.05, 0.3], [0.5, -0.05], [-0.15, 0.4], [-0.05, -0.05],
               [0.03, -0.04], [0.5, -1.0], [3.0, -0.5]]
    assert _escaped_points(tank, outside) == [True] * len(outside)


def test_far_from_every_wall_and_above_the_floor_is_not_decidable():
    tank = geometry.tank([1.0, 0.8], H, layers=2)
    assert _escaped_points(tank, [[-1.0, 0.5], [0.5, 3.0]]) == [False, False]


def test_inclined_wall_front_and_back():
    # Walked left to right down a slope: the fluid (on the left) is above it.
    slope = geometry.wall([[0.0, 0.5], [1.0, 0.0]], H, layers=2)
    normal = np.array([0.5, 1.0]) / np.hypot(0.5, 1.0)
    assert np.allclose(slope.normal[0], normal)
    on_slope = np.array([0.5, 0.25])
    points = [on_slope + 0.1 * H * normal, on_slope + 0.5 * H * normal,
              on_slope - 0.4 * H * normal, on_slope - 1.5 * H * normal]
    assert _escaped_points(slope, points) == [False, False, True, True]


def test_convex_corners_of_an_obstacle_do_not_swallow_the_fluid_around_them():
    # A floor with a block on it: the block's top corners are convex seen from the fluid.
    floor = geometry.wall([[0, 0.6], [0, 0], [0.3, 0], [0.3, 0.3], [0.7, 0.3], [0.7, 0],
                           [1, 0], [1, 0.6]], H, layers=2)
    around = [[0.25, 0.33], [0.27, 0.3], [0.3, 0.34], [0.73, 0.32], [0.35, 0.35],
              [0.33, 0.32], [0.5, 0.32], [0.26, 0.15]]
    assert _escaped_points(floor, around) == [False] * len(around)
    inside = [[0.35, 0.25], [0.5, 0.27], [0.67, 0.1], [0.32, 0.28], [0.5, 0.15]]
    assert _escaped_points(floor, inside) == [True] * len(inside)


def test_3d_tank_reports_fluid_through_faces_edges_and_floor():
    tank = geometry.tank([0.5, 0.4, 0.3], H, layers=2)
    inside = [[0.25, 0.2, 0.15], [0.03, 0.03, 0.03], [0.25, 0.2, 0.02], [0.47, 0.2, 0.2]]
    assert _escaped_points(tank, inside) == [False] * len(inside)
    outside = [[-0.05, 0.2, 0.15], [0.25, 0.45, 0.1], [0.25, 0.2, -0.05],
               [-0.05, -0.05, 0.1], [0.2, 0.2, -2.0]]
    assert _escaped_points(tank, outside) == [True] * len(outside)


def test_walls_without_normals_keep_the_bounding_box_test():
    tank = geometry.tank([1.0, 0.8], H, layers=2)
    bare = ParticleCloud(tank.x, H, kind=Kind.WALL, body=0)
    # Between the layers is inside the box: undecidable without normals.
    assert _escaped_points(bare, [[0.5, 0.4], [-0.05, 0.4], [-0.15, 0.4], [0.5, 2.0],
                                  [0.5, -0.2]]) == [False, False, True, False, True]


def test_beside_every_wall_is_judged_across_gravity_and_open_above():
    # The case behind_wall cannot decide (far from every wall, above the floor): the
    # walls' extent across gravity (+-2 h) holds the container, above it is open.
    tank = geometry.tank([1.0, 0.8], H, layers=2)     # walls x in [-0.1, 1.1]
    points = [[0.5, 0.4], [0.5, 30.0], [1.25, 0.5], [1.35, 0.5], [-1.0, 0.5], [-0.35, 3.0]]
    cloud = ParticleCloud.concatenate([ParticleCloud(np.array(points), H), tank])
    beside = beside_every_wall(cloud, (0.0, -9.81))
    assert beside[:len(points)].tolist() == [False, False, False, True, True, True]
    assert not beside[len(points):].any()
    # Gravity along x: the extent is in y, and the far-above point is now beside.
    assert beside_every_wall(cloud, (-9.81, 0.0))[:2].tolist() == [False, True]
    # Without gravity the box is closed on every side.
    assert beside_every_wall(cloud, (0.0, 0.0))[:2].tolist() == [False, True]
    # No walls: nothing to judge by.
    assert not beside_every_wall(ParticleCloud(np.array(points), H), (0.0, -9.81)).any()
    with pytest.raises(ValueError, match="margin"):
        beside_every_wall(cloud, (0.0, -9.81), margin=-1.0)


def test_no_walls_no_escape_and_simulation_uses_the_check():
    drops = ParticleCloud([[0.0, 0.0], [1.0, -5.0]], H)
    assert not behind_wall(drops).any()
    cloud = ParticleCloud.concatenate([ParticleCloud([[-0.05, 0.4]], H),
                                       geometry.tank([1.0, 0.8], H, layers=2)])
    escaped = cloud_checks(cloud, RemeshSettings())[0]
    assert escaped.tolist() == behind_wall(cloud).tolist()
    assert escaped[0]


@pytest.mark.parametrize("kwargs", [dict(tolerance=-1.0), dict(reach=0.0)])
def test_bad_parameters_name_the_problem(kwargs):
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        behind_wall(geometry.tank([1.0, 0.8], H), **kwargs)


def test_slip_normals_are_the_flagged_face_particles():
    tank = geometry.tank([1.0, 0.8], H, layers=2, slip=True)
    fluid = geometry.box([0.2, 0.2], [0.4, 0.4], H)
    cloud = ParticleCloud.concatenate([fluid, tank])
    indices, normals = slip_normals(cloud)
    assert (indices >= fluid.n).all() and indices.size == tank.n - 4   # 2 corners x 2 layers
    assert np.allclose(np.linalg.norm(normals, axis=1), 1.0)
    assert np.array_equal(normals, cloud.normal[indices])
    normals[:] = 0.0                                                    # a copy
    assert cloud.normal[indices].any()
    empty, none = slip_normals(geometry.tank([1.0, 0.8], H))
    assert empty.size == 0 and none.shape == (0, 2)


def test_fluid_inside_an_obstacle_is_behind_its_wall():
    block = geometry.wall([[0.3, 0.2], [0.3, 0.6], [0.7, 0.6], [0.7, 0.2]], H, layers=2,
                          closed=True)
    floor = geometry.wall([[0.0, 1.0], [0.0, 0.0], [1.0, 0.0], [1.0, 1.0]], H, layers=2, body=1)
    walls = ParticleCloud.concatenate([block, floor])
    inside = [[0.5, 0.4], [0.35, 0.45], [0.5, 0.55]]
    outside = [[0.15, 0.4], [0.5, 0.75], [0.85, 0.3], [0.5, 0.1]]
    assert _escaped_points(walls, inside + outside) == [True] * 3 + [False] * 4


def test_below_every_wall_is_judged_along_gravity():
    # Gravity along +x: the tank's right wall (x up to 1.1) is the lowest wall; a
    # particle past it has fallen out, one far below the floor in y is only beside.
    tank = geometry.tank([1.0, 0.8], H, layers=2)
    points = [[3.0, 0.4], [0.5, -3.0], [0.5, 0.4]]
    assert _escaped_points(tank, points) == [False, True, False]
    assert _escaped_points(tank, points, down=(9.81, 0.0)) == [True, False, False]
    # Gravity down -y gives the test without a direction, whatever its length.
    assert _escaped_points(tank, points, down=(0.0, -2.0)) == [False, True, False]
    with pytest.raises(ValueError, match="down"):
        behind_wall(tank, down=(0.0, 0.0))


def test_water_that_fell_past_every_wall_along_gravity_escapes():
    # Gravity along x: water that left the tank fell on along x for the rest of the
    # run (300 particles of a spilled tank, 5 m away after 1 s), never below the
    # lowest wall in y, so never removed.
    from mpi4py import MPI

    from pfem_dolfinx.fluid import FluidSettings
    from pfem_dolfinx.simulation import Simulation

    h = 0.04
    cloud = ParticleCloud.concatenate([geometry.box([0.2, h], [0.4 - h, 0.2], h),
                                       geometry.tank([0.4, 0.4], h, layers=2)])
    sim = Simulation(MPI.COMM_WORLD, cloud, FluidSettings(gravity=(9.81, 0.0)))
    fluid = np.flatnonzero(sim.cloud.kind == Kind.FLUID)
    x = sim.cloud.x.copy()
    x[fluid[-1]] = [2.0, 0.2]          # fallen past the right wall (x = 0.48)
    sim.cloud.x = x
    info = sim.step()
    assert info.escaped == 1
    assert (sim.cloud.x[sim.cloud.kind == Kind.FLUID, 0] < 0.5).all()
    # And such water is refused at the start, as below the floor is under -y gravity.
    with pytest.raises(ValueError, match="below every wall"):
        Simulation(MPI.COMM_WORLD, ParticleCloud.concatenate([cloud, ParticleCloud([[2.0, 0.2]], h)]),
                   FluidSettings(gravity=(9.81, 0.0)))


def _start(cloud):
    from mpi4py import MPI

    from pfem_dolfinx.simulation import Simulation

    return Simulation(MPI.COMM_WORLD, cloud)


def _square(x0, x1, y0, y1):          # clockwise
    return np.array([[x0, y0], [x0, y1], [x1, y1], [x1, y0]])


def test_a_wall_walked_the_wrong_way_is_named_as_such():
    # The error said only that the fluid started behind a wall: not that the tank's
    # polyline was walked with the fluid on its right, nor which wall.
    h = 0.02
    water = geometry.box([h, h], [0.2, 0.2], h)
    backwards = geometry.wall([[0.4, 0.4], [0.4, 0.0], [0.0, 0.0], [0.0, 0.4]], h, layers=2)
    with pytest.raises(ValueError, match="normals of wall body 0 point away .* the other way"):
        _start(ParticleCloud.concatenate([water, backwards]))
    # An obstacle walked counter-clockwise (body 1) in a right tank (body 0).
    pool = geometry.box([h, h], [0.38, 0.2], h)
    away = np.maximum(np.maximum(0.25 - pool.x[:, 0], pool.x[:, 0] - 0.33),
                      np.maximum(0.05 - pool.x[:, 1], pool.x[:, 1] - 0.13)) >= 2 * h - 1e-9
    pool = pool.subset(np.flatnonzero(away))
    square = _square(0.25, 0.33, 0.05, 0.13)
    tank = geometry.tank([0.4, 0.4], h, layers=2)
    with pytest.raises(ValueError, match="normals of wall body 1 point away"):
        _start(ParticleCloud.concatenate([
            pool, geometry.wall(square[::-1], h, layers=2, closed=True, body=1), tank]))
    _start(ParticleCloud.concatenate([pool, geometry.wall(square, h, layers=2, closed=True,
                                                          body=1), tank]))
    # Water truly inside a (clockwise) obstacle is not a wall walked the wrong way.
    block = geometry.wall(_square(0.1, 0.18, 0.05, 0.13), h, layers=2, closed=True, body=1)
    with pytest.raises(ValueError, match="start inside or behind a wall") as error:
        _start(ParticleCloud.concatenate([water, block, tank]))
    assert "the other way" not in str(error.value)


def test_a_3d_wall_with_its_normals_turned_away_is_named_without_polyline_advice():
    # In 3-D there is no polyline to walk the other way: the normals are to be turned.
    from mpi4py import MPI

    from pfem_dolfinx.fluid import FluidSettings
    from pfem_dolfinx.simulation import Simulation

    h = 0.05
    water = geometry.box([h, h, h], [0.2, 0.2, 0.2], h)
    tank = geometry.tank([0.3, 0.3, 0.3], h, layers=2)
    turned = ParticleCloud(tank.x, h, kind=tank.kind, body=tank.body, normal=-tank.normal)
    with pytest.raises(ValueError, match="normals of wall body 0 point away from this fluid: "
                                         "turn them round") as error:
        Simulation(MPI.COMM_WORLD, ParticleCloud.concatenate([water, turned]),
                   FluidSettings(gravity=(0.0, 0.0, -9.81)))
    assert "polyline" not in str(error.value)


def test_a_wall_walked_the_wrong_way_is_named_wherever_it_is_in_the_cloud():
    # With a drop below every wall as well (judged behind no wall particle, -1), the
    # tank was named only when the water came first in the cloud: -1 was read as
    # particle 0, the tank's own when it came first.
    h = 0.02
    water = geometry.box([h, h], [0.2, 0.2], h)
    backwards = geometry.wall([[0.4, 0.4], [0.4, 0.0], [0.0, 0.0], [0.0, 0.4]], h, layers=2)
    drop = ParticleCloud([[0.1, -0.3]], h)
    for parts in ([water, backwards, drop], [backwards, water, drop]):
        with pytest.raises(ValueError, match="37 fluid particle.*normals of wall body 0 point away"):
            _start(ParticleCloud.concatenate(parts))


def test_an_obstacle_walked_the_wrong_way_away_from_the_water_is_said():
    # It passed every check (no water near it at the start), and when the surge came
    # its water was removed as escaped: 84 % of it, with a drift of -0.5 % said.
    import warnings

    from pfem_dolfinx.simulation import TurnedWallWarning

    h = 0.02
    water = geometry.box([h, h], [0.2, 0.3], h)
    tank = geometry.tank([0.9, 0.5], h, layers=2)
    wedge = np.array([[0.40, 0.03], [0.50, 0.15], [0.60, 0.03]])     # clockwise
    with pytest.warns(TurnedWallWarning, match="all 150 fluid particles lie behind wall body 1"):
        _start(ParticleCloud.concatenate([water, tank, geometry.wall(wedge[::-1], h, layers=2,
                                                                     closed=True, body=1)]))
    with warnings.catch_warnings():
        warnings.simplefilter("error", TurnedWallWarning)
        _start(ParticleCloud.concatenate([water, tank, geometry.wall(wedge, h, layers=2,
                                                                     closed=True, body=1)]))


def test_a_slip_node_takes_the_velocity_of_the_water_arriving_from_upstream():
    # Wall nodes 0, 1, 2 along y = 0 (normal +y), fluid nodes 3, 4 above. Node 1 moves
    # along the wall at 1 m/s: in dt = 0.25 s the water reaching it comes from x = 0.75,
    # on the wall facet 0-1, where the P1 velocity is 0.25 * 0.5 + 0.75 * 1 = 0.875. Its
    # own normal velocity (0.2, a wall moving across itself) is kept. The flat cell
    # 0 1 2 (kept in a mesh to close a crack) has no barycentric coordinates: it is
    # never the one used, and node 5, in flat cells only, keeps its own velocity.
    x = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [0.5, 1.0], [1.5, 1.0], [3.0, 0.0]])
    v = np.array([[0.5, 0.0], [1.0, 0.2], [2.0, 0.0], [7.0, 3.0], [9.0, -4.0], [1.0, 0.0]])
    cells = np.array([[0, 1, 3], [1, 4, 3], [1, 2, 4], [0, 1, 2], [1, 2, 5]])
    nodes = np.array([1, 5])
    normals = np.array([[0.0, 1.0], [0.0, 1.0]])
    arriving = upstream_velocity(x, v, cells, nodes, normals, 0.25)
    assert arriving[0] == pytest.approx([0.875, 0.2])
    assert arriving[1].tolist() == [1.0, 0.0]
    # At rest along the wall, the departure point is the node itself.
    v[1] = (0.0, 0.2)
    assert upstream_velocity(x, v, cells, nodes, normals, 0.25)[0] == pytest.approx([0.0, 0.2])
