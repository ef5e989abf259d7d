# # A water column and flying droplets: the PFEM remeshing cycle
#
# This demo shows the part of the Particle Finite Element Method (PFEM) that every step
# begins with (Oñate et al. 2008, Sections 2.1, 4 and 5): from a cloud of particles to a
# finite element mesh of the fluid, its free surface, and the particles that have left
# the fluid.
#
# ## The method
#
# Every node is a material particle with a spacing $h_i$. Each step:
#
# 1. The whole cloud $C^n$ is triangulated (Delaunay).
# 2. The alpha shape keeps a simplex $e$ when its circumradius is small against the
#    spacing of its nodes,
#    $$ R_e < \alpha \, \bar h_e, \qquad \bar h_e = \tfrac{1}{d+1}\sum_{i \in e} h_i, $$
#    with $\alpha$ between 1.3 and 1.5. Flat simplices and simplices made only of the
#    nodes of one wall are dropped too.
# 3. The boundary is made of the facets that belong to one kept simplex; the free
#    surface is the part not lying on a wall. There the pressure is atmospheric.
# 4. Fluid particles in no kept simplex are *isolated*: they fly ballistically under
#    gravity, $\ddot{x} = g$, until the alpha shape takes them back.
# 5. A dolfinx mesh is made of the kept simplices and distributed over the MPI ranks;
#    particles and P1 dofs map to each other exactly.
#
# The fluid solver is not part of this demo: the column is held still and only the
# isolated droplets move, so what you see is the remeshing alone. Drops thrown at the
# column fly, land on it and rejoin the fluid: the fluid area grows by their share.
#
# Run it with `mpirun -n 2 python3 demos/water_column.py`; it writes
# `output/water_column/` with `water_column.pvd` (open it in ParaView: part 0 is the
# mesh, part 1 the particles) and PNG pictures of the first, middle and last mesh
# (`alpha_shape_<step>.png`).

# +
import argparse
import time
from pathlib import Path

import dolfinx
import numpy as np
import ufl
from mpi4py import MPI

from pfem_dolfinx import Kind, ParticleCloud, RemeshSettings, alpha_shape, compat
from pfem_dolfinx import create_fem_mesh, geometry
from pfem_dolfinx.interrupt import abort_on_uncaught_exception
from pfem_dolfinx.cli import alpha, folder, positive, positive_int
from pfem_dolfinx.io import ParaViewSeries, plot_alpha_shape

# -

# ## The cloud
#
# A column of water a wide and 2a high stands in the left corner of a tank 4a long,
# with two layers of wall particles. A few droplets are thrown towards it from the right.


# +
def make_cloud(a: float, h: float) -> ParticleCloud:
    column = geometry.box([h, h], [a, 2 * a], h, jitter=0.05, seed=0)
    walls = geometry.tank([4 * a, 3 * a], h, layers=2, body=0)
    rng = np.random.default_rng(1)
    drops = np.column_stack([rng.uniform(1.6 * a, 2.6 * a, 6), rng.uniform(2.2 * a, 2.8 * a, 6)])
    droplets = ParticleCloud(drops, h, v=np.tile([-1.0, 0.5], (6, 1)))
    return ParticleCloud.concatenate([column, walls, droplets])


# -

# ## One remeshing step
#
# Rank 0 triangulates the replicated cloud and the other ranks pass no cells;
# `create_fem_mesh` partitions the cells over the ranks. The fluid area is assembled
# on the distributed mesh, $|\Omega_h| = \int_{\Omega_h} 1\,\mathrm{d}x$.


# +
def remesh(comm, cloud, settings):
    shape = alpha_shape(cloud, settings) if comm.rank == 0 else None
    fem = create_fem_mesh(comm, cloud, shape)
    one = compat.form(dolfinx.fem.Constant(fem.mesh, 1.0) * ufl.dx(domain=fem.mesh))
    area = comm.allreduce(dolfinx.fem.assemble_scalar(one), op=MPI.SUM)
    isolated = comm.bcast(None if shape is None else shape.isolated, root=0)
    return shape, fem, area, isolated


def fly(cloud, isolated, dt, g=9.81):
    """Ballistic motion of the isolated particles (explicit in v, then x)."""
    cloud.v[isolated, 1] -= g * dt
    cloud.x[isolated] += dt * cloud.v[isolated]


# -

# ## The loop


# +
def main(argv=None):
    # The file starts with the demo's text as comments, so it has no __doc__.
    parser = argparse.ArgumentParser(
        description="The PFEM remeshing cycle alone: a water column and flying droplets")
    parser.add_argument("--a", type=positive, default=0.146, help="column width [m]")
    parser.add_argument("--h", type=positive, default=0.146 / 38, help="particle spacing [m]")
    parser.add_argument("--alpha", type=alpha, default=1.4)
    parser.add_argument("--steps", type=positive_int, default=60)
    parser.add_argument("--dt", type=positive, default=5e-3)
    parser.add_argument("--out", type=folder, default=Path("output/water_column"))
    parser.add_argument("--ci", action="store_true", help="coarse and short, for CI")
    args = parser.parse_args(argv)
    if args.ci:
        args.h, args.steps = args.a / 12, 8

    comm = MPI.COMM_WORLD
    settings = RemeshSettings(alpha=args.alpha)
    cloud = make_cloud(args.a, args.h)
    series = ParaViewSeries(args.out, "water_column", comm)
    if comm.rank == 0:
        print(f"dolfinx {dolfinx.__version__}, {comm.size} rank(s), {cloud}")
    first_area = None
    for step in range(args.steps + 1):
        t = step * args.dt
        start = time.perf_counter()
        shape, fem, area, isolated = remesh(comm, cloud, settings)
        elapsed = comm.allreduce(time.perf_counter() - start, op=MPI.MAX)
        first_area = first_area or area
        flags = None
        if comm.rank == 0:
            flags = {"free_surface": np.isin(np.arange(cloud.n), shape.free_surface),
                     "isolated": np.isin(np.arange(cloud.n), shape.isolated)}
            if step in (0, args.steps // 2, args.steps):
                plot_alpha_shape(args.out / f"alpha_shape_{step:04d}.png", cloud, shape,
                                 f"t = {t:.3f} s: {len(shape.cells)} cells, "
                                 f"{len(shape.free_surface)} free-surface nodes, "
                                 f"{len(shape.isolated)} isolated")
            print(f"step {step:4d}  t={t:.3f}  particles={cloud.n}  mesh nodes="
                  f"{len(fem.particles)}  isolated={len(isolated)}  area={area:.6f} m^2 "
                  f"({100 * (area / first_area - 1):+.2f} %)  remesh {1e3 * elapsed:.1f} ms",
                  flush=True)
        series.write(t, cloud, None if shape is None else shape.cells, flags)
        fly(cloud, isolated, args.dt)
    if comm.rank == 0:
        print(f"wrote {series.pvd_path} and PNG snapshots in {args.out}")
    return cloud


if __name__ == "__main__":
    abort_on_uncaught_exception()   # an error on one rank ends them all, not a hang
    main()
# -
