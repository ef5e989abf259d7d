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


@pytest.mark.parametrize("h", [0.0, -1.0, float("nan")])
def test_bad_spacing_names_the_problem(h):
    with pytest.raises(ValueError, match="spacing h must be positive"):
        geometry.box([0, 0], [1, 1], h)
