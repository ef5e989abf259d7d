# # Dam break: the collapse of a water column (Martin & Moyce 1952)
#
# A column of water, width $a$ and height $2a$, stands against the left wall of a tank
# on a dry floor and is let go at $t = 0$. It collapses under gravity and a surge runs
# along the floor. Martin & Moyce measured the position $x$ of the surge front; in the
# scaled variables
# $$ Z = x / a, \qquad T = t \sqrt{2 g / a} $$
# the front of every column with $n^2 = 2$ follows one curve, which this demo compares
# with the table in `../shared/validation/martin_moyce_1952_front_n2_2.csv`.
#
# ## The method (Oñate et al. 2008, Sections 2-5)
#
# Every node is a particle. Each step the particles are triangulated and the alpha
# shape keeps the simplices smaller than $\alpha h$; on that mesh the Lagrangian
# incompressible Navier-Stokes equations are solved with equal-order P1 velocity,
# pressure and pressure-gradient projection, FIC-stabilised,
# $$ \rho \frac{Dv}{Dt} = \nabla\cdot\big(2\mu\,\varepsilon'(v)\big) - \nabla p + \rho g,
#    \qquad \nabla\cdot v - \nabla\cdot\big(\tau(\nabla p + \pi)\big) = 0, $$
# by the iterative fractional step of Section 3.4; then the particles move with the
# velocity they were solved for, and the next step meshes them again. Walls are two
# layers of fixed particles (no slip); the free surface has $p = 0$.
#
# The numbers to look at: the RMS relative error of $Z$ at the data points, the volume
# drift, and the ms per step the run prints. A simulation runs ahead of this
# experiment (the gate took time to open, the floor was not frictionless): nothing
# here is tuned to close that gap.
#
# At a/38 the surge runs on a foot along the floor one or two spacings thick, which this
# spacing cannot hold: a/77's front is 2 % ahead. `--wall-refinement 0.5` halves the
# fluid spacing within 3 wall spacings of the walls (graded back over 3 more), and a/38
# then runs within 0.6 % of a/77 on average, at about five times the cost (the
# "Wall refinement" in docs/measured.md).
#
# Run it: `mpirun -n 2 python3 demos/dam_break.py` (about a/38, 3k fluid particles).
# It writes to `output/dam_break/`: `dam_break.pvd` for ParaView (mesh and particles,
# every 20 steps), `dam_break_*.png` snapshots, `dam_break_diagnostics.csv` (t, dt,
# iterations, volume, energies, front, residual height, timings), and
# `front.png`, the front against the experiment.

# +
import argparse
import math
import time
import warnings
from pathlib import Path

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
import scipy.spatial
from mpi4py import MPI

from pfem_dolfinx import Kind, ParticleCloud, RemeshSettings, geometry, io
from pfem_dolfinx.cli import file_path, folder, fraction, positive, random_seed, refinement
from pfem_dolfinx.fluid import FluidSettings
from pfem_dolfinx.interrupt import abort_on_uncaught_exception, closing_output
from pfem_dolfinx.simulation import Simulation, TimeSettings

REFERENCE = Path(__file__).resolve().parents[1].parent / "shared" / "validation" / \
    "martin_moyce_1952_front_n2_2.csv"
G = 9.81
# -

# ## The cloud
#
# The benchmark case: $a = 0.146$ m, tank $5a$ long with walls $3a$ high (long enough
# for the front to run free to $T = 3.3$), particle spacing $h = a/38$.


# +
def make_cloud(a: float, h: float, length: float = 5.0, jitter: float = 0.0,
               seed: int = 0) -> ParticleCloud:
    column = geometry.box([h, h], [a, 2 * a], h, jitter=jitter, seed=seed)
    walls = geometry.tank([length * a + h, 3 * a], h, layers=2, body=0)
    return ParticleCloud.concatenate([column, walls])


# -

# ## What we measure
#
# Extractors run after every step and add columns to the diagnostics. The front is
# the leading edge of the surge: the largest $x$ near the floor ($y < a/2$) of the
# body of water, the largest group of mesh particles joined by gaps below $\alpha h$
# (the gaps the alpha shape can bridge). Spray is not the surge: neither a droplet in
# flight nor one that has landed on the floor ahead of it, which the mesh joins to
# the floor's wall particles but not to the water. `front_any` keeps the simpler
# measure, the largest $x$ of any fluid particle of the mesh near the floor, which
# such a droplet moves ahead by several $h$ at once. The residual column is the
# highest fluid particle at the left wall.


# +
def body_of_water(x: np.ndarray, gap: float) -> np.ndarray:
    """Mask of the largest group of points joined by gaps below ``gap``."""
    pairs = scipy.spatial.cKDTree(x).query_pairs(gap, output_type="ndarray")
    graph = scipy.sparse.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])),
                                    shape=(len(x), len(x)))
    _, label = scipy.sparse.csgraph.connected_components(graph, directed=False)
    return label == np.argmax(np.bincount(label))


