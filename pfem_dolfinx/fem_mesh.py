"""The dolfinx mesh of one step, its P1 spaces, and exact maps between particles and dofs.

``create_mesh`` renumbers nodes and cells and distributes them over the ranks. A
particle is found again through ``geometry.input_global_indices`` (which input node a
geometry node came from) and, for P1 on an affine P1 mesh, through the cell-wise
geometry and dof maps, whose local vertex layout is the same. Particle state is
replicated on every rank, so ghost dofs are filled directly and only owned values are
gathered back, each exactly once.
"""

from __future__ import annotations

import time

import dolfinx
import numpy as np
from mpi4py import MPI

from . import compat
from .mesher import AlphaShape
from .particles import ParticleCloud

__all__ = ["FemMesh", "create_fem_mesh"]


class FemMesh:
    """A dolfinx mesh of the fluid simplices, with P1 spaces and particle maps.

    Attributes:
        mesh: the dolfinx mesh.
        V: scalar P1 space (pressure, projection components).
        W: vector P1 space (velocity).
        node_particle: particle of every local geometry node (owned and ghost).
        dof_particle: particle of every local P1 dof (owned first, then ghosts).
        num_owned: number of owned dofs on this rank.
        particles: the particles that are mesh nodes, on every rank (sorted).
    """

    __slots__ = ("mesh", "V", "W", "node_particle", "dof_particle", "num_owned",
                 "particles", "_gather_counts")

    def __init__(self, mesh, V, W, node_particle, dof_particle, num_owned, particles):
        self.mesh = mesh
        self.V = V
        self.W = W
        self.node_particle = node_particle
        self.dof_particle = dof_particle
        self.num_owned = num_owned
        self.particles = particles
        counts = mesh.comm.allgather(num_owned)
        self._gather_counts = np.asarray(counts, dtype=np.int64)
        duplicated = int(self._gather_counts.sum() - particles.size)
        if duplicated > 0 and compat.DOLFINX_VERSION < (0, 6, 0):
            # dolfinx 0.5 on several ranks can cut a vertex where two groups of cells
            # touch only there (a pinch) and give each rank its own copy. The groups are
            # then not joined at that point; gather keeps the lowest rank's value.
            if mesh.comm.rank == 0:
                print(f"warning: dolfinx {dolfinx.__version__} split {duplicated} pinched "
                      "vertex(es) between ranks; results there differ from one rank",
                      flush=True)
        elif duplicated:
            # A vertex owned twice would be a node cut in two: the maps would lie.
            raise RuntimeError(
                f"the distributed mesh owns {self._gather_counts.sum()} nodes for "
                f"{particles.size} particles: shared vertices were not matched")

    @property
    def comm(self):
        return self.mesh.comm

    @property
    def owned_particles(self) -> np.ndarray:
        """Particles whose dof this rank owns."""
        return self.dof_particle[: self.num_owned]

    def cell_particles(self) -> np.ndarray:
        """The particles at the vertices of every local cell (owned, then ghosts), one
        row per cell in the mesh's own cell order (that of its dofmaps)."""
        return self.node_particle[compat.geometry_dofmap(self.mesh)]

    # -- particles -> mesh ---------------------------------------------------------------
    def to_function(self, values: np.ndarray, function) -> None:
        """Set a P1 Function (scalar or vector) from per-particle values, ghosts included."""
        bs = function.function_space.dofmap.index_map_bs
        array = function.x.array.reshape(-1, bs)
        array[:] = np.asarray(values).reshape(values.shape[0], bs)[self.dof_particle]

    def move_geometry(self, x: np.ndarray) -> None:
        """Put the mesh nodes at the particles' positions ``x``, in place.

        For the iterations inside a step: connectivity, spaces and compiled forms stay.
        """
        gdim = x.shape[1]
        self.mesh.geometry.x[:, :gdim] = x[self.node_particle]

    # -- mesh -> particles ---------------------------------------------------------------
    def gather(self, function) -> tuple[np.ndarray, np.ndarray]:
        """Owned dof values of a P1 Function with their particles, from all ranks.

        Returns ``(particles, values)`` on every rank; every mesh particle appears once.
        """
        bs = function.function_space.dofmap.index_map_bs
        owned = function.x.array.reshape(-1, bs)[: self.num_owned]
        comm = self.comm
        counts = self._gather_counts
        ids = np.empty(counts.sum(), dtype=np.int64)
        comm.Allgatherv(np.ascontiguousarray(self.owned_particles, dtype=np.int64), [ids, counts])
        vals = np.empty((counts.sum(), bs), dtype=np.float64)
        comm.Allgatherv(np.ascontiguousarray(owned, dtype=np.float64), [vals, counts * bs])
        if ids.size > self.particles.size:   # split pinch vertices (dolfinx 0.5)
            ids, first = np.unique(ids, return_index=True)
            vals = vals[first]
        return ids, (vals[:, 0] if bs == 1 else vals)

    def from_function(self, function, out: np.ndarray) -> None:
        """Write a P1 Function's values into the per-particle array ``out`` (mesh particles only)."""
        ids, vals = self.gather(function)
        out[ids] = vals


