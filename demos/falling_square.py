# # A falling water square: does remeshing keep the volume? (Oñate et al. 2008, Figs. 8-10)
#
# A square of water, $0.5 \times 0.5$ m ($0.25$ m$^2$), is held at rest in the upper
# part of a recipient and let go at $t = 0$. It falls, hits the floor, spreads in two
# surges that run up the side walls, break and fall back, and the water sloshes until
# it settles in the lower part of the recipient. On the way its free surface takes
# every shape the method has to recognise: a clean square, a splash, breaking waves,
# drops that leave the fluid and come back.
#
# The paper uses this example to test the boundary recognition (Section 5): the water
# is incompressible, so whatever the free surface does, the volume at the end must be
# the volume at the start,
# $$ V(t) = |\Omega_h(t)| + \sum_{i\ \text{flying}} \frac{m_i}{\rho} = V(0) = 0.25\ \mathrm{m}^2 . $$
# Three things can break that: the discrete incompressibility (the FIC-stabilised
# divergence is zero only approximately), the alpha shape, which adds or drops
# simplices at the free surface from one step to the next, and the contact with the
# walls. Fig. 10 of the paper plots $V(t)$ for three meshes: insignificant change for
# the fine one, larger but acceptable for the coarse ones. This demo draws the same
# figure.
#
# The contact is the largest term, and it can be predicted. The alpha shape joins the
# falling square to the floor before the two touch: a triangle of two floor particles
# $h$ apart and one fluid particle at height $d$ above them has circumradius
# $R = (d^2 + h^2/4) / (2d)$, which is below $\alpha h$ as long as
# $$ d < \big(\alpha + \sqrt{\alpha^2 - 1/4}\big)\, h \approx 2.7\, h \quad (\alpha = 1.4). $$
# Those triangles have a fluid node, so they are fluid: in one step the volume grows
# by about $2.7 h \times 0.5$ m, that is $5.4\,h/(1\ \mathrm{m})$ of $V_0$ (27, 13.5
# and 5.4 % for the three element sizes), and the incompressible layer of wall cells
# stops the water there, a couple of spacings above the floor. The error is $O(h)$, as
# the paper's Fig. 10 shows qualitatively; `validation/falling_square_volume.py`
# measures it and splits the drift into the solve and the remesh.
#
# ## The method (Oñate et al. 2008, Sections 2-5)
#
# Every node is a particle. Each step the particles are triangulated and the alpha
# shape keeps the triangles whose circumradius is below $\alpha h$, here with the
# paper's $\alpha = 1.4$; on that mesh the Lagrangian incompressible Navier-Stokes
# equations are solved with equal-order P1 velocity and pressure, FIC-stabilised, by
# the iterative fractional step of Section 3.4; the particles move with the velocity
# they were solved for and the next step meshes them again. Particles the alpha shape
# leaves out fly ballistically and are counted in $V$ by their mass; walls are two
# layers of fixed particles (no slip); the free surface has $p = 0$. Water:
# $\rho = 1000$ kg/m$^3$, $\mu = 10^{-3}$ Pa s.
#
# Run it: `mpirun -n 2 python3 demos/falling_square.py` (the three element sizes
# 0.05, 0.025 and 0.01 m one after the other, to $t = 1.5$ s: about 2200 steps and
# 5 minutes for the fine case, under a minute for the others; `--sizes 0.05 0.025`
# for a quick look). It writes to `output/falling_square/`, per element size
# `falling_square_h50mm.pvd` (and `_h25mm`, `_h10mm`) for ParaView,
# `falling_square_h*_*.png` snapshots and `falling_square_h*_diagnostics.csv`, and
# `volume.png`, the paper's Fig. 10.

# +
import argparse
import time
from pathlib import Path

import numpy as np
from mpi4py import MPI

from pfem_dolfinx import Kind, ParticleCloud, RemeshSettings, geometry, io
from pfem_dolfinx.cli import folder, fraction, positive, random_seed
from pfem_dolfinx.fluid import FluidSettings
from pfem_dolfinx.interrupt import abort_on_uncaught_exception, closing_output
from pfem_dolfinx.simulation import Simulation, TimeSettings

G = 9.81
RHO = 1000.0      # water [kg/m^3]
SIZES = (0.05, 0.025, 0.01)
# -

# ## The recipient
#
# The paper does not give the recipient's dimensions; Fig. 8 shows the square in the
# upper part of a closed box. We take a recipient $1$ m wide with walls $1.2$ m high
# (open at the top; no splash reaches that high) and centre the square
# horizontally with its bottom $0.4$ m above the floor: it hits the floor at
# $\sqrt{2 g \cdot 0.4} \approx 2.8$ m/s after $0.29$ s and settles as a layer
# $0.25$ m deep, so the fall, the impact and the run-up on the walls are all strong.
# The square is a regular lattice of spacing $h$ (the element size): $11^2$, $21^2$
# and $51^2$ fluid particles for $h = 0.05$, $0.025$ and $0.01$ m. The paper's
# 161, 552 and 3105 particles came from unstructured meshes (and may count some wall
# nodes); the demo prints its own counts.


