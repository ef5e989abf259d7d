import warnings

import numpy as np
import pytest
import scipy.spatial
from mpi4py import MPI

from pfem_dolfinx import Kind, alpha_shape, geometry
from pfem_dolfinx.mesher import circumradius_and_measure


def _min_distance(x):
    d, _ = scipy.spatial.cKDTree(x).query(x, k=2)
    return d[:, 1].min()


def test_box_fits_its_corners_exactly():
    cloud = geometry.box([0, 0], [1.0, 0.5], 0.1)
    assert cloud.n == 11 * 6
    assert np.allclose(cloud.x.min(axis=0), [0, 0]) and np.allclose(cloud.x.max(axis=0), [1, 0.5])
    assert cloud.kind[0] == Kind.FLUID
    cube = geometry.box([0, 0, 0], [1, 1, 1], 0.25, kind=Kind.RIGID, body=3)
    assert cube.n == 125 and (cube.body == 3).all()


def test_polygon_fills_without_near_coincident_particles():
    h = 0.05
    triangle = np.array([[0, 0], [1, 0], [0, 1]])
    cloud = geometry.polygon(triangle, h)
    assert _min_distance(cloud.x) > 0.45 * h
    area = circumradius_and_measure(cloud.x, alpha_shape(cloud).cells)[1].sum()
    assert abs(area - 0.5) < 3.5 * h


@pytest.mark.parametrize("vertices, message", [
    # A bow tie was filled even-odd, as two triangles joined at a point.
    ([[0, 0], [1, 1], [1, 0], [0, 1]], "crosses itself: edges 0 and 2 meet"),
    ([[0, 0], [2, 0], [2, 2], [1, 0], [0, 2]], "crosses itself: edges 0 and 2 meet"),
    # Both were accepted: a repeated vertex and a flat line of particles.
    ([[0, 0], [1, 0], [1, 0], [0, 1]], "points 1 and 2 coincide"),
    ([[0, 0], [1, 0], [2, 0]], "encloses no area"),
    ([[0, 0], [1, 0], [1, float("nan")]], "polygon point 2 is not finite"),
    ([[0, 0], [1, 0]], "at least 3 vertices|at least 3 points"),
])
def test_bad_polygon_names_the_problem(vertices, message):
    with pytest.raises(ValueError, match=message):
        geometry.polygon(vertices, 0.1)


def test_a_polygon_walked_either_way_gives_the_same_particles():
    outline = np.array([[0, 0], [2, 0], [2, 1], [1, 1], [1, 2], [0, 2]], dtype=float)
    forward = geometry.polygon(outline, 0.1).x
    backward = geometry.polygon(outline[::-1], 0.1).x
    assert len(forward) == len(backward)
    distance, _ = scipy.spatial.cKDTree(backward).query(forward)
    assert distance.max() < 1e-12


def test_wall_layers_lie_outside():
    h = 0.1
    walls = geometry.wall([[0, 1], [0, 0], [1, 0]], h, layers=3, body=2)
    assert (walls.kind == Kind.WALL).all() and (walls.body == 2).all()
    assert walls.x[:, 0].min() == pytest.approx(-0.2) and walls.x[:, 1].min() == pytest.approx(-0.2)
    assert _min_distance(walls.x) > 0.6 * h


def test_tank_3d_is_open_at_the_top():
    walls = geometry.tank([1.0, 0.5, 0.5], 0.1)
    assert walls.gdim == 3
    assert walls.x[:, 2].max() == pytest.approx(0.5)
    inside = (walls.x > 0.05).all(axis=1) & (walls.x[:, :2] < [0.95, 0.45]).all(axis=1)
    assert not inside.any()


def _unit(v):
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


def _normal_at(cloud, point):
    index = np.flatnonzero(np.isclose(cloud.x, point).all(axis=1))
    assert index.size == 1, point
    return cloud.normal[index[0]], bool(cloud.slip[index[0]])


