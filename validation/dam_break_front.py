"""Surge front of the dam break against Martin & Moyce (1952), n^2 = 2.

Runs ``demos/dam_break.py`` at h = a/38 (and at a/77 with ``--fine``, or at any list
of resolutions with ``--resolutions``) to t = 0.4 s and prints, per resolution, the RMS
relative error of the front Z = x/a at the measured points the run reached (the demo's
``front_error``: the surge front, and in brackets any fluid particle of the mesh), the
largest volume drift and the cost; for each pair of successive resolutions also the
mean and the largest difference of Z at the data points both reached. Writes
``front.png`` (every resolution against the experiment) to ``--out``.

The surge tip is chaotic after T of about 2 (droplets, merges): one run's front is one
draw. ``--seeds N`` runs every resolution N times with the column's particles moved
off the lattice by up to ``--jitter`` h (default 0.02) at random, seeds 1 to N, and
prints the mean and the spread over the draws of the error and of the difference
between the resolutions.

The reference data is ``../shared/validation/martin_moyce_1952_front_n2_2.csv``
(read through the demo, never copied here); its provenance is in its header and in
validation/README.md.

Run it: ``mpirun -n 2 python3 validation/dam_break_front.py`` (a few minutes).
"""

import argparse
import importlib.util
import statistics
import time
from pathlib import Path

import numpy as np
from mpi4py import MPI

from pfem_dolfinx import io
from pfem_dolfinx.cli import add_draw_options, draw_seeds, folder, positive, refinement
from pfem_dolfinx.interrupt import abort_on_uncaught_exception, closing_output

DEMO = Path(__file__).resolve().parents[1] / "demos" / "dam_break.py"
A = 0.146   # the demo's column width [m]


def load_demo():
    spec = importlib.util.spec_from_file_location("dam_break", DEMO)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def run(demo, resolution: float, t_end: float, out: Path, extra=()):
    """The demo at h = a/resolution; returns (simulation or None, wall seconds, failure)."""
    start = time.perf_counter()
    try:
        sim = demo.main(["--a", str(A), "--resolution", f"{resolution:g}",
                         "--t-end", f"{t_end:g}", "--out", str(out), *extra])
        failure = ""
    except RuntimeError as err:   # a step that did not converge, raised on every rank
        sim, failure = None, str(err)
    return sim, time.perf_counter() - start, failure


def summary(demo, resolution, sim, wall, failure, reference) -> str:
    if sim is None:
        return f"a/{resolution:g}: FAILED after {wall:.0f} s: {failure}"
    error = demo.front_error(sim.history, A, reference)[0]
    error_any = demo.front_error(sim.history, A, reference, key="front_any")[0]
    drift = max(abs(r["volume_drift"]) for r in sim.history)
    fluid = sim.history[0]["fluid_particles"]
    # From the history, which a run continued from its checkpoint has whole: the wall
    # time of this call alone, over every step, gave half the cost after a restart.
    times = [r.get("ms") for r in sim.history]
    seconds = 1e-3 * sum(times) if None not in times else wall   # a hand-edited history
    ms = 1e3 * seconds / max(len(sim.history), 1)
    return (f"a/{resolution:g}: {fluid} fluid particles, {sim.step_count} steps to "
            f"t = {sim.t:.3f} s in {seconds:.0f} s ({ms:.0f} "
            f"ms/step): front RMS relative error {100 * error:.1f} % (any mesh particle "
            f"{100 * error_any:.1f} %), largest volume drift {100 * drift:.2f} %")


def resolution_gap(demo, coarse, fine, reference, key: str = "front") -> tuple[float, float]:
    """Mean and largest relative difference of the two runs' Z (fine over coarse, minus 1)
    at the data points both reached (T <= 3.3)."""
    _, data, T0, Z0 = demo.front_error(coarse.history, A, reference, key=key)
    _, _, T1, Z1 = demo.front_error(fine.history, A, reference, key=key)
    points = data[(data[:, 0] <= min(T0.max(), T1.max(), 3.3)), 0]
    if points.size == 0:
        return float("nan"), float("nan")
    ratio = np.interp(points, T1, Z1) / np.interp(points, T0, Z0) - 1
    return float(np.mean(ratio)), float(np.max(np.abs(ratio)))


def plot(path, demo, draws: dict, reference) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4.5), dpi=110)
    data = None
    colours = {}
    for seed, results in draws.items():
        for resolution, (sim, _, _) in results.items():
            if sim is None:
                continue
            error, data, T, Z = demo.front_error(sim.history, A, reference)
            first = resolution not in colours
            line, = ax.plot(T, Z, "-", lw=1.2 if first else 0.6, color=colours.get(resolution),
                            label=(f"h = a/{resolution:g}: RMS error {100 * error:.1f} %"
                                   + ("" if seed is None else f" (seed {seed})")) if first else None)
            colours.setdefault(resolution, line.get_color())
    if data is not None:
        ax.plot(data[:, 0], data[:, 1], "ko", ms=4, label="Martin & Moyce (1952), $n^2 = 2$")
    io.finish_axes(ax, r"$T = t\sqrt{2g/a}$", r"$Z = x/a$", f"dam break, a = {A} m")
    io.save_figure(fig, path)