def front_and_column(a: float, h: float, alpha: float = 1.4):
    def extract(sim):
        c = sim.cloud
        fluid = c.kind == Kind.FLUID
        in_mesh = np.flatnonzero(fluid & ~sim.flying)
        low = c.x[in_mesh, 1] < 0.5 * a
        body = body_of_water(c.x[in_mesh], alpha * h) if in_mesh.size else low
        left = fluid & (c.x[:, 0] < 2 * h)
        # The largest nodal pressure against the hydrostatic pressure of the column:
        # a single node far above it is a defect to find, not a value to filter.
        p_ratio = float(c.p[fluid].max(initial=0.0) / (1000.0 * G * 2 * a))
        return {"front": float(c.x[in_mesh[low & body], 0].max(initial=0.0)),
                "front_any": float(c.x[in_mesh[low], 0].max(initial=0.0)),
                "column_height": float(c.x[left, 1].max(initial=0.0)),
                "p_max_over_rho_g_2a": p_ratio}
    return extract


def load_reference(path) -> np.ndarray:
    """The experiment's table, ``(points, 2)``: T and Z, after its six header lines."""
    try:
        with warnings.catch_warnings():     # an empty file: the error below says so
            warnings.simplefilter("ignore", UserWarning)
            data = np.loadtxt(path, delimiter=",", comments="#", skiprows=6, ndmin=2)
    except (OSError, ValueError) as err:
        raise ValueError(f"{path} is not a table of T, Z rows after six header lines ({err})") from None
    if data.shape[0] == 0 or data.shape[1] != 2:
        raise ValueError(f"{path} is not a table of T, Z rows after six header lines "
                         f"(read {data.shape[0]} rows of {data.shape[1]} columns)")
    return data


def front_error(history, a: float, reference=REFERENCE, key: str = "front"):
    """RMS relative error of Z (column ``key``) at the data points within the history (T <= 3.3)."""
    data = load_reference(reference)
    T = np.array([r["t"] for r in history]) * np.sqrt(2 * G / a)
    Z = np.array([r[key] for r in history]) / a
    # A history that starts late (restored from a checkpoint of before the history was
    # kept in it) does not judge the points before its first step.
    reached = (data[:, 0] >= T.min()) & (data[:, 0] <= T.max()) & (data[:, 0] <= 3.3)
    if not reached.any():
        return float("nan"), data, T, Z
    z = np.interp(data[reached, 0], T, Z)
    return float(np.sqrt(np.mean(((z - data[reached, 1]) / data[reached, 1]) ** 2))), data, T, Z


def plot_front(path, history, a: float, reference=REFERENCE) -> float:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 4.5), dpi=110)
    if reference.exists():
        error, data, T, Z = front_error(history, a, reference)
        ax.plot(data[:, 0], data[:, 1], "o", label="Martin & Moyce (1952), $n^2 = 2$")
    else:  # a clone without ../shared: plot the run alone, say so
        print(f"reference data {reference} not found: front plotted without it")
        error = float("nan")
        T = np.array([r["t"] for r in history]) * np.sqrt(2 * G / a)
        Z = np.array([r["front"] for r in history]) / a
    ax.plot(T, Z, "-", label=f"pfem-dolfinx, surge front (RMS error {100 * error:.1f} %)")
    ax.plot(T, np.array([r["front_any"] for r in history]) / a, "-", lw=0.7,
            label="any fluid particle of the mesh (droplets landed ahead too)")
    io.finish_axes(ax, r"$T = t\sqrt{2g/a}$", r"$Z = x/a$", legend="upper left")
    ax2.plot(T, np.array([r["column_height"] for r in history]) / a, label="residual column")
    ax2.plot(T, np.array([r["p_max_over_rho_g_2a"] for r in history]), label=r"$p_{max} / \rho g 2a$")
    ax2.plot(T, np.array([r["p_max_over_neighbours"] for r in history]), lw=0.8,
             label=r"$p_{max}$ / its largest neighbour")
    remesh = np.array([r["p_remesh_max"] for r in history]) / (1000.0 * G * 2 * a)
    if remesh.any():   # with --remesh-projection: the impulses the new cells made
        ax2.plot(T, remesh, lw=0.8, label=r"remesh projection $|\psi|_{max} / \rho g 2a$")
    io.finish_axes(ax2, r"$T = t\sqrt{2g/a}$",
                   r"column height / a;  $p_{max} / \rho g 2a$;  $p_{max}$ / neighbour's")
    io.save_figure(fig, path)
    return error


# -

# ## The run


