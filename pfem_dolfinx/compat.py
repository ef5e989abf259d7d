"""Every difference between the dolfinx versions pfem-dolfinx runs on, and nothing else.

Debian 12 ships dolfinx 0.5.2, Debian 13 0.9.0 and Debian unstable 0.11.0 (all three
tested); most users run 0.10 or newer.
The rest of the package calls these functions and never tests a version itself, so a
new dolfinx release means reading and changing this one file.
"""

from __future__ import annotations

import functools

import numpy as np
import dolfinx
import dolfinx.fem
import dolfinx.jit
import dolfinx.mesh
import ufl

__all__ = [
    "DOLFINX_VERSION",
    "coordinate_domain",
    "create_mesh",
    "functionspace",
    "cellwise_functionspace",
    "cellwise_dofs",
    "geometry_dofmap",
    "dofmap_list",
    "petsc_vec",
    "form",
    "apply_lifting",
    "abstract_cellwise_space",
    "coefficient",
]


def _version_tuple(text: str) -> tuple[int, int, int]:
    parts = []
    for piece in text.split(".")[:3]:
        digits = "".join(ch for ch in piece if ch.isdigit())
        parts.append(int(digits) if digits else 0)
    return tuple(parts + [0] * (3 - len(parts)))


DOLFINX_VERSION: tuple[int, int, int] = _version_tuple(dolfinx.__version__)

_SIMPLEX_NAME = {2: "triangle", 3: "tetrahedron"}


def coordinate_domain(gdim: int) -> ufl.Mesh:
    """The UFL domain of an affine simplex mesh in ``gdim`` dimensions.

    On 0.5 the coordinate element must carry ``variant="equispaced"`` from the start:
    otherwise the first form compilation adds it, the UFL signature changes and every
    form is compiled twice.
    """
    cell = _SIMPLEX_NAME[gdim]
    if DOLFINX_VERSION < (0, 6, 0):
        return ufl.Mesh(ufl.VectorElement("Lagrange", cell, 1, variant="equispaced"))
    import basix.ufl

    return ufl.Mesh(basix.ufl.element("Lagrange", cell, 1, shape=(gdim,)))


def _none_ghost_partitioner():
    """The default graph partitioner without ghost cells (cell integrals need none)."""
    cpp_mesh = dolfinx.cpp.mesh
    none = dolfinx.mesh.GhostMode.none
    if DOLFINX_VERSION >= (0, 10, 0):
        try:
            # 0.11 also wants the most cells a facet joins: 2 in a simplex mesh.
            return cpp_mesh.create_cell_partitioner(none, 2)
        except TypeError:
            pass
    try:
        return cpp_mesh.create_cell_partitioner(none)
    except TypeError:
        return cpp_mesh.create_cell_partitioner()


def _destination_partitioner(destinations, width: int):
    """A create_mesh partitioner that sends cell i of this rank to ``destinations(cells)[i]``.

    ``destinations`` gets this rank's cells as a ``(num_cells, width)`` int64 array of
    global node indices and returns one int32 rank per cell (no ghost cells).
    """
    AdjacencyList = dolfinx.cpp.graph.AdjacencyList_int32

    def as_adjacency(cells_2d):
        return AdjacencyList(np.ascontiguousarray(destinations(cells_2d), dtype=np.int32))

    if DOLFINX_VERSION < (0, 6, 0):
        def partitioner(comm, nparts, tdim, cells, ghost_mode):
            cells_2d = np.asarray(cells.array).reshape(-1, width)
            owner = np.ascontiguousarray(destinations(cells_2d), dtype=np.int32)
            if nparts == 1:
                return AdjacencyList(owner)
            return _with_vertex_neighbour_ranks(cells_2d, owner, nparts)
    else:
        def partitioner(comm, nparts, cell_types, cells):
            return as_adjacency(np.asarray(cells[0]).reshape(-1, width))
    return partitioner


