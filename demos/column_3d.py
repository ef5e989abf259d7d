# # A water column collapsing in 3-D: the same PFEM on tetrahedra
#
# The dam break of `dam_break.py` in three dimensions: a column of water
# $a \times w \times 2a$ stands in the corner of a narrow tank $4a$ long and $w$ wide and
# is let go at $t = 0$; it collapses under gravity $g = (0, 0, -9.81)$ m/s$^2$ and a
# surge runs along the floor to the far wall, climbs it and falls back. Here
# $a = w = 0.1$ m, so the column is $0.1 \times 0.1 \times 0.2$ m in a tank
# $0.4 \times 0.1 \times 0.3$ m.
#
# Nothing in the method depends on the dimension (Oñate et al. 2008, Sections 2-5):
# the cloud is tetrahedralised (Delaunay, Qhull), the alpha shape keeps the
# tetrahedra whose circumsphere is smaller than $\alpha h$, the Lagrangian
# incompressible Navier-Stokes equations are solved on them with P1 velocity and
# pressure, FIC-stabilised, by the fractional step of Section 3.4, and the particles
# move. Walls are two layers of fixed particles (no slip; the side walls at $y = 0$
# and $y = w$ are close, so they slow the surge against the 2-D case), the free
# surface has $p = 0$.
#
# What to look at: the total fluid volume (mesh plus flying particles) should stay at
# its initial value, and the kinetic energy rises as the column falls, peaks when the
# surge runs along the floor and is dissipated at the far wall. 3-D is expensive: a
# particle spacing $h = 0.02$ m gives 200 fluid and 1988 wall particles; each
# step tetrahedralises all of them. So coarse a column moves its volume by 4-7 %
# when cells are remade (its alpha shape gains or drops up to 2 % of the volume in
# one step, and the volume recovery takes it back over the next ones); at
# `--h 0.01` (1,800 fluid particles, 580 steps, about 4 minutes on 2 ranks) the
# largest drift is 0.57 %.
#
# Run it: `mpirun -n 2 .venv/bin/python demos/column_3d.py` (to $t = 0.4$ s, when the
# surge has hit the far wall and fallen back: about 200 steps, one to three minutes).
# `--h` is at most 0.025 m (three particles across the tank). It writes to
# `output/column_3d/`: `column_3d.pvd` for ParaView (part 0 the tetrahedral mesh,
# part 1 the particles), PNG snapshots of the particles every 40 steps
# (`column_3d_<step>.png`), `column_3d_diagnostics.csv` and `diagnostics.png`, the
# volume drift, the energies and the surge front against time.

# +
import argparse
import time
from pathlib import Path

import numpy as np
from mpi4py import MPI

from pfem_dolfinx import Kind, ParticleCloud, RemeshSettings, geometry, io
from pfem_dolfinx.cli import file_path, folder, positive
from pfem_dolfinx.fluid import FluidSettings
from pfem_dolfinx.interrupt import abort_on_uncaught_exception, closing_output
from pfem_dolfinx.simulation import Simulation, TimeSettings

G = 9.81
# -

# ## The cloud
#
# The column is a lattice of spacing $h$ one spacing away from the walls (as in the
# 2-D dam break), so its width across the tank is $w - 2h$ in particles; the tank is
# open at the top. Two things differ from 2-D, both about degenerate tetrahedra:
#
# * eight corners of a lattice cube lie on one sphere, and Qhull's Delaunay fills
#   such ties with flat tetrahedra. The mesher breaks the ties with a tiny lift that
#   depends only on each point's position, so the exact
#   $5 \times 4 \times 10$ lattice is split into thick tetrahedra, the same ones on
#   every run, and has its free surface on the top and the open side only, as a
#   jittered one. Once the lattice has moved it makes slivers (below), and the
#   mesher warns that the cloud is degenerate;
# * tetrahedra smaller than $10^{-3} h^3$ are dropped as flat (`min_measure`, whose
#   default is $10^{-3}$ in 3-D and $10^{-6}$ for triangles). Slivers, tetrahedra with
#   four nearly coplanar nodes, are the rule in 3-D Delaunay meshes; they carry no
#   volume, and the smallest motion turns a thick-looking one inside out, which fails
#   the step. A flat one that the water encloses is kept all the same
#   (`RemeshSettings.close_cracks`): left out, it would be a crack inside the water
#   across which the pressure pushes. The solver gives it only G and the mass, and
#   lets it turn over.


# +
def make_cloud(h: float, a: float = 0.1, width: float = 0.1, length: float = 4.0,
               height: float = 3.0) -> ParticleCloud:
    column = geometry.box([h, h, h], [a, width - h, 2 * a], h)
    walls = geometry.tank([length * a, width, height * a], h, layers=2, body=0)
    return ParticleCloud.concatenate([column, walls])


# -

# ## What we measure
#
# Besides the volume and the energies that every run records, the surge front: the
# largest $x$ of the fluid particles within $a/2$ of the floor.


# +
def front(a: float):
    def extract(sim):
        c = sim.cloud
        low = (c.kind == Kind.FLUID) & (c.x[:, 2] < 0.5 * a)
        return {"front": float(c.x[low, 0].max(initial=0.0))}
    return extract