@pytest.mark.parametrize("slip", [False, True])
def test_tank_normals_point_inward_and_corners_are_averaged(slip):
    h = 0.1
    tank = geometry.tank([1.0, 0.6], h, layers=2, slip=slip)
    assert np.allclose(np.linalg.norm(tank.normal, axis=1), 1.0)
    centre = np.array([0.5, 0.3])
    assert (((centre - tank.x) * tank.normal).sum(axis=1) > 0).all()      # inward
    for point, normal, flat in [([0, 0.3], [1, 0], True), ([-h, 0.3], [1, 0], True),
                                ([0.5, 0], [0, 1], True), ([0.5, -h], [0, 1], True),
                                ([1.0, 0.6], [-1, 0], True), ([0, 0], [1, 1], False),
                                ([1, 0], [-1, 1], False)]:
        n, s = _normal_at(tank, point)
        assert np.allclose(n, _unit(normal)), point
        assert s == (slip and flat), point
    assert tank.slip.sum() == (tank.n - 4 if slip else 0)    # 2 corners x 2 layers


def test_wall_normals_lie_on_the_left_of_travel_in_every_layer():
    h = 0.1
    walls = geometry.wall([[0, 0], [1, 0], [1, 0.5]], h, layers=2, slip=True)
    n, s = _normal_at(walls, [0.5, 0])
    assert np.allclose(n, [0, 1]) and s
    n, s = _normal_at(walls, [0.5, -h])
    assert np.allclose(n, [0, 1]) and s
    n, s = _normal_at(walls, [1, 0.3])
    assert np.allclose(n, [-1, 0]) and s
    n, s = _normal_at(walls, [1, 0])
    assert np.allclose(n, _unit([-1, 1])) and not s
    straight = geometry.wall([[0, 0], [0.5, 0], [1, 0]], h, slip=True)   # no corner
    assert np.allclose(straight.normal, [0, 1]) and straight.slip.all()


@pytest.mark.parametrize("size, layers, message", [
    ([-1.0, 0.5], 1, "tank size must be finite and positive"),
    ([1.0, 0.5, 0.0], 1, "tank size must be finite and positive"),
    ([1.0, float("nan")], 1, "tank size must be finite and positive"),
    ([1.0], 1, "tank size must be"),
    ([1.0, 0.5], 0, "whole number of layers >= 1"),
    ([1.0, 0.5, 0.5], 1.5, "whole number of layers >= 1"),
])
def test_bad_tank_names_the_problem(size, layers, message):
    # Before, a negative length made a tank turned inside out (41 particles, normals
    # pointing out), and 0 layers an empty 3-D tank.
    with pytest.raises(ValueError, match=message):
        geometry.tank(size, 0.05, layers=layers)


@pytest.mark.parametrize("points, message", [
    ([[0, 0], [0, 0], [1, 0]], "wall points 0 and 1 coincide"),
    ([[0, 0], [1, 0], [0.5, 0]], "turns back on itself at point 1"),
    ([[0, 0], [1, float("nan")]], "wall point 1 is not finite"),
    ([[0, 0]], "at least 2 points"),
])
def test_bad_wall_names_the_problem(points, message):
    with pytest.raises(ValueError, match=message):
        geometry.wall(points, 0.1)


@pytest.mark.parametrize("kind", [Kind.FLUID, 0, 7, "wall", None, True, np.True_])
def test_a_wall_of_fluid_or_of_no_kind_is_refused(kind):
    # wall(kind=Kind.FLUID) made fluid particles with wall normals: they moved with the
    # water from the first step, and nothing said so.
    with pytest.raises(ValueError, match="a wall's kind must be one of Kind.WALL"):
        geometry.wall([[0, 0], [1, 0]], 0.1, kind=kind)
    assert (geometry.wall([[0, 0], [1, 0]], 0.1, kind=Kind.RIGID).kind == Kind.RIGID).all()


def test_tank_3d_normals_faces_edges_and_corners():
    h = 0.1
    tank = geometry.tank([0.5, 0.4, 0.3], h, layers=2, slip=True)
    assert np.allclose(np.linalg.norm(tank.normal, axis=1), 1.0)
    for point, normal, flat in [([0, 0.2, 0.1], [1, 0, 0], True), ([0.5, 0.2, 0.3], [-1, 0, 0], True),
                                ([0.2, 0.4, 0.1], [0, -1, 0], True), ([0.2, 0.2, 0], [0, 0, 1], True),
                                ([0.2, 0.2, -h], [0, 0, 1], True), ([0, 0, 0.1], [1, 1, 0], False),
                                ([0.2, 0, 0], [0, 1, 1], False), ([0.5, 0.4, 0], [-1, -1, 1], False),
                                ([-h, -h, -h], [1, 1, 1], False), ([0, 0, 0.3], [1, 1, 0], False)]:
        n, s = _normal_at(tank, point)
        assert np.allclose(n, _unit(normal)), point
        assert s == flat, point
    plain = geometry.tank([0.5, 0.4, 0.3], h, layers=2)
    assert np.array_equal(plain.x, tank.x) and np.array_equal(plain.normal, tank.normal)
    assert not plain.slip.any()