def main(argv=None):
    """Runs and reports; returns ``{resolution: (sim, seconds, failure)}``, or with
    ``--seeds`` above 1 ``{seed: {resolution: ...}}``."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fine", action="store_true", help="also run h = a/77 (long)")
    parser.add_argument("--resolutions", type=positive, nargs="+", default=None,
                        help="the resolutions a/h to run (instead of 38, or 38 77 with --fine)")
    parser.add_argument("--t-end", type=positive, default=0.4, help="end time [s]")
    parser.add_argument("--out", type=folder, default=Path("output/validation/dam_break"))
    parser.add_argument("--no-volume-recovery", action="store_true",
                        help="leave the free surface where the alpha shape puts it")
    parser.add_argument("--remesh-projection", action="store_true",
                        help="correct v^n onto each new mesh before the step (FluidSettings.remesh_projection)")
    parser.add_argument("--wall-refinement", type=refinement, default=1.0,
                        help="fluid spacing near walls as a fraction of theirs (RemeshSettings.wall_refinement)")
    parser.add_argument("--checkpoints", type=folder, default=None,
                        help="folder of one checkpoint per resolution (a<r>.npz); a stopped "
                             "run goes on from it")
    add_draw_options(parser, "resolution", "column")
    parser.add_argument("--reference", type=Path, default=None,
                        help="the experiment's table (default: the demo's, in ../shared/validation)")
    args = parser.parse_args(argv)
    demo = load_demo()
    given = args.reference is not None
    args.reference = args.reference or demo.REFERENCE
    if not args.reference.exists():
        # Checked before the runs: the point of this script is the comparison.
        raise SystemExit(f"dam_break_front: the reference data {args.reference} is not there; "
                         "give its path with --reference")
    try:
        demo.load_reference(args.reference)
    except ValueError as err:   # an empty or other file: an IndexError after every run
        parser.error(f"argument --reference: {err}")
    extra = (["--no-volume-recovery"] if args.no_volume_recovery else []) + \
        (["--reference", str(args.reference)] if given else []) + \
        (["--remesh-projection"] if args.remesh_projection else []) + \
        (["--wall-refinement", f"{args.wall_refinement:g}"] if args.wall_refinement != 1 else [])

    comm = MPI.COMM_WORLD
    resolutions = args.resolutions or ([38, 77] if args.fine else [38])
    jitter, seeds = draw_seeds(args)

    def name(r, seed):
        return f"a{r:g}" + ("" if seed is None else f"_seed{seed}")

    def options(r, seed):
        drawn = [] if seed is None else ["--jitter", f"{jitter:g}", "--seed", str(seed)]
        kept = ([] if args.checkpoints is None else
                ["--checkpoint", str(args.checkpoints / f"{name(r, seed)}.npz")])
        return extra + drawn + kept

    draws = {seed: {r: run(demo, r, args.t_end, args.out / name(r, seed), options(r, seed))
                    for r in resolutions} for seed in seeds}
    with closing_output(comm):   # a stop signal waits for the report and the plot
        if comm.rank == 0:
            report(demo, draws, resolutions, args.reference, jitter)
            if any(sim is not None for results in draws.values() for sim, _, _ in results.values()):
                args.out.mkdir(parents=True, exist_ok=True)
                plot(args.out / "front.png", demo, draws, args.reference)
                print(f"wrote {args.out / 'front.png'}", flush=True)
    return draws[seeds[0]] if len(seeds) == 1 else draws


def report(demo, draws: dict, resolutions, reference, jitter: float) -> None:
    """Every run's line and the differences of successive resolutions; with several
    draws, their mean and spread."""
    print("\ndam break against Martin & Moyce (1952):")
    errors = {r: [] for r in resolutions}
    gaps = {pair: [] for pair in zip(resolutions, resolutions[1:])}
    for seed, results in draws.items():
        lead = "" if seed is None else f"seed {seed} (jitter {jitter:g} h): "
        for r, result in results.items():
            print(lead + summary(demo, r, *result, reference))
            if result[0] is not None:
                errors[r].append(demo.front_error(result[0].history, A, reference)[0])
        for coarse, fine in gaps:
            sims = results[coarse][0], results[fine][0]
            if None in sims:
                continue
            mean, largest = resolution_gap(demo, *sims, reference)
            any_mean, any_largest = resolution_gap(demo, *sims, reference, key="front_any")
            gaps[coarse, fine].append(mean)
            print(f"{lead}a/{fine:g} against a/{coarse:g} at the data points: {100 * mean:+.1f} % "
                  f"on average, at most {100 * largest:.1f} % (any mesh particle "
                  f"{100 * any_mean:+.1f} %, {100 * any_largest:.1f} %)")
    if len(draws) < 2:
        return
    print(f"\nover {len(draws)} draws (jitter {jitter:g} h), mean [smallest, largest]:")

    def spread(values, sign=""):
        return (f"{100 * statistics.mean(values):{sign}.1f} % "
                f"[{100 * min(values):{sign}.1f}, {100 * max(values):{sign}.1f}]")

    for r, values in errors.items():
        if values:
            print(f"a/{r:g}: front RMS relative error {spread(values)} ({len(values)} runs)")
    for (coarse, fine), values in gaps.items():
        if values:
            print(f"a/{fine:g} against a/{coarse:g}, mean difference at the data points: "
                  f"{spread(values, '+')} ({len(values)} pairs)")


if __name__ == "__main__":
    abort_on_uncaught_exception()   # an error on one rank ends them all, not a hang
    main()