def plot_diagnostics(path, sim: Simulation) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.array([r["t"] for r in sim.history])
    column = lambda key: np.array([r[key] for r in sim.history])
    drift = 100 * column("volume_drift")
    fig, (top, middle, bottom) = plt.subplots(3, 1, figsize=(6, 7.5), dpi=110, sharex=True)
    top.plot(t, drift, label="mesh + flying + escaped particles")
    top.plot(t, 100 * (column("volume") / sim.volume0 - 1), "--", lw=0.8, label="mesh only")
    top.set_ylabel("volume drift [%]")
    top.legend(fontsize=8)
    middle.plot(t, column("kinetic"), label="kinetic")
    middle.plot(t, column("potential") - column("potential")[0], label="potential - initial")
    middle.set_ylabel("energy [J]")
    middle.legend(fontsize=8)
    bottom.plot(t, column("front"))
    bottom.set_ylabel("surge front x [m]")
    bottom.set_xlabel("t [s]")
    for ax in (top, middle, bottom):
        ax.grid(alpha=0.3)
    fig.suptitle(f"3-D column collapse, {sim.history[0]['fluid_particles']} fluid particles")
    io.save_figure(fig, path)


# -

# ## The run


# +
def main(argv=None):
    parser = argparse.ArgumentParser(description="PFEM 3-D water column collapse")
    parser.add_argument("--h", type=positive, default=0.02, help="particle spacing [m]")
    parser.add_argument("--t-end", type=positive, default=0.4, help="end time [s]")
    parser.add_argument("--out", type=folder, default=Path("output/column_3d"))
    parser.add_argument("--checkpoint", type=file_path, default=None,
                        help="write a checkpoint here every 20 steps, at the end and on "
                             "Ctrl-C; go on from it if it exists")
    parser.add_argument("--ci", action="store_true", help="a few steps, for CI")
    parser.add_argument("--remesh-projection", action="store_true",
                        help="correct v^n onto each new mesh before the step (FluidSettings.remesh_projection)")
    args = parser.parse_args(argv)
    if args.h > 0.1 / 4:
        # The column starts h from the walls of a tank 0.1 m wide. From 0.05 m on there
        # is no column, and geometry.box said so with corners no option named; above
        # 0.025 m it is fewer than three particles across, which the alpha shape joins
        # to both side walls: at 0.04 m the water never moved, at 0.0334 m its volume
        # drifted 19 % in 10 steps (a helper's audit), without a word.
        parser.error(f"argument --h: must be at most 0.025 m (the tank is 0.1 m wide and the "
                     f"column starts h from its walls: coarser leaves fewer than three "
                     f"particles across it), got {args.h:g}")
    steps = None
    if args.ci:
        # A few steps of the default cloud. A coarser one (h = 0.1/3, the coarsest with
        # two lattice planes across the tank) stops at step 1 on 2 ranks with dolfinx
        # 0.5: its mesh has cells that touch across the partition only at an edge or a
        # vertex, and create_mesh does not match those shared vertices.
        args.t_end, steps = 0.03, 6

    comm = MPI.COMM_WORLD
    a = 0.1
    sim = Simulation(comm, make_cloud(args.h, a),
                     FluidSettings(rho=1000.0, mu=1e-3, gravity=(0.0, 0.0, -G),
                                   remesh_projection=args.remesh_projection),
                     RemeshSettings(alpha=1.4),
                     TimeSettings(dt_max=5e-3, courant=1.0),
                     extractors=[front(a)])
    if args.checkpoint and args.checkpoint.exists():
        sim.restore(args.checkpoint)
    sim.output(args.out, every=2 if args.ci else 10, png_every=3 if args.ci else 40,
               name="column_3d")
    if comm.rank == 0:
        fluid = int((sim.cloud.kind == Kind.FLUID).sum())
        print(f"3-D column: h = {args.h:.4g} m, {fluid} fluid + {sim.cloud.n - fluid} wall "
              f"particles, V0 = {sim.volume0:.4e} m^3, {comm.size} rank(s)", flush=True)
    start, first_step = time.perf_counter(), sim.step_count
    failure = ""
    try:
        sim.run(args.t_end, max_steps=steps, progress_every=2 if args.ci else 10,
                checkpoint_every=20 if args.checkpoint else 0, checkpoint_path=args.checkpoint)
    except RuntimeError as err:   # a step that did not converge: keep what was computed
        failure = str(err)
    wall = time.perf_counter() - start
    done = sim.step_count - first_step
    idle = f"nothing to run: t = {sim.t:.4f} s is already at --t-end {args.t_end:g}"
    # A stop signal from here on waits for the plot (the run itself is over).
    with closing_output(comm):
        if comm.rank == 0 and sim.history:
            # After a restart at or past --t-end, from the checkpoint's history.
            plot_diagnostics(args.out / "diagnostics.png", sim)
            drift = max(abs(r["volume_drift"]) for r in sim.history)
            numbers = f"largest volume drift {100 * drift:.2f} %; wrote {args.out}"
            if done or failure:
                since = f" ({done} since the checkpoint)" if done < sim.step_count else ""
                print(f"{sim.step_count} steps{since} to t = {sim.t:.3f} s in {wall:.1f} s "
                      f"({1e3 * wall / max(done, 1):.0f} ms/step); {numbers}", flush=True)
            else:
                print(f"{idle}; the checkpoint's {sim.step_count} steps: {numbers}", flush=True)
        elif comm.rank == 0 and not done and not failure:
            print(idle, flush=True)
    if failure:
        raise RuntimeError(f"3-D column stopped at t = {sim.t:.3f} s: {failure}")
    return sim


if __name__ == "__main__":
    abort_on_uncaught_exception()   # an error on one rank ends them all, not a hang
    main()
# -
