"""Volume conservation of the falling water square (Oñate et al. 2008, Section 5, Fig. 10).

Runs ``demos/falling_square.py`` at the element sizes of the paper (0.05, 0.025 and
0.01 m, alpha = 1.4) and prints one line per size: particles, steps, ms per step, the
largest |V(t)/V(0) - 1| (V = fluid mesh plus flying particles plus what escaped the
recipient) and where the change came from: the solve (same cells, nodes moved: the
discrete incompressibility), the remesh (new cells: the alpha shape, merged and
inserted particles), the particles in flight and the water that splashed out; and the
steps with a single-node pressure peak and the largest pressure. Writes ``volume.png``
(Fig. 10 and the shares) to ``--out``.

The splashes are chaotic: one run's peak count and drift are one draw. ``--seeds N``
runs every size N times with the square's particles moved off the lattice by up to
``--jitter`` h (default 0.02) at random, seeds 1 to N, and prints the mean, smallest
and largest of the largest drift and of the peak steps over the draws.

Run it: ``mpirun -n 2 python3 validation/falling_square_volume.py`` (the demo's
default end time; see validation/README.md for the run times and measured numbers).
"""

import argparse
import importlib.util
import statistics
from pathlib import Path

import numpy as np
from mpi4py import MPI

from pfem_dolfinx import Kind, io
from pfem_dolfinx.cli import add_draw_options, draw_seeds, folder, positive
from pfem_dolfinx.interrupt import abort_on_uncaught_exception, closing_output

DEMO = Path(__file__).resolve().parents[1] / "demos" / "falling_square.py"


def load_demo():
    spec = importlib.util.spec_from_file_location("falling_square", DEMO)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def volume_shares(sim) -> dict:
    """Cumulative volume change by cause, relative to V(0), at every recorded step.

    The solve and remesh shares are the Simulation's ``volume_solve`` and
    ``volume_remesh`` columns; what the mesh lost to flying particles is the total
    minus the mesh volume, and what escaped particles took out of the recipient is
    ``volume_escaped``. The four add up to the drift, V(t)/V(0) - 1 with V the water in
    the recipient plus what left it.
    """
    rows = sim.history
    share = lambda key: np.cumsum([r.get(key, np.nan) for r in rows]) / sim.volume0
    flying = np.array([r["total_volume"] - r["volume"] for r in rows]) / sim.volume0
    escaped = np.array([r["volume_escaped"] for r in rows]) / sim.volume0
    return {"t": np.array([r["t"] for r in rows]), "solve": share("volume_solve"),
            "remesh": share("volume_remesh"), "flying": flying, "escaped": escaped}


def pressure_peaks(sim, above: float = 1.5, floor: float = 0.0) -> tuple[int, float]:
    """Steps whose largest fluid pressure is more than ``above`` times the largest of
    that node's mesh neighbours (a single-node peak, ``p_max_over_neighbours``) and
    more than ``floor`` [Pa], and the largest nodal pressure of the run [Pa].

    The floor is for the free fall, where every pressure is rounding (about 1e-13 Pa)
    and one rounding error stands over its neighbours' as well as a splash does: 5 of
    the 7 peak steps at h = 0.05 m were such (a helper's audit).
    """
    ratios = np.array([r["p_max_over_neighbours"] for r in sim.history])
    p_max = np.array([r["p_max"] for r in sim.history])
    largest = max(p_max, default=float("nan"))
    return int(((ratios > above) & (p_max > floor)).sum()), float(largest)


def noise_floor(h: float, demo) -> float:
    """The pressure below which a peak is rounding, not flow [Pa]: a hundredth of the
    hydrostatic pressure of one spacing of the demo's water, rho g h / 100 (1 Pa at
    h = 0.01 m; the splashes' peaks are kPa)."""
    return 0.01 * demo.RHO * demo.G * h


def summary(h: float, sim, failure: str, demo) -> str:
    shares = volume_shares(sim)
    ms = np.mean([r["ms"] for r in sim.history]) if sim.history else float("nan")
    last = lambda key: 100 * shares[key][-1] if sim.history else float("nan")
    walls = int((sim.cloud.kind != Kind.FLUID).sum())
    line = (f"h = {h:<6g} {demo.fluid_particles(sim):5d} fluid + {walls:4d} wall particles, "
            f"{sim.step_count:5d} steps "
            f"to t = {sim.t:.3f} s, {ms:6.1f} ms/step: largest |volume drift| "
            f"{100 * demo.largest_drift(sim):6.2f} %, final {100 * demo.final_drift(sim):+6.2f} % "
            f"= solve {last('solve'):+.2f} % + remesh {last('remesh'):+.2f} % "
            f"+ flying {last('flying'):+.2f} % + escaped {last('escaped'):+.2f} %")
    peaks, p_max = pressure_peaks(sim, floor=noise_floor(h, demo))
    # How far above: a node at 1.6 times its neighbours and one at 20 times count alike.
    higher = ", ".join(f"{pressure_peaks(sim, k, noise_floor(h, demo))[0]} over {k:g}" for k in (2, 3, 5))
    line += (f"; {peaks} steps with a single-node pressure peak (over 1.5 times its "
             f"largest neighbour's; {higher}), largest p {p_max / 1e3:.1f} kPa")
    return line + (f"  STOPPED: {failure}" if failure else "")