def _with_vertex_neighbour_ranks(cells: np.ndarray, owner: np.ndarray, nparts: int):
    """Each cell's owner followed by every other rank owning a cell that shares a vertex.

    dolfinx 0.5 finds the vertices two ranks share through these extra destinations
    (without them it duplicates every shared vertex; with ghost cells by facet it still
    duplicates a vertex where cells of two ranks touch only there). With
    ``GhostMode.none`` no ghost cells are kept. The vertex-to-rank map is built from
    this rank's cells, which hold every cell as long as rank 0 triangulates alone.
    """
    AdjacencyList = dolfinx.cpp.graph.AdjacencyList_int32
    touch = np.zeros((int(cells.max(initial=-1)) + 1, nparts), dtype=bool)
    touch[cells.ravel(), np.repeat(owner, cells.shape[1])] = True
    others = touch[cells].any(axis=1)
    others[np.arange(len(cells)), owner] = False
    counts = 1 + others.sum(axis=1)
    offsets = np.zeros(len(cells) + 1, dtype=np.int32)
    np.cumsum(counts, out=offsets[1:])
    data = np.empty(offsets[-1], dtype=np.int32)
    data[offsets[:-1]] = owner
    cell, rank = np.nonzero(others)
    first = np.searchsorted(cell, cell)          # where each cell's extras start
    data[offsets[cell] + 1 + np.arange(cell.size) - first] = rank
    return AdjacencyList(data, offsets)


def create_mesh(comm, cells: np.ndarray, x: np.ndarray, domain: ufl.Mesh, destinations=None):
    """``dolfinx.mesh.create_mesh`` with cells, coordinates and domain in one order.

    Args:
        comm: MPI communicator of the mesh.
        cells: ``(num_cells, num_vertices)`` int64 array of this rank's cells, indices
            into the global input numbering of the nodes.
        x: ``(num_nodes, gdim)`` float64 coordinates this rank contributes.
        domain: the UFL domain from :func:`coordinate_domain`.
        destinations: optional ``f(cells) -> ranks`` choosing the rank of every cell of
            this rank; None uses dolfinx's graph partitioner. On one rank neither is
            called: every cell stays on it, and from 0.10 on the mesh is made from its
            topology and geometry (:func:`_one_rank_mesh`).
    """
    cells = np.ascontiguousarray(cells, dtype=np.int64)
    x = np.ascontiguousarray(x, dtype=np.float64)
    if comm.size == 1 and DOLFINX_VERSION >= (0, 10, 0):
        mesh = _one_rank_mesh(comm, cells, x, domain)
        if mesh is not None:
            return mesh
    if comm.size == 1 and DOLFINX_VERSION >= (0, 9, 0):
        # No partitioner on one rank: 0.9 then skips distributing the cells, which
        # with one took half of create_mesh (0.9.0, 3k particles: 7 ms instead of
        # 11-13). 0.5 needs one, and takes the slab's as fast as none; 0.6-0.8 are
        # left as they were (not measured).
        partitioner = None
    elif destinations is None:
        partitioner = _none_ghost_partitioner()
    else:
        partitioner = _destination_partitioner(destinations, cells.shape[1])
    if DOLFINX_VERSION < (0, 6, 0):
        # As an adjacency list: 0.5 tries the array first and fails, formatting both
        # arrays into its TypeError (about 1 ms a step at 3k particles).
        cells = dolfinx.cpp.graph.AdjacencyList_int64(cells)
        # With the graph partitioner, 0.5 on several ranks can give a vertex where cells
        # of two ranks touch only there (a pinch) to both; FemMesh warns and keeps one
        # value. The slab partitioner names those ranks and avoids it.
        return dolfinx.mesh.create_mesh(comm, cells, x, domain,
                                        ghost_mode=dolfinx.mesh.GhostMode.none,
                                        partitioner=partitioner)
    if DOLFINX_VERSION < (0, 10, 0):
        return dolfinx.mesh.create_mesh(comm, cells, x, domain, partitioner=partitioner)
    return dolfinx.mesh.create_mesh(comm, cells, domain, x, partitioner=partitioner)


