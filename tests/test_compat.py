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
    assert a.geometric_dimension() == gdim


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


@pytest.mark.parametrize("gdim", [2, 3])
def test_abstract_spaces_with_further_vector_sizes(gdim):
    domain, scalar, vector, pair = compat.abstract_spaces(gdim, 2 * gdim)
    assert ufl.TestFunction(scalar).ufl_shape == ()
    assert ufl.TestFunction(vector).ufl_shape == (gdim,)
    assert ufl.TestFunction(pair).ufl_shape == (2 * gdim,)