def create_fem_mesh(comm, cloud: ParticleCloud, shape: AlphaShape | None,
                    partition: str = "slab", timings: dict | None = None) -> FemMesh:
    """Build the dolfinx mesh of the fluid simplices this rank holds.

    Each rank passes the cells it holds (today rank 0 holds them all and the others pass
    ``None``); ``create_mesh`` distributes them. Nothing here assumes which rank holds
    which cells.

    Args:
        comm: MPI communicator.
        cloud: the particle cloud, identical on every rank.
        shape: this rank's alpha shape (or None for no cells).
        partition: ``"slab"`` cuts the fluid into slabs of equal particle count along
            its longest side (cheap, and a PFEM mesh is new every step, so a cheap cut
            beats a good one; on dolfinx 0.5 each cell also names the other ranks
            whose cells share a vertex with it, so shared vertices match);
            ``"graph"`` uses dolfinx's graph partitioner.
        timings: if given, seconds spent in ``create_mesh``, ``spaces`` and ``maps`` are
            added to it under those keys.
    """
    if partition not in ("slab", "graph"):
        raise ValueError(f"partition must be 'slab' or 'graph', got {partition!r}")
    clock = _Clock(timings)
    gdim = cloud.gdim
    cells = np.empty((0, gdim + 1), np.int64) if shape is None else shape.cells
    # Input node numbers are global: the position of a particle in the sorted union of
    # every rank's mesh particles. The coordinates are handed in even chunks of that
    # union, so cells from any rank may share nodes with cells from another.
    input_particle = _union_of_mesh_particles(comm, cells, cloud.n)
    if input_particle.size == 0:
        raise ValueError("the fluid mesh is empty: no simplex has a fluid node "
                         "(no fluid particles, or all of them isolated)")
    node_of_particle = np.full(cloud.n, -1, dtype=np.int64)
    node_of_particle[input_particle] = np.arange(input_particle.size)
    local_cells = node_of_particle[cells]
    chunks = np.array_split(input_particle, comm.size)
    destinations = None
    if partition == "slab":
        destinations = _slab_destinations(cloud.x[input_particle], comm.size)
    domain = compat.coordinate_domain(gdim)
    clock.lap("maps")
    mesh = compat.create_mesh(comm, local_cells, cloud.x[chunks[comm.rank]], domain, destinations)
    clock.lap("create_mesh")
    V = compat.functionspace(mesh, 1)
    W = compat.blocked_functionspace(V, (gdim,))
    clock.lap("spaces")

    node_particle = input_particle[np.asarray(mesh.geometry.input_global_indices, dtype=np.int64)]
    index_map = V.dofmap.index_map
    num_dofs = index_map.size_local + index_map.num_ghosts
    dof_node = np.empty(num_dofs, dtype=np.int64)
    dof_node[compat.dofmap_list(V).ravel()] = compat.geometry_dofmap(mesh).ravel()
    dof_particle = node_particle[dof_node]
    fem_mesh = FemMesh(mesh, V, W, node_particle, dof_particle, index_map.size_local, input_particle)
    clock.lap("maps")
    return fem_mesh


def _union_of_mesh_particles(comm, cells: np.ndarray, n: int) -> np.ndarray:
    """Sorted particles that are nodes of any rank's cells (a mask, not a sort: O(n))."""
    used = np.zeros(n, dtype=bool)
    used[cells.ravel()] = True
    if comm.size > 1:
        comm.Allreduce(MPI.IN_PLACE, used.view(np.uint8), op=MPI.LOR)
    return np.flatnonzero(used)


def _slab_destinations(x_nodes: np.ndarray, nparts: int):
    """Rank of each cell from its centroid: slabs of equal node count along the longest side.

    The cuts come from the replicated node coordinates, so every rank finds the same
    ones without talking to the others.
    """
    if nparts == 1:
        return lambda cells: np.zeros(len(cells), dtype=np.int32)
    axis = int(np.argmax(np.ptp(x_nodes, axis=0)))
    coordinate = x_nodes[:, axis]
    cuts = np.quantile(coordinate, np.arange(1, nparts) / nparts)

    def destinations(cells):
        centroid = coordinate[cells].mean(axis=1)
        return np.searchsorted(cuts, centroid).astype(np.int32)

    return destinations


class _Clock:
    """Adds the wall time between laps to a dict, if one was given."""

    __slots__ = ("timings", "last")

    def __init__(self, timings):
        self.timings = timings
        self.last = time.perf_counter()

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        if self.timings is not None:
            self.timings[name] = self.timings.get(name, 0.0) + now - self.last
        self.last = now