# Whether dolfinx's topology and geometry bindings take the arguments _one_rank_mesh
# gives them: found at the first call (0.11 has been measured; 0.10 is not in Debian).
_MESH_PARTS: dict = {}


def _one_rank_mesh(comm, cells: np.ndarray, x: np.ndarray, domain: ufl.Mesh):
    """The mesh of one rank from dolfinx's topology and geometry constructors (0.10+).

    On one rank ``create_mesh`` also takes every exterior vertex as a possible
    process-boundary vertex and works out who owns it: there is nothing to find, and
    on 0.11.0 it is a third of the call (3.2k nodes: 9.9 ms against 6.3 here, with
    the cells in the same order). On 0.9.0 this way is no faster: its dual-graph
    binding alone takes 2.7 ms. Returns None where the bindings differ from the ones
    known, and the caller then uses ``create_mesh``.
    """
    if _MESH_PARTS.get("usable") is False:
        return None
    cpp_mesh = dolfinx.cpp.mesh
    try:
        cell_type, cmap = _coordinate_map(_SIMPLEX_NAME[cells.shape[1] - 1])
        original = _locality_order(comm, cell_type, cells)
        cells = cells[original]
        flat = cells.ravel()
        # Lists: these bindings take sequences of ints and read a numpy array entry
        # by entry (3.8 ms against 2.8 for the topology of 7k cells).
        topology = cpp_mesh.create_topology(comm, [cell_type], [flat.tolist()],
                                            [original.tolist()], [[]], [], 0)   # 0 threads
        nodes = np.unique(flat)
        geometry = cpp_mesh.create_geometry(topology, [cmap], nodes, flat,
                                            x[nodes].ravel(), x.shape[1])
        mesh = cpp_mesh.Mesh_float64(comm, topology, geometry)
    except (TypeError, AttributeError):
        _MESH_PARTS["usable"] = False
        return None
    _MESH_PARTS["usable"] = True
    return dolfinx.mesh.Mesh(mesh, domain)


def _locality_order(comm, cell_type, cells: np.ndarray) -> np.ndarray:
    """The order ``create_mesh`` gives the cells: Gibbs-Poole-Stockmeyer on their dual
    graph. The dofs are numbered along the cells; in the cloud's own order the
    pressure matrix has five times the bandwidth and its AMG takes a third longer."""
    dual = dolfinx.cpp.mesh.build_dual_graph(comm, [cell_type], [cells.ravel()], 2)
    # One rank: the graph's global cell indices are the local ones.
    local = dolfinx.cpp.graph.AdjacencyList_int32(np.asarray(dual.array, dtype=np.int32),
                                                  np.asarray(dual.offsets, dtype=np.int32))
    position = np.asarray(dolfinx.cpp.graph.reorder_gps(local), dtype=np.int64)
    original = np.empty_like(position)
    original[position] = np.arange(position.size)
    return original


@functools.lru_cache(maxsize=None)
def _coordinate_map(cell: str):
    """The cell type and the C++ affine coordinate element (float64) of ``cell``."""
    cell_type = dolfinx.mesh.to_type(cell)
    return cell_type, dolfinx.fem.coordinate_element(cell_type, 1)._cpp_object


# Compiled elements of dolfinx < 0.6, by UFL element: there, every FunctionSpace runs
# the form compiler's cache lookup (about 0.7 ms), and a PFEM run makes three spaces a
# step. A cache of compiled code, like ffcx's own on disk, not state of a simulation.
_COMPILED_ELEMENTS: dict = {}


