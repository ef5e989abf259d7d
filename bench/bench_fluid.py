"""Benchmark of whole PFEM steps on the dam break, on 1 and 2 MPI ranks.

Each case is the collapsing water column of ``demos/dam_break.py`` (a = 0.146 m, the
column against the left wall of a tank, h = a / resolution), run for a fixed number of
steps with dt = 5e-4 s. The first ``--warmup`` steps are left out (form compilation,
first preconditioner set-up); over the others the benchmark reports:

* ms per step and fractional-step iterations per step (``Simulation.history``);
* the share of each phase of the step, as ``Simulation`` times them (max over ranks):
  ``remesh`` (alpha shape and dolfinx mesh), ``assembly`` (vectors, matrices and the
  Schur product), ``solve`` (pressure KSP with its preconditioner's set-up: block Jacobi / ICC(0) by default) and ``rest`` (the other
  fractional-step work, diagnostics, particle removal and insertion; also the sparsity
  patterns and the Step 2 and Step 4 projection vectors, which the solver's assembly
  timer leaves out);
* memory: the peak resident set (``ru_maxrss``, max over ranks) and the growth of the
  current resident set from the first to the last measured step. Every step builds a
  new mesh, so that growth should stay near zero.

The 3-D case is an a x a x 2a column (a jittered lattice) in a 3a x a x 2.5a tank.
Every case and rank count runs in a process of its own, so the peak memory is that
case's own. A case that fails is reported and the others still run; the exit status
is then 1. Usage::

    python bench/bench_fluid.py                    # 1 and 2 ranks, table + JSON
    python bench/bench_fluid.py --quick            # one small case, a few steps
    python bench/bench_fluid.py --cases 2d-3k --t-end 0.3   # time to solution
    python bench/bench_fluid.py --cases 2d-3k --repeat 3    # median of 3 runs, and spread
    mpirun -n 2 python bench/bench_fluid.py --worker out.json --case 2d-5k   # one case, by hand

With ``--t-end`` each case runs from t = 0 to that time with dt from Eq. (33)
(``dt_max`` = 5e-3 s, Courant factor 1, as in the demo) instead of a fixed number of
steps at dt = 5e-4 s, no step is left out, and the table adds the wall time of the
loop: the number a user compares with another code.

With ``--repeat N`` every case and rank count runs N times, interleaved (all cases
once, then again), and the table shows the run of median time with the spread of all
N: one run on a machine whose speed varies by 10-40 % (a virtual one) proves little.

The JSON (``bench/results/fluid.json``) holds every row of the table and, per case,
the measured steps one by one.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from argument_types import cli   # bench/, the script's folder

A = 0.146                     # column width of the dam break [m]
DT = 5e-4
DT_EQ33 = 5e-3                # dt_max of a --t-end run: Eq. (33) sets dt, as in the demo
# name: (dimension, h = A / resolution r): about 1k, 5k and 20k fluid particles in 2-D
# (2 r^2 of them) and 5k in 3-D (2 r^3).
# "2d-3k" is the benchmark case, h = a/38 (2,888 fluid particles).
CASES = {"2d-1k": (2, 22), "2d-3k": (2, 38), "2d-5k": (2, 50), "2d-20k": (2, 100),
         "3d-5k": (3, 14)}
FULL = ["2d-1k", "2d-3k", "2d-5k", "2d-20k", "3d-5k"]
# Measured steps by default: 100 (t up to 0.05 s, the column well into its collapse),
# but 20 in 3-D, where a step takes seconds.
DEFAULT_STEPS = {"3d-5k": 20}
QUICK = ["2d-1k"]
PHASES = ["remesh", "assembly", "solve", "rest"]
PAPER = {"remesh": 30, "assembly": 20, "solve": 40}   # Oñate et al. (2008), Section 4
HISTORY_KEYS = ["ms", "ms_remesh", "ms_assembly", "ms_solve", "iterations", "retries", "dt",
                "fluid_particles", "rss_mb", "peak_rss_mb"]


def _cloud(gdim: int, resolution: float):
    from pfem_dolfinx import ParticleCloud, geometry

    h = A / resolution
    if gdim == 2:
        path = Path(__file__).resolve().parents[1] / "demos" / "dam_break.py"
        spec = importlib.util.spec_from_file_location("dam_break", path)
        demo = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(demo)
        return demo.make_cloud(A, h)
    # As make_cloud: the column starts h from the walls it stands against. Jittered: the
    # mesher copes with the flat tetrahedra of an exact lattice, but after one step the
    # lattice is moved a little and they are slivers above this bench's min_measure
    # (1e-6, the default): the pressure solve of step 2 fails. The 3-D demo drops them
    # with min_measure = 1e-3.
    column = geometry.box([h, h, h], [A, A, 2 * A], h, jitter=0.1, seed=0)
    walls = geometry.tank([3 * A + h, A + h, 2.5 * A], h, layers=2)
    return ParticleCloud.concatenate([column, walls])


def _memory(sim) -> dict:
    """Current and peak resident set [MB], the largest of any rank, an extractor of
    every step (its columns must be the same on every rank)."""
    from mpi4py import MPI

    current = os.sysconf("SC_PAGE_SIZE") * int(Path("/proc/self/statm").read_text().split()[1])
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024   # KiB on Linux
    largest = np.array([current, peak], dtype=float) / 2**20
    sim.comm.Allreduce(MPI.IN_PLACE, largest, op=MPI.MAX)
    return {"rss_mb": float(largest[0]), "peak_rss_mb": float(largest[1])}


def _summary(steps: list[dict]) -> dict:
    """Means and phase shares over the measured steps (shares of the summed time)."""
    total = sum(s["ms"] for s in steps)
    share = {p: 100 * sum(s[f"ms_{p}"] for s in steps) / total for p in PHASES[:3]}
    share["rest"] = 100 - sum(share.values())
    ms = total / len(steps)
    fluid = float(np.mean([s["fluid_particles"] for s in steps]))
    return {"ms_per_step": ms, "iterations_per_step": float(np.mean([s["iterations"] for s in steps])),
            "share": share, "ms_per_1k_particles": 1e3 * ms / fluid,
            "mean_dt": float(np.mean([s["dt"] for s in steps])),
            "retried_steps": sum(s["retries"] > 0 for s in steps),
            "peak_rss_mb": steps[-1]["peak_rss_mb"],
            "rss_first_mb": steps[0]["rss_mb"], "rss_last_mb": steps[-1]["rss_mb"],
            "rss_growth_mb": steps[-1]["rss_mb"] - steps[0]["rss_mb"]}


def worker(out: Path, case: str, warmup: int, steps: int, t_end: float | None = None) -> None:
    """Run one case on every rank of ``MPI.COMM_WORLD``; rank 0 writes the JSON.

    Args:
        out: where the row (or its error) goes.
        case: a key of ``CASES``.
        warmup: steps run first and left out.
        steps: steps measured after them.
        t_end: if given, run from t = 0 to ``t_end`` with dt from Eq. (33) instead, and
            measure every step.
    """
    import dolfinx
    from mpi4py import MPI

    from pfem_dolfinx import Kind, RemeshSettings
    from pfem_dolfinx.fluid import FluidSettings
    from pfem_dolfinx.simulation import Simulation, TimeSettings

    comm = MPI.COMM_WORLD
    gdim, resolution = CASES[case]
    cloud = _cloud(gdim, resolution)
    row = {"case": case, "gdim": gdim, "resolution": resolution, "ranks": comm.size,
           "particles": cloud.n, "fluid_particles": int((cloud.kind == Kind.FLUID).sum()),
           "warmup": warmup, "steps": steps}
    info = {"dolfinx": dolfinx.__version__, "python": platform.python_version(),
            "machine": platform.machine(), "cpus": os.cpu_count(), "dt_max": DT}
    try:
        gravity = (0.0, -9.81) if gdim == 2 else (0.0, 0.0, -9.81)
        sim = Simulation(comm, cloud, FluidSettings(gravity=gravity),
                         RemeshSettings(alpha=1.4, backend="auto"),
                         TimeSettings(dt_max=DT if t_end is None else DT_EQ33, courant=1.0),
                         extractors=[_memory])
        start = time.perf_counter()
        if t_end is None:
            sim.run(1.0, max_steps=warmup + steps, progress_every=0)
        else:
            warmup = 0
            sim.run(t_end, progress_every=0)
            row.update(t_end=t_end, time_to_t_s=time.perf_counter() - start, warmup=0,
                       steps=len(sim.history))
        # Timings and memory are already the max over ranks.
        measured = [{k: r[k] for k in HISTORY_KEYS} for r in sim.history[warmup:]]
        row.update(_summary(measured), history=measured)
    except Exception as err:  # noqa: BLE001  the driver reports it and goes on
        row["error"] = f"{type(err).__name__}: {err} (rank {comm.rank})"
        if comm.size > 1:
            # The other ranks may wait in a collective for ever: write, then end them all.
            _write(out, info, row, comm.rank)
            comm.Abort(1)
    if comm.rank == 0:
        _write(out, info, row, comm.rank)


def _write(out: Path, info: dict, row: dict, rank: int) -> None:
    """Write atomically: two failing ranks may both write the file."""
    tmp = out.with_suffix(f".{rank}.tmp")
    tmp.write_text(json.dumps({"info": info, "row": row}, indent=1))
    os.replace(tmp, out)


def table(rows: list[dict]) -> str:
    """The rows as a fixed-width text table; a failed case gets its error instead."""
    head = (f"{'dim':>3} {'fluid':>6} {'ranks':>5} {'steps':>5} {'ms/step':>8} {'its/step':>8} "
            + " ".join(f"{p + ' %':>10}" for p in PHASES)
            + f" {'ms/1k':>6} {'peak MB':>8} {'growth MB':>9}"
            + (f" {'to t [s]':>9}" if any("time_to_t_s" in r for r in rows) else "")
            + (f" {'spread of repeats':>18}" if any(len(r.get("repeats", [])) > 1 for r in rows) else ""))
    lines = [head, "-" * len(head)]
    for r in rows:
        start = (f"{r['gdim']:>3} {r.get('fluid_particles', '?'):>6} {r['ranks']:>5} "
                 f"{r.get('steps', '?'):>5} ")
        if "error" in r:
            lines.append(start + f"failed: {r['error'].splitlines()[0][:80]}")
            continue
        lines.append(start + f"{r['ms_per_step']:>8.1f} {r['iterations_per_step']:>8.2f} "
                     + " ".join(f"{r['share'][p]:>10.1f}" for p in PHASES)
                     + f" {r['ms_per_1k_particles']:>6.1f} {r['peak_rss_mb']:>8.0f}"
                     f" {r['rss_growth_mb']:>9.1f}"
                     + (f" {r['time_to_t_s']:>9.1f}" if "time_to_t_s" in r else "")
                     + (f" {_spread(r['repeats']):>18}" if len(r.get("repeats", [])) > 1 else ""))
    return "\n".join(lines)


def _measure(row: dict) -> float:
    """What a repeat is ranked by: the time to t_end if run to it, else the ms per step."""
    return row["time_to_t_s"] if "time_to_t_s" in row else row["ms_per_step"]


def _spread(values: list[float]) -> str:
    return f"{min(values):.1f}-{max(values):.1f}"


def median_of_repeats(runs: list[dict]) -> dict:
    """The run of median time among repeats of one case (the lower middle one of an even
    number; a failed run wins: it is news).

    The row gets ``repeats``, the measure of every run in the order they ran (seconds
    to ``t_end``, or ms per step).
    """
    failed = [r for r in runs if "error" in r]
    if failed:
        return failed[0]
    ranked = sorted(runs, key=_measure)
    return {**ranked[(len(ranked) - 1) // 2], "repeats": [_measure(r) for r in runs]}


def _run_case(case: str, ranks: int, warmup: int, steps: int, timeout: float,
              t_end: float | None = None) -> tuple[dict, dict]:
    """One case on ``ranks`` ranks in a fresh process; a crash becomes an error row."""
    gdim, resolution = CASES[case]
    with tempfile.TemporaryDirectory() as tmp:
        part = Path(tmp) / "part.json"
        cmd = [sys.executable, __file__, "--worker", str(part), "--case", case,
               "--warmup", str(warmup), "--steps", str(steps)]
        if t_end is not None:
            cmd += ["--t-end", str(t_end)]
        if ranks > 1:
            cmd = cli.mpirun_prefix(ranks) + cmd
        print(f"running: {' '.join(cmd)}", flush=True)
        start = time.perf_counter()
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout,
                                  env={**os.environ, "OMP_NUM_THREADS": "1"})
            # A worker that caught its error wrote it; otherwise stderr tells.
            error = None if part.exists() else \
                f"exit code {proc.returncode}: {(proc.stderr or proc.stdout).strip()[-2000:]}"
        except subprocess.TimeoutExpired:
            error = f"timed out after {timeout:.0f} s"
        wall = time.perf_counter() - start
        if error:
            return {"case": case, "gdim": gdim, "resolution": resolution, "ranks": ranks,
                    "error": error, "wall_s": wall}, {}
        data = json.loads(part.read_text())
    row = {**data["row"], "wall_s": wall}
    result = row.get("error") or f"{row['ms_per_step']:.1f} ms/step"
    print(f"  {result}  ({wall:.0f} s)", flush=True)
    return row, data["info"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--worker", type=Path, help="run one case under the current MPI world, write JSON here")
    parser.add_argument("--case", choices=list(CASES), help="the case of a worker")
    parser.add_argument("--cases", nargs="+", choices=list(CASES), help="cases to run (default: all)")
    parser.add_argument("--quick", action="store_true", help="the smallest case, a few steps")
    parser.add_argument("--warmup", type=cli.count, default=None, help="steps left out (default 5, quick 2)")
    parser.add_argument("--steps", type=cli.positive_int, default=None,
                        help="measured steps (default 100, 20 in 3-D; quick 3)")
    parser.add_argument("--t-end", type=cli.positive, default=None,
                        help="run each case to this time with dt from Eq. (33) (time to solution)")
    parser.add_argument("--ranks", type=cli.positive_int, nargs="+", default=[1, 2])
    parser.add_argument("--repeat", type=cli.positive_int, default=1,
                        help="runs of every case and rank count, interleaved; the table gives "
                             "the median run and the spread (this machine's speed varies)")
    parser.add_argument("--timeout", type=cli.positive, default=1800, help="seconds per case and rank count")
    parser.add_argument("--out", type=cli.file_path, default=None,
                        help="JSON file (default bench/results/fluid.json, bench/results/fluid_to_t.json with --t-end)")
    args = parser.parse_args()
    warmup = args.warmup if args.warmup is not None else (2 if args.quick else 5)
    if args.out is None:
        args.out = Path(__file__).parent / "results" / (
            "fluid.json" if args.t_end is None else "fluid_to_t.json")
    if args.worker:
        worker(args.worker, args.case, warmup, args.steps or DEFAULT_STEPS.get(args.case, 100),
               args.t_end)
        return

    if args.repeat < 1:
        parser.error(f"--repeat must be at least 1, got {args.repeat}")
    start = time.perf_counter()
    runs, info = {}, {}
    cases = args.cases or (QUICK if args.quick else FULL)
    # Interleaved, so that a slow spell of the machine falls on every case alike.
    for _ in range(args.repeat):
        for case in cases:
            for ranks in args.ranks:
                steps = args.steps or (3 if args.quick else DEFAULT_STEPS.get(case, 100))
                row, case_info = _run_case(case, ranks, warmup, steps, args.timeout, args.t_end)
                runs.setdefault((case, ranks), []).append(row)
                info = case_info or info
    rows = [median_of_repeats(r) for r in runs.values()]
    wall = time.perf_counter() - start
    how = (f"{warmup} warm-up steps left out, dt_max = {DT}" if args.t_end is None else
           f"from t = 0 to {args.t_end:g} s, dt from Eq. (33)")
    print(f"\nPFEM dam break, {how}; phases as shares "
          f"of the step (each the max over ranks); growth: current RSS, last minus first "
          f"measured step; dolfinx {info.get('dolfinx', '?')}, Python {platform.python_version()}, "
          f"{os.cpu_count()} CPUs\n")
    print(table(rows))
    print("\npaper (Oñate et al. 2008, Section 4): " +
          ", ".join(f"{p} {s} %" for p, s in PAPER.items()) + f", rest {100 - sum(PAPER.values())} %")
    done = [r for r in rows if "error" not in r]
    fixed_dt = args.t_end is None
    cut = [r for r in done if r["retried_steps"] or (fixed_dt and abs(r["mean_dt"] - DT) > 1e-3 * DT)]
    if done and not cut:
        print(f"every measured step took dt = {DT:g}, none was retried" if fixed_dt else
              f"dt from Eq. (33) (dt_max {DT_EQ33:g}), no step was retried")
    for r in cut:
        print(f"{r['case']} on {r['ranks']} rank(s): {r['retried_steps']} step(s) retried, "
              f"mean dt {r['mean_dt']:.3g}")
    failed = [r for r in rows if "error" in r]
    for r in failed:
        print(f"\n{r['case']} on {r['ranks']} rank(s) failed:\n{r['error']}")
    print(f"\ntotal {wall:.0f} s")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"info": info, "paper_share": PAPER, "wall_s": wall, "rows": rows},
                                   indent=1))
    print(f"wrote {args.out}")
    # Every case ran and is reported; the exit status still tells CI that one failed.
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
