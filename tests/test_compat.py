"""Every function of compat.py works on the dolfinx this machine has."""

import dolfinx
import dolfinx.fem.petsc
import numpy as np
import pytest
import ufl
from mpi4py import MPI

from pfem_dolfinx import compat, create_fem_mesh, geometry

from conftest import rank0_shape


@pytest.mark.parametrize("text, expected", [
    ("0.5.2", (0, 5, 2)), ("0.9.0", (0, 9, 0)), ("0.10.0.post1", (0, 10, 0)),
    ("0.11.0.dev0", (0, 11, 0)), ("1.0", (1, 0, 0)),
])
def test_version_parsing(text, expected):
    assert compat._version_tuple(text) == expected


def test_version_is_one_we_support():
    assert compat.DOLFINX_VERSION >= (0, 5, 0)


@pytest.mark.parametrize("gdim", [2, 3])
def test_coordinate_domain_signature_is_stable(gdim):
    # A second call must give the same UFL signature, or every form compiles twice.
    a, b = compat.coordinate_domain(gdim), compat.coordinate_domain(gdim)
    assert a.ufl_coordinate_element() == b.ufl_coordinate_element()
    # (geometric_dimension is a method up to UFL 2025 and a property after it)
    assert ufl.SpatialCoordinate(a).ufl_shape == (gdim,)


def test_linear_poisson_is_exact_through_compat(comm):
    """create_mesh, spaces, dofmaps, form, lifting and petsc_vec in one small solve."""
    from petsc4py import PETSc

    cloud = geometry.box([0, 0], [1, 1], 0.1, jitter=0.1, seed=9)
    fm = create_fem_mesh(comm, cloud, rank0_shape(comm, cloud))
    V = fm.V
    assert compat.geometry_dofmap(fm.mesh).shape[1] == 3
    assert compat.dofmap_list(V).shape == compat.geometry_dofmap(fm.mesh).shape
    exact = lambda x: 1 + x[0] + 2 * x[1]
    u_bc = dolfinx.fem.Function(V)
    u_bc.interpolate(exact)
    # The jittered lattice's outer ring lies within 0.01 of the square's sides.
    on_sides = lambda x: np.minimum.reduce([x[0], 1 - x[0], x[1], 1 - x[1]]) < 0.05
    dofs = dolfinx.fem.locate_dofs_geometrical(V, on_sides)
    bc = dolfinx.fem.dirichletbc(u_bc, dofs)
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    a = compat.form(ufl.inner(ufl.grad(u), ufl.grad(v)) * ufl.dx)
    L = compat.form(dolfinx.fem.Constant(fm.mesh, 0.0) * v * ufl.dx)
    A = dolfinx.fem.petsc.assemble_matrix(a, bcs=[bc])
    A.assemble()
    b = dolfinx.fem.petsc.assemble_vector(L)
    compat.apply_lifting(b, [a], bcs=[[bc]], alpha=1.0)
    b.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
    dolfinx.fem.petsc.set_bc(b, [bc])
    uh = dolfinx.fem.Function(V)
    ksp = PETSc.KSP().create(comm)
    ksp.setOperators(A)
    ksp.setType("preonly")
    ksp.getPC().setType("lu")
    ksp.solve(b, compat.petsc_vec(uh))
    uh.x.scatter_forward()
    values = np.zeros(cloud.n)
    fm.from_function(uh, values)
    assert np.abs(values[fm.particles] - exact(cloud.x[fm.particles].T)).max() < 1e-10
    for obj in (ksp, A, b):
        obj.destroy()


@pytest.mark.parametrize("slab", [False, True])
def test_create_mesh_keeps_every_cell_and_coordinate(comm, slab):
    """The cells and coordinates come back as given (in input numbering), with the
    graph partitioner, the slab one, and on one rank on 0.9 without any."""
    cloud = geometry.box([0, 0], [1, 1], 0.1, jitter=0.2, seed=3)
    cells = rank0_shape(comm, cloud).cells if comm.rank == 0 else np.empty((0, 3), np.int64)
    chunk = np.array_split(np.arange(cloud.n), comm.size)[comm.rank]
    halves = lambda c: (cloud.x[c, 0].mean(axis=1) > 0.5).astype(np.int32) % comm.size
    destinations = halves if slab else None
    mesh = compat.create_mesh(comm, cells, cloud.x[chunk], compat.coordinate_domain(2),
                              destinations)
    inputs = np.asarray(mesh.geometry.input_global_indices, dtype=np.int64)
    assert np.array_equal(mesh.geometry.x[:, :2], cloud.x[inputs])
    index_map = mesh.topology.index_map(2)
    owned = np.sort(inputs[compat.geometry_dofmap(mesh)[: index_map.size_local]], axis=1)
    gathered = comm.allgather(owned)
    given = comm.bcast(np.sort(cells, axis=1) if comm.rank == 0 else None, root=0)
    as_set = lambda a: {tuple(row) for row in np.vstack(a)}
    assert sum(len(g) for g in gathered) == len(given)
    assert as_set(gathered) == as_set([given])