def _functionspace_05(mesh, element):
    compiled = _COMPILED_ELEMENTS.get(element)
    if compiled is None:
        (ufcx_element, ufcx_dofmap), module, _ = dolfinx.jit.ffcx_jit(mesh.comm, element)
        compiled = _COMPILED_ELEMENTS[element] = (ufcx_element, ufcx_dofmap, module)
    ufcx_element, ufcx_dofmap, module = compiled
    ffi, cpp = module.ffi, dolfinx.cpp.fem
    cpp_element = cpp.FiniteElement(ffi.cast("uintptr_t", ffi.addressof(ufcx_element)))
    dofmap = cpp.create_dofmap(mesh.comm, ffi.cast("uintptr_t", ffi.addressof(ufcx_dofmap)),
                               mesh.topology, cpp_element)
    try:
        cpp_space = cpp.FunctionSpace(mesh, cpp_element, dofmap)
    except TypeError:
        cpp_space = cpp.FunctionSpace(mesh._mesh, cpp_element, dofmap)
    return dolfinx.fem.FunctionSpace(mesh, element, cpp_space)


def blocked_functionspace(V, shape: tuple[int]):
    """The Lagrange space of ``V``'s degree with value ``shape`` on ``V``'s mesh, its
    dofmap that of ``V`` blocked: the same node at the same block index by
    construction.

    On 0.5 the dofmap is made from ``V``'s (0.1 ms against 0.5-0.9 ms for a space of
    its own, two spaces a step); elsewhere the space is made as :func:`functionspace`
    makes it, whose numbering is that of ``V`` too (tested).
    """
    mesh = V.mesh
    if DOLFINX_VERSION >= (0, 6, 0):
        return functionspace(mesh, 1, shape)
    element = ufl.VectorElement("Lagrange", mesh.ufl_cell(), 1, dim=shape[0])
    layout = _BLOCKED_LAYOUTS.get(element)
    if layout is None:   # the element's dof layout, independent of the mesh
        layout = _BLOCKED_LAYOUTS[element] = _functionspace_05(mesh, element).dofmap._cpp_object.dof_layout
    ufcx_element, _, module = _COMPILED_ELEMENTS[element]
    ffi, cpp = module.ffi, dolfinx.cpp.fem
    cpp_element = cpp.FiniteElement(ffi.cast("uintptr_t", ffi.addressof(ufcx_element)))
    scalar = V.dofmap._cpp_object
    dofmap = cpp.DofMap(layout, scalar.index_map, shape[0], scalar.list(), shape[0])
    cpp_space = cpp.FunctionSpace(getattr(mesh, "_mesh", mesh), cpp_element, dofmap)
    return dolfinx.fem.FunctionSpace(mesh, element, cpp_space)


# The dof layouts of the blocked elements of dolfinx < 0.6, by UFL element: element
# data, like the compiled elements above.
_BLOCKED_LAYOUTS: dict = {}


def functionspace(mesh, degree: int = 1, shape: tuple[int, ...] | None = None):
    """A Lagrange space of ``degree``, scalar or with value ``shape``."""
    if DOLFINX_VERSION < (0, 6, 0):
        cell = mesh.ufl_cell()
        element = (ufl.FiniteElement("Lagrange", cell, degree) if shape is None else
                   ufl.VectorElement("Lagrange", cell, degree, dim=shape[0]))
        return _functionspace_05(mesh, element)
    if DOLFINX_VERSION < (0, 7, 0):
        if shape is None:
            return dolfinx.fem.FunctionSpace(mesh, ("Lagrange", degree))
        return dolfinx.fem.VectorFunctionSpace(mesh, ("Lagrange", degree), dim=shape[0])
    return dolfinx.fem.functionspace(
        mesh, _lagrange_element(_SIMPLEX_NAME[mesh.topology.dim], degree,
                                None if shape is None else tuple(shape)))


@functools.lru_cache(maxsize=None)
def _lagrange_element(cell: str, degree: int, shape):
    """The basix element of a Lagrange space, made once: from a tuple, ``functionspace``
    makes it anew every call (0.6 of the 1.0 ms of a vector P1 space on 0.9, four
    spaces a step). Elements are independent of the mesh: a cache of them, like ffcx's
    of compiled code, is not state of a simulation."""
    import basix.ufl

    return basix.ufl.element("Lagrange", cell, degree, shape=shape)