def test_gmsh_nodes_become_particles():
    def disc(model):
        model.occ.addDisk(0, 0, 0, 1, 1)
        model.occ.synchronize()

    h = 0.1
    cloud = geometry.from_gmsh(disc, h, dim=2, comm=MPI.COMM_WORLD)
    assert cloud.gdim == 2
    assert np.linalg.norm(cloud.x, axis=1).max() == pytest.approx(1.0, abs=1e-9)
    area = circumradius_and_measure(cloud.x, alpha_shape(cloud).cells)[1].sum()
    assert abs(area - np.pi) < 2 * np.pi * h
    assert MPI.COMM_WORLD.allgather(cloud.n) == [cloud.n] * MPI.COMM_WORLD.size


def test_a_2d_cloud_from_gmsh_refuses_a_geometry_out_of_the_plane():
    # A 2-D mesh of a sphere is its surface: with z dropped it was a disc of points,
    # some of them doubled, without a word (a helper's audit).
    def sphere(model):
        model.occ.addSphere(0, 0, 0, 0.2)
        model.occ.synchronize()

    with pytest.raises(ValueError, match=r"plane z = 0.*use dim=3"):
        geometry.from_gmsh(sphere, 0.1, dim=2, comm=MPI.COMM_WORLD)
    with pytest.raises(ValueError, match="dim must be 2 or 3"):
        geometry.from_gmsh(sphere, 0.1, dim=1)


def test_a_3d_cloud_from_gmsh_refuses_a_geometry_without_a_volume():
    # A rectangle meshed as a volume gave 59 coplanar nodes, taken as water that fell
    # with a 12 % volume drift (a helper's audit).
    def rectangle(model):
        model.occ.addRectangle(0, 0, 0, 0.3, 0.2)
        model.occ.synchronize()

    with pytest.raises(ValueError, match=r"dim=3.*no volume to mesh"):
        geometry.from_gmsh(rectangle, 0.04, dim=3, comm=MPI.COMM_WORLD)


def test_gmsh_nodes_are_first_order_at_size_h_whatever_the_session_set():
    # Second-order nodes (set in build) or a size factor left in an open session gave
    # a cloud at h / 2 labelled h: 1,852 or 1,584 nodes instead of 306, and water at
    # rest moved at 0.11 sqrt(g H) (a helper's audit). The session keeps its options.
    import gmsh

    h = 0.05

    def box(model):
        model.occ.addBox(0, 0, 0, 0.3, 0.2, 0.2)
        model.occ.synchronize()

    def second_order_box(model):
        box(model)
        gmsh.option.setNumber("Mesh.ElementOrder", 2)

    plain = geometry.gmsh_nodes(box, h, 3)
    assert len(geometry.gmsh_nodes(second_order_box, h, 3)) == len(plain)
    gmsh.initialize()
    try:
        gmsh.model.add("a user's model")
        gmsh.option.setNumber("Mesh.MeshSizeFactor", 0.5)
        models = gmsh.model.list()
        assert len(geometry.gmsh_nodes(box, h, 3)) == len(plain)
        assert gmsh.option.getNumber("Mesh.MeshSizeFactor") == 0.5
        assert gmsh.model.list() == models
    finally:
        gmsh.finalize()


@pytest.mark.parametrize("h", [0.0, -1.0, float("nan")])
def test_bad_spacing_names_the_problem(h):
    with pytest.raises(ValueError, match="spacing h must be positive"):
        geometry.box([0, 0], [1, 1], h)


# -- closed walls (obstacles) ---------------------------------------------------------------
_BLOCK = [[0.4, 0.1], [0.4, 0.3], [0.6, 0.3], [0.6, 0.1]]     # clockwise: fluid outside


