"""The dolfinx mesh of the fluid simplices and the exact particle<->dof maps."""

import dolfinx
import numpy as np
import pytest
import ufl
from mpi4py import MPI

from pfem_dolfinx import Kind, ParticleCloud, alpha_shape, compat, create_fem_mesh, geometry
from pfem_dolfinx.mesher import circumradius_and_measure

from conftest import rank0_shape


def _cloud(gdim):
    if gdim == 2:
        h = 0.05
        fluid = geometry.box([h, h], [0.6, 0.5], h, jitter=0.15, seed=11)
        walls = geometry.tank([1.0, 0.8], h, layers=1)
        drop = ParticleCloud([[0.85, 0.7]], h)
    else:
        h = 0.1
        fluid = geometry.box([h, h, h], [0.6, 0.5, 0.5], h, jitter=0.1, seed=12)
        walls = geometry.tank([0.8, 0.7, 0.7], h)
        drop = ParticleCloud([[0.7, 0.6, 0.65]], h)
    return ParticleCloud.concatenate([fluid, walls, drop])


def _field(x):
    # Linear, so P1 interpolation is exact and the comparison is about the maps alone.
    return 1.0 + 2.0 * x[0] - 3.0 * x[1] + (0.5 * x[2] if len(x) > 2 else 0.0)


@pytest.mark.parametrize("gdim", [2, 3])
def test_scalar_map_is_exact_both_ways(comm, gdim):
    cloud = _cloud(gdim)
    fm = create_fem_mesh(comm, cloud, rank0_shape(comm, cloud))
    u = dolfinx.fem.Function(fm.V)
    u.interpolate(lambda x: _field(x))
    values = np.full(cloud.n, np.nan)
    fm.from_function(u, values)
    expected = _field(cloud.x.T)
    assert np.abs(values[fm.particles] - expected[fm.particles]).max() < 1e-12
    assert np.isnan(np.delete(values, fm.particles)).all()
    w = dolfinx.fem.Function(fm.V)
    fm.to_function(expected, w)
    assert np.abs(w.x.array - u.x.array).max() < 1e-12


@pytest.mark.parametrize("gdim", [2, 3])
def test_vector_map_is_exact_both_ways(comm, gdim):
    cloud = _cloud(gdim)
    fm = create_fem_mesh(comm, cloud, rank0_shape(comm, cloud))
    u = dolfinx.fem.Function(fm.W)
    u.interpolate(lambda x: np.vstack([_field(x) * (k + 1) + x[k] for k in range(gdim)]))
    values = np.full((cloud.n, gdim), np.nan)
    fm.from_function(u, values)
    expected = np.column_stack([_field(cloud.x.T) * (k + 1) + cloud.x[:, k] for k in range(gdim)])
    assert np.abs(values[fm.particles] - expected[fm.particles]).max() < 1e-12
    w = dolfinx.fem.Function(fm.W)
    fm.to_function(expected, w)
    assert np.abs(w.x.array - u.x.array).max() < 1e-12


def test_owned_values_are_gathered_once(comm):
    cloud = _cloud(2)
    fm = create_fem_mesh(comm, cloud, rank0_shape(comm, cloud))
    u = dolfinx.fem.Function(fm.V)
    ids, vals = fm.gather(u)
    assert len(ids) == len(np.unique(ids)) == len(fm.particles)
    assert np.array_equal(np.sort(ids), fm.particles)
    assert comm.allreduce(fm.num_owned) == len(fm.particles)


def test_isolated_particles_are_flagged_not_lost(comm):
    cloud = _cloud(2)
    shape = alpha_shape(cloud)
    fm = create_fem_mesh(comm, cloud, shape if comm.rank == 0 else None)
    assert shape.isolated.tolist() == [cloud.n - 1]
    assert cloud.n - 1 not in set(fm.particles.tolist())
    assert np.array_equal(fm.particles, np.flatnonzero(shape.in_mesh))