@functools.lru_cache(maxsize=None)
def _cellwise_element(cell: str):
    """The element of one value per cell (DG0), the same object for forms and meshes."""
    if DOLFINX_VERSION < (0, 6, 0):
        return ufl.FiniteElement("DG", cell, 0)
    import basix.ufl

    return basix.ufl.element("DG", cell, 0)


def cellwise_functionspace(mesh):
    """The space of one value per cell (DG0) on ``mesh``, for cell-wise coefficients.

    Built from the element :func:`abstract_cellwise_space` uses, so a coefficient of a
    compiled form and the Function bound to it agree on 0.5 as on 0.9.
    """
    element = _cellwise_element(_SIMPLEX_NAME[mesh.topology.dim])
    if DOLFINX_VERSION < (0, 6, 0):
        return _functionspace_05(mesh, element)
    if DOLFINX_VERSION < (0, 7, 0):
        return dolfinx.fem.FunctionSpace(mesh, element)
    return dolfinx.fem.functionspace(mesh, element)


def cellwise_dofs(Q) -> np.ndarray:
    """The dof of every local cell (owned, then ghosts) of a DG0 space, as a 1-D array."""
    return _as_2d(Q.dofmap.list, 1).ravel()


def _as_2d(adjacency, width: int) -> np.ndarray:
    if isinstance(adjacency, np.ndarray):
        return adjacency.reshape(-1, width)
    return adjacency.array.reshape(-1, width)


def geometry_dofmap(mesh) -> np.ndarray:
    """Cell-to-geometry-node map as a ``(num_cells, num_nodes_per_cell)`` array."""
    geometry = mesh.geometry
    width = mesh.topology.dim + 1
    # One dofmap per cell type in 0.11 (``dofmap`` deprecated there; 0.10 not tested).
    if hasattr(geometry, "dofmaps") and (DOLFINX_VERSION >= (0, 10, 0)
                                         or not hasattr(geometry, "dofmap")):
        dofmaps = geometry.dofmaps
        return _as_2d(dofmaps(0) if callable(dofmaps) else dofmaps[0], width)
    return _as_2d(geometry.dofmap, width)


def dofmap_list(V) -> np.ndarray:
    """Cell-to-dof map (block indices) of a space as a 2-D array."""
    width = V.mesh.topology.dim + 1
    return _as_2d(V.dofmap.list, width)


def petsc_vec(function):
    """The PETSc vector that shares memory with a Function's array."""
    if hasattr(function.x, "petsc_vec"):
        return function.x.petsc_vec
    return function.vector


def form(ufl_form, jit_options: dict | None = None):
    """Compile a UFL form into a dolfinx form (``jit_params`` up to 0.5)."""
    jit_options = jit_options or {}
    if DOLFINX_VERSION < (0, 6, 0):
        return dolfinx.fem.form(ufl_form, jit_params=jit_options)
    return dolfinx.fem.form(ufl_form, jit_options=jit_options)


def apply_lifting(b, a, bcs, x0=None, alpha: float = 1.0) -> None:
    """``dolfinx.fem.petsc.apply_lifting``; its ``scale=`` became ``alpha=``."""
    import dolfinx.fem.petsc as fem_petsc

    x0 = x0 or []
    if DOLFINX_VERSION < (0, 8, 0):
        fem_petsc.apply_lifting(b, a, bcs=bcs, x0=x0, scale=alpha)
    else:
        fem_petsc.apply_lifting(b, a, bcs=bcs, x0=x0, alpha=alpha)