# +
def make_cloud(h: float, width: float = 1.0, height: float = 1.2, side: float = 0.5,
               drop: float = 0.4, jitter: float = 0.0, seed: int = 0) -> ParticleCloud:
    left = 0.5 * (width - side)
    square = geometry.box([left, drop], [left + side, drop + side], h, jitter=jitter, seed=seed)
    walls = geometry.tank([width, height], h, layers=2, body=0)
    return ParticleCloud.concatenate([square, walls])


def tag(h: float, seed: int | None = None) -> str:
    """File-name tag of an element size in millimetres, 0.025 -> 'h25mm', and of the
    draw of a jittered square, if any: 'h25mm_seed2'."""
    return f"h{1e3 * h:g}mm" + ("" if seed is None else f"_seed{seed}")


# -

# ## One run
#
# One simulation per element size, the time step of Eq. (33) with a Courant factor
# of 1 and at most 5 ms, the solver settings of the dam break. ParaView files and
# snapshots are written at about the same simulated times at every resolution (the
# number of steps between them is scaled with $1/h$, since the time step is). A step
# that does not converge even with the smallest time step ends that run but not the
# demo: what was computed is kept, plotted and reported.


# +
def make_simulation(comm, h: float, volume_recovery: bool = True,
                    remesh_projection: bool = False, jitter: float = 0.0,
                    seed: int = 0) -> Simulation:
    return Simulation(comm, make_cloud(h, jitter=jitter, seed=seed),
                      FluidSettings(rho=RHO, mu=1e-3, gravity=(0.0, -G),
                                    remesh_projection=remesh_projection),
                      RemeshSettings(alpha=1.4, backend="auto", volume_recovery=volume_recovery),
                      TimeSettings(dt_max=5e-3, courant=1.0))


def simulate(comm, h: float, t_end: float, out: Path, max_steps=None, vtk_every=None,
             png_every=None, log=print, volume_recovery=True,
             remesh_projection=False, checkpoints: Path | None = None,
             jitter: float = 0.0, seed: int | None = None) -> tuple[Simulation, str]:
    """Run one element size; returns the simulation and why it stopped early ('' if not).

    With ``checkpoints`` (a folder), the run writes ``falling_square_<tag>.npz`` there
    every 100 steps of the coarsest size (and when stopped), and goes on from it if it
    exists. With a ``seed``, the square's particles are moved off the lattice at random
    by up to ``jitter`` h (one draw of the same case), and its files are tagged with it.
    """
    scale = max(1, round(0.05 / h))
    sim = make_simulation(comm, h, volume_recovery, remesh_projection,
                          jitter if seed is not None else 0.0, seed or 0)
    name = tag(h, seed)
    checkpoint = None if checkpoints is None else checkpoints / f"falling_square_{name}.npz"
    if checkpoint is not None and checkpoint.exists():
        sim.restore(checkpoint)
    sim.output(out, every=vtk_every or 10 * scale, png_every=png_every or 40 * scale,
               name=f"falling_square_{name}")
    if comm.rank == 0:
        fluid = int((sim.cloud.kind == Kind.FLUID).sum())
        now = (f" at t = {sim.t:.3f} s (step {sim.step_count}, from the checkpoint)"
               if sim.step_count else "")
        log(f"falling square h = {h} m: {fluid} fluid + {sim.cloud.n - fluid} wall particles"
            f"{now}, V0 = {sim.volume0:.5f} m^2, {comm.size} rank(s)", flush=True)
    start, first_step = time.perf_counter(), sim.step_count
    failure = ""
    try:
        sim.run(t_end, max_steps=max_steps, progress_every=50 * scale, log=log,
                checkpoint_every=100 * scale if checkpoint else 0, checkpoint_path=checkpoint)
    except RuntimeError as err:   # raised on every rank alike: the step is collective
        failure = str(err)
    if comm.rank == 0 and sim.step_count == first_step and not failure:
        # Restarted from a checkpoint at or past t_end: no step, and no cost to report.
        log(f"h = {h} m: nothing to run: t = {sim.t:.4f} s is already at t_end {t_end:g} "
            f"({sim.step_count} steps, largest volume drift {100 * largest_drift(sim):.2f} %)",
            flush=True)
    elif comm.rank == 0:
        wall = time.perf_counter() - start
        log(f"h = {h} m: {sim.step_count} steps to t = {sim.t:.3f} s in {wall:.1f} s "
            f"({1e3 * wall / max(sim.step_count - first_step, 1):.1f} ms/step); largest volume drift "
            f"{100 * largest_drift(sim):.2f} %, final {100 * final_drift(sim):+.2f} %"
            + (f"; STOPPED: {failure}" if failure else ""), flush=True)
    return sim, failure