def test_geometry_moves_in_place(comm):
    cloud = _cloud(2)
    shape = alpha_shape(cloud)
    fm = create_fem_mesh(comm, cloud, shape if comm.rank == 0 else None)
    one = compat.form(dolfinx.fem.Constant(fm.mesh, 1.0) * ufl.dx(domain=fm.mesh))
    moved = cloud.x * np.array([1.3, 0.8]) + np.array([0.1, -0.2])
    fm.move_geometry(moved)
    area = comm.allreduce(dolfinx.fem.assemble_scalar(one), op=MPI.SUM)
    expected = circumradius_and_measure(moved, shape.cells)[1].sum()
    assert abs(area - expected) < 1e-12 * expected
    u = dolfinx.fem.Function(fm.V)
    u.interpolate(lambda x: x[0])
    values = np.zeros(cloud.n)
    fm.from_function(u, values)
    assert np.abs(values[fm.particles] - moved[fm.particles, 0]).max() < 1e-12


def _dolfinx_boundary(fm, cloud):
    """Boundary facets found by dolfinx on the distributed mesh, as sorted particle tuples."""
    mesh = fm.mesh
    tdim = mesh.topology.dim
    mesh.topology.create_connectivity(tdim - 1, tdim)
    facets = dolfinx.mesh.exterior_facet_indices(mesh.topology)
    mesh.topology.create_connectivity(tdim - 1, 0)
    cell_vertices = mesh.topology.connectivity(tdim, 0)
    vertex_node = np.empty(mesh.topology.index_map(0).size_local + mesh.topology.index_map(0).num_ghosts, np.int64)
    vertex_node[cell_vertices.array] = compat.geometry_dofmap(mesh).ravel()
    f2v = mesh.topology.connectivity(tdim - 1, 0)
    rows = [tuple(sorted(fm.node_particle[vertex_node[f2v.links(f)]].tolist())) for f in facets]
    gathered = mesh.comm.allgather(rows)
    return sorted(r for part in gathered for r in part)


def test_same_boundary_free_surface_and_isolated_on_any_rank_count(comm):
    cloud = _cloud(2)
    shape = comm.bcast(alpha_shape(cloud) if comm.rank == 0 else None, root=0)
    distributed = create_fem_mesh(comm, cloud, shape if comm.rank == 0 else None)
    serial = create_fem_mesh(MPI.COMM_SELF, cloud, shape)
    expected = sorted(tuple(sorted(f)) for f in shape.boundary_facets.tolist())
    on_ranks = _dolfinx_boundary(distributed, cloud)
    alone = _dolfinx_boundary(serial, cloud)
    assert on_ranks == expected == alone
    boundary_fluid = sorted({p for f in on_ranks for p in f if cloud.kind[p] == Kind.FLUID})
    assert boundary_fluid == shape.free_surface.tolist()
    isolated = np.setdiff1d(np.flatnonzero(cloud.kind == Kind.FLUID), distributed.particles)
    assert isolated.tolist() == shape.isolated.tolist()


def test_empty_fluid_is_a_clear_error(comm):
    walls = geometry.tank([1.0, 1.0], 0.1)
    with pytest.raises(ValueError, match="fluid mesh is empty"):
        create_fem_mesh(comm, walls, rank0_shape(comm, walls))


@pytest.mark.parametrize("partition", ["slab", "graph"])
def test_partitions_cover_the_mesh_once(comm, partition):
    cloud = _cloud(2)
    fm = create_fem_mesh(comm, cloud, rank0_shape(comm, cloud), partition=partition)
    cells = fm.mesh.topology.index_map(2)
    assert comm.allreduce(cells.size_local) == comm.bcast(
        len(alpha_shape(cloud).cells) if comm.rank == 0 else None)
    assert comm.allreduce(fm.num_owned) == len(fm.particles)
    if comm.size > 1 and partition == "slab":
        # Slabs along x: every rank's cells lie in its own band.
        x = fm.mesh.geometry.x[compat.geometry_dofmap(fm.mesh)[: cells.size_local], 0].mean(axis=1)
        bands = comm.allgather((x.min(), x.max()))
        assert all(bands[r][1] <= bands[r + 1][0] + 1e-12 for r in range(comm.size - 1))


def test_unknown_partition_is_a_clear_error(comm):
    cloud = _cloud(2)
    with pytest.raises(ValueError, match="partition must be"):
        create_fem_mesh(comm, cloud, rank0_shape(comm, cloud), partition="metis")