@pytest.mark.parametrize("layers", [1, 2, 3])
def test_closed_wall_is_an_obstacle_with_outward_normals(layers):
    h = 0.02
    block = geometry.wall(_BLOCK, h, layers=layers, closed=True, slip=True)
    # Each layer is the block moved k h inwards: 8 h shorter round than the one before.
    assert block.n == sum(int(round((0.8 - 8 * k * h) / h)) for k in range(layers))
    spacing, _ = scipy.spatial.cKDTree(block.x).query(block.x, k=2)
    assert spacing[:, 1].min() > 0.99 * h
    assert np.allclose(np.linalg.norm(block.normal, axis=1), 1.0)
    outward = np.einsum("ij,ij->i", block.x - [0.5, 0.2], block.normal)
    assert (outward > 0).all()
    inside = (block.x > [0.4 - 1e-12, 0.1 - 1e-12]).all(axis=1) & (block.x < [0.6 + 1e-12, 0.3 + 1e-12]).all(axis=1)
    assert inside.all()                                   # the layers lie inside
    corners = np.isclose(np.abs(block.normal).min(axis=1), np.sqrt(0.5))
    assert corners.sum() == 4 * layers
    assert not block.slip[corners].any() and block.slip[~corners].all()


@pytest.mark.parametrize("points, layers, message", [
    (_BLOCK + [_BLOCK[0]], 1, "each vertex once"),
    (_BLOCK[:2], 1, "at least 3 points"),
    ([[0.4, 0.1], [0.4, 0.14], [0.6, 0.14], [0.6, 0.1]], 3, "too thin"),
    ([[0.4, 0.1], [0.6, 0.3], [0.6, 0.1], [0.4, 0.3]], 1, "crosses itself: edges 0 and 2"),
])
def test_bad_closed_walls_name_the_problem(points, layers, message):
    with pytest.raises(ValueError, match=message):
        geometry.wall(points, 0.02, layers=layers, closed=True)


# -- bad sizes, spacings, jitters and layers ------------------------------------------------
@pytest.mark.parametrize("build, message", [
    # Before: OverflowError "cannot convert float infinity to integer".
    (lambda: geometry.box([0, 0], [np.inf, 1], 0.1),
     r"box corners must be finite, got lower \[0.0, 0.0\] and upper \[inf, 1.0\]"),
    (lambda: geometry.box([0, np.nan], [1, 1], 0.1), "box corners must be finite"),
    (lambda: geometry.box([1, 0], [0, 1], 0.1), "box needs lower < upper"),
    # Before: OverflowError "high - low range exceeds valid bounds", and 0.6 was taken.
    (lambda: geometry.box([0, 0], [1, 1], 0.1, jitter=np.nan),
     r"box jitter must be a number in \[0, 0.5\) .*got nan"),
    (lambda: geometry.box([0, 0], [1, 1], 0.1, jitter=-0.1), r"box jitter .*got -0.1"),
    (lambda: geometry.box([0, 0], [1, 1], 0.1, jitter=0.5), r"box jitter .*got 0.5"),
    (lambda: geometry.box([0, 0], [1, 1], 0.1, jitter="0.1"), r"box jitter .*got '0.1'"),
    # Before: numpy's "expected non-negative integer" or a TypeError, naming no argument.
    (lambda: geometry.box([0, 0], [1, 1], 0.1, jitter=0.1, seed=-1),
     r"box: seed must be an integer >= 0 .*got -1"),
    (lambda: geometry.box([0, 0], [1, 1], 0.1, jitter=0.1, seed=1.5), r"box: seed .*got 1.5"),
    (lambda: geometry.box([0, 0], [1, 1], 0.1, jitter=0.1, seed="7"), r"box: seed .*got '7'"),
    (lambda: geometry.box([0, 0], [1, 1], "0.1"),
     r"spacing h must be a positive number, got '0.1' \(str\)"),
    (lambda: geometry.box([0, 0], [1, 1], None), r"spacing h must be a positive number, got None"),
    (lambda: geometry.tank([1, 1], 0.1, layers=np.nan), "tank needs a whole number of layers >= 1, got nan"),
    (lambda: geometry.tank([1, 1], 0.1, layers=True), "tank needs a whole number of layers >= 1, got True"),
    # Before: 1.5 layers were cut to 1.
    (lambda: geometry.wall([[0, 0], [1, 0]], 0.1, layers=1.5), "wall needs a whole number of layers >= 1, got 1.5"),
    (lambda: geometry.wall([[0, 0], [1, 0]], 0.1, layers=0), "wall needs a whole number of layers >= 1, got 0"),
])
def test_bad_shapes_name_the_argument_and_its_value(build, message):
    with pytest.raises(ValueError, match=message):
        build()