def plot(path, runs: dict, demo) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(12, 4.5), dpi=110)
    colours = ("C0", "C1", "C2", "C3")
    for (h, (sim, _)), colour in zip(sorted(runs.items(), reverse=True), colours):
        t, v = demo.relative_volume(sim)
        left.plot(t, 100 * (v - 1), color=colour, label=f"h = {h} m")
        shares = volume_shares(sim)
        right.plot(shares["t"], 100 * shares["solve"], "-", color=colour, label=f"h = {h} m: solve")
        right.plot(shares["t"], 100 * shares["remesh"], "--", color=colour, label=f"h = {h} m: remesh")
        right.plot(shares["t"], 100 * shares["flying"], ":", color=colour, label=f"h = {h} m: flying")
    left.set_ylabel(r"$V/V_0 - 1$ [%]")
    left.set_title("total fluid volume (Fig. 10)")
    right.set_ylabel(r"cumulative change / $V_0$ [%]")
    right.set_title("where it came from")
    for ax in (left, right):
        ax.set_xlabel("t [s]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=1 if ax is left else 3)
    io.save_figure(fig, path)


def main(argv=None):
    demo = load_demo()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=positive, nargs="+", default=list(demo.SIZES))
    parser.add_argument("--t-end", type=positive, default=1.5, help="end time [s]")
    parser.add_argument("--out", type=folder, default=Path("output/validation/falling_square"))
    parser.add_argument("--no-volume-recovery", action="store_true",
                        help="leave the free surface where the alpha shape puts it")
    parser.add_argument("--remesh-projection", action="store_true",
                        help="correct v^n onto each new mesh before the step (FluidSettings.remesh_projection)")
    parser.add_argument("--checkpoints", type=folder, default=None,
                        help="folder of one checkpoint per size; a stopped run goes on from it")
    add_draw_options(parser, "size", "square")
    args = parser.parse_args(argv)

    comm = MPI.COMM_WORLD
    jitter, seeds = draw_seeds(args)
    draws = {seed: {h: demo.simulate(comm, h, args.t_end, args.out,
                                     volume_recovery=not args.no_volume_recovery,
                                     remesh_projection=args.remesh_projection,
                                     checkpoints=args.checkpoints, jitter=jitter, seed=seed)
                    for h in args.sizes} for seed in seeds}
    with closing_output(comm):   # a stop signal waits for the summary and the plot
        if comm.rank == 0:
            write_summary(args, draws, jitter, seeds, demo)
    return draws[seeds[0]] if len(seeds) == 1 else draws


def write_summary(args, draws: dict, jitter: float, seeds: list, demo) -> None:
    """Print each run's numbers (and the draws' spread) and plot the first draw."""
    print("\nfalling square, alpha = 1.4, V = fluid mesh + flying particles + escaped water:")
    for seed, runs in draws.items():
        lead = "" if seed is None else f"seed {seed} (jitter {jitter:g} h): "
        for h, (sim, failure) in runs.items():
            print(lead + summary(h, sim, failure, demo))
    if len(draws) > 1:
        print(spread(draws, jitter, demo))
    plot(args.out / "volume.png", draws[seeds[0]], demo)
    print(f"wrote {args.out / 'volume.png'}", flush=True)


def spread(draws: dict, jitter: float, demo) -> str:
    """Per size, the mean [smallest, largest] over the draws of the largest drift and
    of the steps with a single-node peak."""
    lines = [f"\nover {len(draws)} draws (jitter {jitter:g} h), mean [smallest, largest]:"]
    sizes = next(iter(draws.values())).keys()
    for h in sizes:
        drifts = [100 * demo.largest_drift(runs[h][0]) for runs in draws.values()]
        peaks = [pressure_peaks(runs[h][0], floor=noise_floor(h, demo))[0] for runs in draws.values()]
        twice = [pressure_peaks(runs[h][0], 2.0, noise_floor(h, demo))[0] for runs in draws.values()]
        lines.append(f"h = {h:<6g} largest |volume drift| {statistics.mean(drifts):.2f} % "
                     f"[{min(drifts):.2f}, {max(drifts):.2f}]; single-node peak steps "
                     f"{statistics.mean(peaks):.1f} [{min(peaks)}, {max(peaks)}], "
                     f"of them over twice the neighbours' {statistics.mean(twice):.1f} "
                     f"[{min(twice)}, {max(twice)}]")
    return "\n".join(lines)


if __name__ == "__main__":
    abort_on_uncaught_exception()   # an error on one rank ends them all, not a hang
    main()