@pytest.mark.parametrize("gdim", [2, 3])
def test_one_rank_mesh_is_the_mesh_of_create_mesh(monkeypatch, gdim):
    """On one rank (0.10 and newer) the mesh is built from dolfinx's topology and
    geometry constructors. It must be create_mesh's mesh: the same cells in the same
    order, and the same node of the cloud at every dof, so the same matrices (in the
    cloud's own order the pressure matrix had five times the bandwidth). Each rank
    checks it on its own. Below 0.10 both are create_mesh's mesh, and what is checked
    is its maps: the coordinates and the node at every dof are the cloud's."""
    comm = MPI.COMM_SELF
    lower, upper = [0.0] * gdim, [1.0] * gdim
    cloud = geometry.box(lower, upper, 0.1 if gdim == 2 else 0.25, jitter=0.2, seed=5)
    cells = rank0_shape(comm, cloud).cells
    made = {}
    for path in ("parts", "create_mesh"):
        if path == "create_mesh":
            monkeypatch.setitem(compat._MESH_PARTS, "usable", False)
        mesh = compat.create_mesh(comm, cells, cloud.x, compat.coordinate_domain(gdim))
        if path == "parts" and compat.DOLFINX_VERSION >= (0, 10, 0):
            assert compat._MESH_PARTS["usable"] is True
        inputs = np.asarray(mesh.geometry.input_global_indices, dtype=np.int64)
        assert np.array_equal(mesh.geometry.x[:, :gdim], cloud.x[inputs])
        dofs = compat.dofmap_list(compat.functionspace(mesh, 1))
        node_of_dof = np.empty(dofs.max() + 1, dtype=np.int64)
        node_of_dof[dofs.ravel()] = inputs[compat.geometry_dofmap(mesh)].ravel()
        made[path] = inputs[compat.geometry_dofmap(mesh)], node_of_dof
    for parts, made_by_create_mesh in zip(made["parts"], made["create_mesh"]):
        assert np.array_equal(parts, made_by_create_mesh)


@pytest.mark.skipif(compat.DOLFINX_VERSION < (0, 10, 0), reason="made from parts on 0.10+")
def test_one_rank_mesh_falls_back_to_create_mesh_where_the_bindings_differ(monkeypatch):
    def other_binding(*args):
        raise TypeError("create_topology(): incompatible function arguments")

    monkeypatch.setattr(dolfinx.cpp.mesh, "create_topology", other_binding)
    monkeypatch.delitem(compat._MESH_PARTS, "usable", raising=False)
    cloud = geometry.box([0, 0], [1, 1], 0.1, jitter=0.2, seed=5)
    cells = rank0_shape(MPI.COMM_SELF, cloud).cells
    mesh = compat.create_mesh(MPI.COMM_SELF, cells, cloud.x, compat.coordinate_domain(2))
    assert compat._MESH_PARTS["usable"] is False
    inputs = np.asarray(mesh.geometry.input_global_indices, dtype=np.int64)
    made = np.sort(inputs[compat.geometry_dofmap(mesh)], axis=1)
    assert {tuple(c) for c in made} == {tuple(c) for c in np.sort(cells, axis=1)}


@pytest.mark.parametrize("gdim", [2, 3])
def test_abstract_spaces_with_further_vector_sizes(gdim):
    domain, scalar, vector, pair = compat.abstract_spaces(gdim, 2 * gdim)
    assert ufl.TestFunction(scalar).ufl_shape == ()
    assert ufl.TestFunction(vector).ufl_shape == (gdim,)
    assert ufl.TestFunction(pair).ufl_shape == (2 * gdim,)