@pytest.mark.parametrize("build, message", [
    # 1e14 lattice points: before, numpy tried to allocate 728 TiB.
    (lambda: geometry.box([0, 0], [1e3, 1e3], 1e-4), r"box at h = 0.0001 would make "
     r"100,000,020,000,001 particles, more than the 2,147,483,647 that Qhull and Triangle"),
    (lambda: geometry.box([0, 0], [1e300, 1], 1e-300), "box at h = 1e-300 would make over 1e308"),
    (lambda: geometry.polygon([[0, 0], [1e3, 0], [0, 1e3]], 1e-4), "polygon at h = 0.0001 would make"),
    (lambda: geometry.wall([[0, 0], [1e6, 0]], 1e-6), "wall at h = 1e-06 would make 1,000,000,000,001"),
    (lambda: geometry.tank([1.0, 1.0], 0.1, layers=10**12), "tank at h = 0.1 would make 31,000,000,000,000"),
    # The shells of a 3-D tank's layers are counted, not the lattices of their boxes.
    (lambda: geometry.tank([1e2, 1e2, 1e2], 1e-4), r"tank at h = 0.0001 would make 5,000,002,000,001 particles"),
])
def test_a_shape_of_too_many_particles_is_refused_before_it_is_made(build, message):
    with pytest.raises(ValueError, match=message):
        build()


def _tank_cut_from_its_box_lattice(size, h, layers):
    """The 3-D tank as the lattice of each layer's box with its inside and lid left out:
    the reference for geometry.tank, which makes the shells alone."""
    points, normals = [], []
    for k in range(layers):
        lower, upper = -k * h * np.ones(3), np.asarray(size) + k * h * np.array([1, 1, 0])
        counts = [max(int(round(s)), 1) + 1 for s in (upper - lower) / h]
        axes = [np.linspace(lo, hi, n) for lo, hi, n in zip(lower, upper, counts)]
        box = np.column_stack([g.ravel() for g in np.meshgrid(*axes, indexing="ij")])
        at_upper = np.isclose(box, upper)
        at_upper[:, 2] = False
        inward = np.isclose(box, lower).astype(float) - at_upper
        on_wall = inward.any(axis=1)
        points.append(box[on_wall])
        normals.append(inward[on_wall])
    x, first = np.unique(np.vstack(points), axis=0, return_index=True)
    normal = np.vstack(normals)[first]
    return x, normal / np.linalg.norm(normal, axis=1)[:, None]


@pytest.mark.parametrize("size, h, layers", [((0.3, 0.06, 0.25), 0.02, 2), ((1.0, 0.5, 0.7), 0.033, 3),
                                             ((0.05, 0.05, 0.05), 0.04, 2), ((0.4, 0.01, 0.3), 0.02, 1)])
def test_a_3d_tank_is_its_box_lattice_on_the_floor_and_sides(size, h, layers):
    tank = geometry.tank(size, h, layers=layers, slip=True)
    x, normal = _tank_cut_from_its_box_lattice(size, h, layers)
    assert np.array_equal(tank.x, x)
    assert np.array_equal(tank.normal, normal)
    # slip on the faces, not on the edges and corners
    assert np.array_equal(tank.slip, (np.abs(normal) > 1 - 1e-12).any(axis=1))


def test_a_3d_tank_needs_the_memory_of_its_walls_not_of_its_box(monkeypatch):
    # 12,601 wall particles, cut before from a lattice of 132,651 points (15 MB).
    monkeypatch.setattr(geometry, "_memory_bytes", lambda: 5 * 10**6)
    assert geometry.tank([1.0, 1.0, 1.0], 0.02).n == 12_601