def relative_volume(sim: Simulation) -> tuple[np.ndarray, np.ndarray]:
    """Time and V(t)/V(0), starting from (0, 1)."""
    t = np.array([0.0] + [r["t"] for r in sim.history])
    v = np.array([1.0] + [1.0 + r["volume_drift"] for r in sim.history])
    return t, v


def largest_drift(sim: Simulation) -> float:
    return float(np.abs(relative_volume(sim)[1] - 1).max())


def final_drift(sim: Simulation) -> float:
    return float(relative_volume(sim)[1][-1] - 1)


def fluid_particles(sim: Simulation) -> int:
    """Fluid particles at the start (the cloud gains and loses some as it runs)."""
    if sim.history:
        return sim.history[0]["fluid_particles"]
    return int((sim.cloud.kind == Kind.FLUID).sum())


# -

# ## Fig. 10: the total volume against time
#
# The solid lines are the conserved quantity $V(t)/V(0)$; the thin dashed lines the
# mesh alone, $|\Omega_h(t)|/V(0)$, which dips while drops fly.


# +
def plot_volume(path, runs: dict) -> None:
    """``runs`` maps h to ``(simulation, failure)`` as :func:`simulate` returns them."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4.5), dpi=110)
    colours = ("C0", "C1", "C2", "C3")
    for (h, (sim, failure)), colour in zip(sorted(runs.items(), reverse=True), colours):
        t, v = relative_volume(sim)
        mesh = np.array([1.0] + [r["volume"] / sim.volume0 for r in sim.history])
        stopped = f", stopped at t = {sim.t:.2f} s" if failure else ""
        ax.plot(t, 100 * v, "-", color=colour,
                label=f"h = {h} m ({fluid_particles(sim)} fluid particles): "
                      f"largest drift {100 * largest_drift(sim):.1f} %{stopped}")
        ax.plot(t, 100 * mesh, "--", lw=0.7, color=colour)
    io.finish_axes(ax, "t [s]", r"total fluid volume $V/V_0$ [%]",
                   r"falling water square, $\alpha = 1.4$ (dashed: mesh only)")
    io.save_figure(fig, path)


# -

# ## The run


# +
def main(argv=None):
    parser = argparse.ArgumentParser(
        description="PFEM falling water square (Onate et al. 2008, Figs. 8-10)")
    parser.add_argument("--sizes", type=positive, nargs="+", default=list(SIZES),
                        help="element sizes h [m]")
    parser.add_argument("--t-end", type=positive, default=1.5, help="end time [s]")
    parser.add_argument("--out", type=folder, default=Path("output/falling_square"))
    parser.add_argument("--checkpoints", type=folder, default=None,
                        help="folder of one checkpoint per size, written every 100 steps "
                             "(scaled with 1/h), at the end and on Ctrl-C; a run goes on "
                             "from its checkpoint if it exists")
    parser.add_argument("--ci", action="store_true", help="coarse and short, for CI")
    parser.add_argument("--no-volume-recovery", action="store_true",
                        help="leave the free surface where the alpha shape puts it")
    parser.add_argument("--remesh-projection", action="store_true",
                        help="correct v^n onto each new mesh before the step (FluidSettings.remesh_projection)")
    parser.add_argument("--jitter", type=fraction, default=0.0,
                        help="move the square's particles off the lattice at random by up to "
                             "this fraction of h (0: the exact lattice)")
    parser.add_argument("--seed", type=random_seed, default=1, help="random seed of --jitter")
    args = parser.parse_args(argv)
    comm = MPI.COMM_WORLD
    steps = vtk_every = png_every = None
    if args.ci:
        args.sizes, args.t_end, steps, vtk_every, png_every = [0.05], 0.05, 10, 5, 5

    runs = {h: simulate(comm, h, args.t_end, args.out, steps, vtk_every, png_every,
                        volume_recovery=not args.no_volume_recovery,
                        remesh_projection=args.remesh_projection,
                        checkpoints=args.checkpoints, jitter=args.jitter,
                        seed=args.seed if args.jitter else None)
            for h in args.sizes}
    with closing_output(comm):   # a stop signal waits for the plot
        if comm.rank == 0:
            plot_volume(args.out / "volume.png", runs)
            print(f"wrote {args.out}", flush=True)
    failed = {h: failure for h, (_, failure) in runs.items() if failure}
    if failed:
        raise RuntimeError(f"falling square: the runs for h = {sorted(failed)} m stopped early: "
                           + "; ".join(failed.values()))
    return {h: sim for h, (sim, _) in runs.items()}


if __name__ == "__main__":
    abort_on_uncaught_exception()   # an error on one rank ends them all, not a hang
    main()
# -