def test_a_compiled_form_bound_to_a_mesh_assembles_what_dolfinx_assembles(comm):
    """CompiledForm.bind (0.9 and 0.11: names found once; 0.5: the ufcx form; 0.10: create_form) against
    a form of dolfinx's own on the same spaces, with two coefficients (a mix-up of
    their names would change the vector) and a constant."""
    cloud = geometry.box([0, 0], [1, 1], 0.1, jitter=0.1, seed=3)
    fm = create_fem_mesh(comm, cloud, rank0_shape(comm, cloud))
    domain, Vs, Ws = compat.abstract_spaces(2)
    f_abstract, g_abstract = compat.coefficient(Vs, 0), compat.coefficient(Vs, 1)
    c_abstract = ufl.Constant(domain)
    w = ufl.TestFunction(Ws)
    integrand = lambda f, g, c, w: (c * f * ufl.div(w) + g * w[0]) * ufl.dx
    compiled = compat.CompiledForm(comm, integrand(f_abstract, g_abstract, c_abstract, w))
    W = compat.functionspace(fm.mesh, 1, (2,))
    f, g = dolfinx.fem.Function(fm.V), dolfinx.fem.Function(fm.V)
    f.interpolate(lambda x: 1 + x[0] ** 2 + x[1])
    g.interpolate(lambda x: 3 - x[1] ** 3)
    c = dolfinx.fem.Constant(fm.mesh, 2.5)
    bound = compiled.bind(fm.mesh, [W], {f_abstract: f, g_abstract: g}, {c_abstract: c})
    own = compat.form(integrand(f, g, c, ufl.TestFunction(W)))
    vectors = [dolfinx.fem.petsc.assemble_vector(form) for form in (bound, own)]
    assert vectors[0].norm() > 0
    assert np.allclose(vectors[0].array, vectors[1].array, rtol=1e-13, atol=1e-15)
    for vec in vectors:
        vec.destroy()


@pytest.mark.parametrize("shape", [(2,), (4,)])
def test_a_blocked_space_is_the_scalar_one_blocked(comm, shape):
    # Made from V's dofmap on 0.5: the same node at every block index, and Functions
    # and forms on it as on a space of its own.
    cloud = geometry.box([0, 0], [1, 1], 0.1, jitter=0.1, seed=5)
    fm = create_fem_mesh(comm, cloud, rank0_shape(comm, cloud))
    blocked = compat.blocked_functionspace(fm.V, shape)
    own = compat.functionspace(fm.mesh, 1, shape)
    assert np.array_equal(compat.dofmap_list(blocked), compat.dofmap_list(fm.V))
    assert blocked.dofmap.bs == shape[0]
    for space in (blocked, own):
        u = dolfinx.fem.Function(space)
        u.interpolate(lambda x: np.vstack([x[0] + 2 * x[1]] + [x[1]] * (shape[0] - 1)))
        # div of the first two components: 1 + 1 over the unit square's mesh measure
        value = comm.allreduce(dolfinx.fem.assemble_scalar(compat.form(
            (u[0].dx(0) + u[1].dx(1)) * ufl.dx)), op=MPI.SUM)
        area = comm.allreduce(dolfinx.fem.assemble_scalar(compat.form(
            dolfinx.fem.Constant(fm.mesh, 1.0) * ufl.dx(domain=fm.mesh))), op=MPI.SUM)
        assert value == pytest.approx(2 * area, rel=1e-12)


def test_spaces_made_twice_are_alike(comm):
    # The elements are made once and shared (compat's cache): the spaces of two calls
    # must still number their dofs alike and have the shape asked for.
    cloud = geometry.box([0, 0], [1, 1], 0.1, jitter=0.1, seed=4)
    fm = create_fem_mesh(comm, cloud, rank0_shape(comm, cloud))
    for shape in (None, (2,), (4,)):
        a, b = (compat.functionspace(fm.mesh, 1, shape) for _ in range(2))
        assert np.array_equal(compat.dofmap_list(a), compat.dofmap_list(b))
        assert np.array_equal(compat.dofmap_list(a), compat.dofmap_list(fm.V))
        width = 1 if shape is None else shape[0]
        index_map = fm.V.dofmap.index_map
        assert dolfinx.fem.Function(a).x.array.size == width * (index_map.size_local
                                                                + index_map.num_ghosts)