# -- forms compiled once, bound to every new mesh --------------------------------------
def abstract_spaces(gdim: int, *vector_sizes: int):
    """UFL domain and P1 scalar and vector spaces not tied to any mesh.

    Forms written on these compile once; :class:`CompiledForm` binds them to the dolfinx
    mesh of each step.

    Args:
        gdim: the dimension.
        vector_sizes: sizes of further P1 vector spaces to return (default: none).

    Returns:
        ``(domain, scalar, vector, *further)``: the vector space has ``gdim`` components.
    """
    domain = coordinate_domain(gdim)
    cell = _SIMPLEX_NAME[gdim]
    if DOLFINX_VERSION < (0, 6, 0):
        scalar = ufl.FiniteElement("Lagrange", cell, 1)
        vectors = [ufl.VectorElement("Lagrange", cell, 1, dim=n) for n in (gdim, *vector_sizes)]
    else:
        import basix.ufl

        scalar = basix.ufl.element("Lagrange", cell, 1)
        vectors = [basix.ufl.element("Lagrange", cell, 1, shape=(n,)) for n in (gdim, *vector_sizes)]
    return (domain, ufl.FunctionSpace(domain, scalar),
            *(ufl.FunctionSpace(domain, v) for v in vectors))


def coefficient(space, number: int):
    """A coefficient of a form on :func:`abstract_spaces`, ``number`` 0-9 unique in it.

    ffcx 0.5 names a C struct of the form after ``str(coefficient)``, which UFL writes
    ``w_{12}`` from a coefficient count of 10 on: not a C identifier, and the form
    fails to compile. Counts grow with every Function a process makes, so it hit only
    forms first compiled late in a process (a fresh cache, the test suite's 3-D case).
    An explicit single-digit count keeps the name ``w_1``; newer UFL writes ``w_12``.
    """
    if DOLFINX_VERSION < (0, 6, 0):
        if not 0 <= number <= 9:
            raise ValueError(f"coefficient number must be 0-9 on dolfinx 0.5, got {number}")
        return ufl.Coefficient(space, count=number)
    return ufl.Coefficient(space)


def abstract_cellwise_space(domain: ufl.Mesh):
    """The DG0 space (one value per cell) on ``domain``, from :func:`abstract_spaces`.

    Coefficients on it are cell-wise material properties; on each mesh they are bound
    to Functions of :func:`cellwise_functionspace`. It takes the domain rather than
    making one: a form may only live on one UFL domain object.
    """
    return ufl.FunctionSpace(domain, _cellwise_element(_cellname(domain.ufl_cell())))


def _cellname(cell) -> str:
    """A UFL cell's name: ``cellname`` is a method up to UFL 2025, a property after."""
    name = cell.cellname
    return name() if callable(name) else name