# +
def report(sim: Simulation, args, wall: float, done: int) -> None:
    """Plot the front and print the run's numbers (rank 0). A run restarted from a
    checkpoint at or past ``--t-end`` made no step: its plot comes from the
    checkpoint's history, which is the whole run's."""
    history, a = sim.history, args.a
    idle = f"nothing to run: t = {sim.t:.4f} s is already at --t-end {args.t_end:g}"
    if not history:
        print(idle, flush=True)
        return
    error = plot_front(args.out / "front.png", history, a, args.reference)
    error_any = (front_error(history, a, args.reference, key="front_any")[0]
                 if args.reference.exists() else math.nan)
    drift = max(abs(r["volume_drift"]) for r in history)
    numbers = (f"front RMS error {100 * error:.1f} % (any mesh particle: {100 * error_any:.1f} %); "
               f"largest volume drift {100 * drift:.2f} %; wrote {args.out}")
    if not done:
        print(f"{idle}; the checkpoint's {sim.step_count} steps: {numbers}", flush=True)
        return
    since = f" ({done} since the checkpoint)" if done < sim.step_count else ""
    print(f"{sim.step_count} steps{since} in {wall:.1f} s ({1e3 * wall / done:.1f} ms/step); "
          + numbers, flush=True)


def main(argv=None):
    parser = argparse.ArgumentParser(description="PFEM dam break (Martin & Moyce 1952)")
    parser.add_argument("--a", type=positive, default=0.146, help="column width [m]")
    parser.add_argument("--resolution", type=positive, default=38, help="h = a / resolution")
    parser.add_argument("--t-end", type=positive, default=0.4, help="end time [s]")
    parser.add_argument("--dt-max", type=positive, default=5e-3)
    parser.add_argument("--length", type=positive, default=5.0, help="tank length / a")
    parser.add_argument("--out", type=folder, default=Path("output/dam_break"))
    parser.add_argument("--checkpoint", type=file_path, default=None,
                        help="write a checkpoint here every 100 steps and at the end; restart from it if it exists")
    parser.add_argument("--ci", action="store_true", help="coarse and short, for CI")
    parser.add_argument("--no-volume-recovery", action="store_true",
                        help="leave the free surface where the alpha shape puts it")
    parser.add_argument("--remesh-projection", action="store_true",
                        help="correct v^n onto each new mesh before the step (FluidSettings.remesh_projection)")
    parser.add_argument("--wall-refinement", type=refinement, default=1.0,
                        help="fluid spacing near walls as a fraction of theirs, e.g. 0.5 "
                             "(RemeshSettings.wall_refinement; 1 is off)")
    parser.add_argument("--jitter", type=fraction, default=0.0,
                        help="move the column's particles off the lattice at random by up to "
                             "this fraction of h (0: the exact lattice)")
    parser.add_argument("--seed", type=random_seed, default=1, help="random seed of --jitter")
    parser.add_argument("--reference", type=Path, default=REFERENCE,
                        help="the experiment's table, T and Z after six header lines "
                             "(default: ../shared/validation's Martin & Moyce table)")
    args = parser.parse_args(argv)
    if args.reference != REFERENCE or REFERENCE.exists():
        # Read before the run (without ../shared the default is plotted without).
        try:
            load_reference(args.reference)
        except ValueError as err:
            parser.error(f"argument --reference: {err}")
    if args.length <= 1:
        # The column is a wide: in a shorter tank it starts inside the right wall.
        parser.error(f"argument --length: must be above 1 (the column is a wide), got {args.length:g}")
    if args.ci:
        args.resolution, args.t_end = 10, 0.06

    comm = MPI.COMM_WORLD
    a, h = args.a, args.a / args.resolution
    sim = Simulation(comm, make_cloud(a, h, args.length, args.jitter, args.seed),
                     FluidSettings(rho=1000.0, mu=1e-3, gravity=(0.0, -G),
                                   remesh_projection=args.remesh_projection),
                     RemeshSettings(alpha=1.4, backend="auto",
                                    volume_recovery=not args.no_volume_recovery,
                                    wall_refinement=args.wall_refinement),
                     TimeSettings(dt_max=args.dt_max, courant=1.0),
                     extractors=[front_and_column(a, h)])
    if args.checkpoint and args.checkpoint.exists():
        sim.restore(args.checkpoint)
    sim.output(args.out, every=4 if args.ci else 20, png_every=2 if args.ci else 40, name="dam_break")
    if comm.rank == 0:
        fluid = int((sim.cloud.kind == Kind.FLUID).sum())
        print(f"dam break: a = {a} m, h = a/{args.resolution:g}, {fluid} fluid particles, "
              f"{comm.size} rank(s)", flush=True)
    start, first_step = time.perf_counter(), sim.step_count
    sim.run(args.t_end, progress_every=20, checkpoint_every=100 if args.checkpoint else 0,
            checkpoint_path=args.checkpoint)
    wall = time.perf_counter() - start
    # A stop signal from here on waits for the plot (the run itself is over).
    with closing_output(comm):
        if comm.rank == 0:
            report(sim, args, wall, sim.step_count - first_step)
    return sim


if __name__ == "__main__":
    abort_on_uncaught_exception()   # an error on one rank ends them all, not a hang
    main()
# -