def test_a_shape_larger_than_the_memory_is_refused(monkeypatch):
    # Below the int32 limit but beyond the memory (the system killed a 2-D tank of
    # 3e8 wall particles): the machine's memory set small here, so the test does not
    # depend on it.
    monkeypatch.setattr(geometry, "_memory_bytes", lambda: 5 * 10**5)
    with pytest.raises(ValueError, match=r"box at h = 0.01 would make 10,201 particles, whose "
                                         r"arrays alone take 0.000918 GB, more than this machine.s 0.0005 GB"):
        geometry.box([0, 0], [1, 1], 0.01)
    assert geometry.box([0, 0], [1, 1], 0.1).n == 121


def _arc(h, closed, step=1):
    """A circle of radius 0.3 m walked with the water outside (closed, clockwise), or
    the lower half of it walked with the water inside (a bowl), vertices step h apart."""
    R = 0.3
    if closed:
        count = int(round(2 * np.pi * R / (step * h)))
        angle = np.linspace(0.0, -2 * np.pi, count, endpoint=False)
    else:
        angle = np.linspace(np.pi, 2 * np.pi, int(round(np.pi * R / (step * h))) + 1)
    return R * np.column_stack([np.cos(angle), np.sin(angle)])


@pytest.mark.parametrize("closed", [False, True])
def test_a_slip_curve_slips_at_its_bends_and_a_sawtooth_says_it_does_not(closed):
    # A bowl of vertices h apart turns by 2.3 degrees at every vertex. Before bends
    # slipped, wall(arc, slip=True) was a no-slip wall but for its two open ends,
    # without a word; now every particle slips, along the averaged normal.
    h = 0.012
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        bowl = geometry.wall(_arc(h, closed), h, layers=2, slip=True, closed=closed)
        geometry.wall(_arc(h, closed), h, layers=2, closed=closed)     # no slip asked
        geometry.tank([1.0, 0.5], 0.1, layers=2, slip=True)
    assert bowl.slip.all()
    # With slip_bend = 0 every turn is a corner: the old wall, and its warning.
    with pytest.warns(geometry.CornerSlipWarning, match=r"\d+ of its \d+ particles are corners"):
        strict = geometry.wall(_arc(h, closed), h, layers=2, slip=True, closed=closed, slip_bend=0)
    assert strict.slip.sum() == (0 if closed else 4)
    # A sawtooth turns by 90 degrees at every vertex: corners, whatever slip_bend.
    teeth = np.array([[k * h, h * (k % 2)] for k in range(12)], dtype=float)
    with pytest.warns(geometry.CornerSlipWarning, match="slip_bend = 30 degrees"):
        saw = geometry.wall(teeth, h, slip=True)
    assert saw.slip.sum() == 2


def test_a_tank_corner_never_slips_and_a_bend_up_to_slip_bend_does():
    h = 0.1
    for turn, slips in ((10.0, True), (30.0, True), (31.0, False), (89.0, False)):
        a = np.radians(turn)
        line = np.array([[-1.0, 0.0], [0.0, 0.0], [np.cos(a), np.sin(a)]])
        cloud = geometry.wall(line, h, slip=True)
        vertex = np.flatnonzero(np.all(np.isclose(cloud.x, 0.0), axis=1))
        assert cloud.slip[vertex].all() == slips, turn
        # The averaged normal either way.
        assert cloud.normal[vertex][0] == pytest.approx([-np.sin(a / 2), np.cos(a / 2)])
    assert geometry.SLIP_BEND == 30.0
    corners = geometry.tank([1.0, 0.5], h, slip=True)
    assert (~corners.slip).sum() == 2


@pytest.mark.parametrize("slip_bend", [-1.0, 31.0, float("nan"), "steep", "20", True, None])
def test_a_slip_bend_out_of_range_is_refused(slip_bend):
    with pytest.raises(ValueError, match="slip_bend must be"):
        geometry.wall([[0.0, 0.0], [1.0, 0.0]], 0.1, slip=True, slip_bend=slip_bend)


@pytest.mark.parametrize("make", [lambda v: geometry.wall(v, 0.05), lambda v: geometry.polygon(v, 0.05)],
                         ids=["wall", "polygon"])
def test_2d_only_shapes_say_so_for_3d_points(make):
    square = [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]]
    with pytest.raises(ValueError, match=r"is 2-D only.*got 3-D points"):
        make(square)