class CompiledForm:
    """A UFL form on :func:`abstract_spaces`, compiled once, bound cheaply to each mesh.

    From 0.9 this is dolfinx's ``compile_form`` + ``create_form``. On 0.5, where those do
    not exist, the compiled ufcx form is kept and the C++ Form is built from it
    directly, which skips the UFL signature that ``fem.form`` recomputes every call.
    """

    __slots__ = ("ufl_form", "_compiled", "_ufcx", "_module", "_code", "_coefficients",
                 "_constants", "_formcls", "_names")

    def __init__(self, comm, ufl_form, jit_options: dict | None = None):
        self.ufl_form = ufl_form
        jit_options = jit_options or {}
        self._coefficients = list(ufl_form.coefficients())
        self._constants = list(ufl_form.constants())
        self._names = None
        if DOLFINX_VERSION >= (0, 8, 0):
            self._compiled = dolfinx.fem.compile_form(comm, ufl_form, jit_options=jit_options)
            if (0, 9, 0) <= DOLFINX_VERSION < (0, 10, 0) or DOLFINX_VERSION >= (0, 11, 0):
                # create_form finds these names by traversing the UFL form on every call
                # (0.2-0.4 ms a form, seven forms a step): once is enough. 0.10 is not
                # tested and keeps create_form.
                self._names = self._cpp_names(ufl_form)
            return
        from dolfinx.fem.forms import FormMetaClass

        self._compiled = None
        params = {"scalar_type": "double"}
        self._ufcx, self._module, self._code = dolfinx.jit.ffcx_jit(
            comm, ufl_form, form_compiler_params=params, jit_params=jit_options)
        original = ufl_form.coefficients()
        self._coefficients = [original[self._ufcx.original_coefficient_position[i]]
                              for i in range(self._ufcx.num_coefficients)]
        self._formcls = type("Form", (FormMetaClass, dolfinx.cpp.fem.Form_float64), {})

    def _cpp_names(self, ufl_form):
        """The names the C++ form knows each coefficient and constant by, as dolfinx's
        ``create_form`` finds them: 0.9 numbers the coefficients by their place in the
        UFL form, 0.11 by the compiled form's (which drops those the form does not use)."""
        import ufl.algorithms

        ufl_coefficients = ufl.algorithms.extract_coefficients(ufl_form)
        ufl_constants = ufl.algorithms.analysis.extract_constants(ufl_form)
        constant_names = {c: f"c{ufl_constants.index(c)}" for c in self._constants}
        if DOLFINX_VERSION < (0, 10, 0):
            return ({c: f"w{ufl_coefficients.index(c)}" for c in self._coefficients},
                    constant_names)
        ufcx = self._compiled.ufcx_form
        positions = ufcx.original_coefficient_positions
        return ({ufl_coefficients[positions[i]]: f"w{i}" for i in range(ufcx.num_coefficients)},
                constant_names)

    def bind(self, mesh, spaces: list, coefficients: dict, constants: dict):
        """The dolfinx Form of this form on ``mesh``.

        Args:
            mesh: the dolfinx mesh.
            spaces: the dolfinx spaces of the arguments (test first), one per argument.
            coefficients: abstract ``ufl.Coefficient`` -> dolfinx Function on ``mesh``.
            constants: abstract ``ufl.Constant`` -> dolfinx Constant on ``mesh``.
        """
        if self._names is not None:
            return self._bind_09(mesh, spaces, coefficients, constants)
        if self._compiled is not None:
            # create_form takes only what the form uses.
            used = {c: coefficients[c] for c in self._coefficients}
            used_constants = {c: constants[c] for c in self._constants}
            return dolfinx.fem.create_form(self._compiled, spaces, mesh, {}, used, used_constants)
        cpp = dolfinx.cpp.fem
        subdomains = {cpp.IntegralType.cell: None, cpp.IntegralType.exterior_facet: None,
                      cpp.IntegralType.interior_facet: None, cpp.IntegralType.vertex: None}
        return self._formcls(
            self._ufcx, [V._cpp_object for V in spaces],
            [coefficients[c]._cpp_object for c in self._coefficients],
            [constants[c]._cpp_object for c in self._constants],
            subdomains, mesh.ufl_domain().ufl_cargo(), self._module.ffi, self._code)

    def _bind_09(self, mesh, spaces, coefficients, constants):
        """dolfinx's ``create_form`` (0.9, 0.11) for a cell integral over all cells, with
        the coefficient and constant names found once."""
        import dolfinx.fem.forms

        compiled = self._compiled
        coefficient_names, constant_names = self._names
        ffi = compiled.module.ffi
        pointer, entity_maps = ffi.cast("uintptr_t", ffi.addressof(compiled.ufcx_form)), {}
        if DOLFINX_VERSION >= (0, 10, 0):   # 0.11: the pointer as an int, the maps a list
            pointer, entity_maps = int(pointer), []
        form = dolfinx.fem.forms.form_cpp_creator(compiled.dtype)(
            pointer,
            [V._cpp_object for V in spaces],
            {name: coefficients[c]._cpp_object for c, name in coefficient_names.items()},
            {name: constants[c]._cpp_object for c, name in constant_names.items()},
            {}, entity_maps, mesh._cpp_object)
        return dolfinx.fem.Form(form, compiled.ufcx_form, compiled.code)
