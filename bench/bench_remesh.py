"""Benchmark of the PFEM remesh, phase by phase, on 1 and 2 MPI ranks.

One remesh is everything between a particle cloud and P1 spaces with particle maps:

* ``delaunay``     Delaunay of the whole cloud on rank 0 (Qhull, or Triangle in 2-D);
* ``alpha``        alpha-shape filter, boundary facets, free surface, isolated particles;
* ``create_mesh``  dolfinx mesh from the cells (partitioning and distribution included);
* ``spaces``       the scalar and vector P1 spaces;
* ``maps``         particle <-> dof maps (and the node numbering before create_mesh).

Clouds are jittered lattices filling a square (cube) plus a tank of wall particles.
Each case is remeshed ``--repeat`` times after one warm-up; the median of the slowest
rank is reported. Usage::

    python bench/bench_remesh.py                  # 1 and 2 ranks, table + JSON
    python bench/bench_remesh.py --quick          # small sizes only
    mpirun -n 2 python bench/bench_remesh.py --worker out.json   # one rank count

The JSON (``bench/results/remesh.json``) holds every phase in ms for every case.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from argument_types import cli   # bench/, the script's folder

SIZES = {2: [1_000, 5_000, 20_000, 50_000], 3: [1_000, 5_000, 20_000]}
QUICK = {2: [1_000, 5_000], 3: [1_000]}
PHASES = ["delaunay", "alpha", "create_mesh", "spaces", "maps"]


def _cloud(gdim: int, n: int):
    from pfem_dolfinx import ParticleCloud, geometry

    side = n ** (1.0 / gdim)
    h = 1.0 / side
    fluid = geometry.box(np.full(gdim, h), np.ones(gdim), h, jitter=0.1, seed=0)
    walls = geometry.tank(np.full(gdim, 1.0 + h), h)
    return ParticleCloud.concatenate([fluid, walls])


def _remesh_once(comm, cloud, settings):
    from pfem_dolfinx import create_fem_mesh
    from pfem_dolfinx.mesher import delaunay, filter_simplices

    times = dict.fromkeys(PHASES, 0.0)
    shape = None
    if comm.rank == 0:
        start = time.perf_counter()
        simplices, neighbors = delaunay(cloud.x, settings.backend)
        times["delaunay"] = time.perf_counter() - start
        start = time.perf_counter()
        shape = filter_simplices(cloud, simplices, neighbors, settings)
        times["alpha"] = time.perf_counter() - start
    comm.barrier()
    fem = create_fem_mesh(comm, cloud, shape, timings=times)
    del fem
    return times


def worker(out: Path, sizes: dict, repeat: int, backends: list[str]) -> None:
    import dolfinx
    from mpi4py import MPI

    from pfem_dolfinx import RemeshSettings

    comm = MPI.COMM_WORLD
    rows = []
    for gdim, counts in sizes.items():
        for n in counts:
            cloud = _cloud(gdim, n)
            for backend in (backends if gdim == 2 else ["qhull"]):
                settings = RemeshSettings(backend=backend)
                _remesh_once(comm, cloud, settings)  # warm-up: JIT, caches
                samples = []
                for _ in range(repeat):
                    local = _remesh_once(comm, cloud, settings)
                    samples.append({k: comm.allreduce(v, op=MPI.MAX) for k, v in local.items()})
                median = {k: 1e3 * float(np.median([s[k] for s in samples])) for k in PHASES}
                total = sum(median.values())
                rows.append({"gdim": gdim, "particles": cloud.n, "backend": backend,
                             "ranks": comm.size, "ms": median, "total_ms": total,
                             "us_per_particle": 1e3 * total / cloud.n})
                if comm.rank == 0:
                    print(f"  {comm.size} rank(s) {gdim}-D {cloud.n:>6} particles {backend:>8}: "
                          f"{total:8.1f} ms", flush=True)
    if comm.rank == 0:
        info = {"dolfinx": dolfinx.__version__, "python": platform.python_version(),
                "machine": platform.machine(), "cpus": os.cpu_count()}
        out.write_text(json.dumps({"info": info, "rows": rows}, indent=1))


def table(rows: list[dict]) -> str:
    head = (f"{'dim':>3} {'particles':>9} {'backend':>8} {'ranks':>5} "
            + " ".join(f"{p:>11}" for p in PHASES) + f" {'total ms':>9} {'us/particle':>11}")
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(f"{r['gdim']:>3} {r['particles']:>9} {r['backend']:>8} {r['ranks']:>5} "
                     + " ".join(f"{r['ms'][p]:>11.1f}" for p in PHASES)
                     + f" {r['total_ms']:>9.1f} {r['us_per_particle']:>11.2f}")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--worker", type=Path, help="run under the current MPI world, write JSON here")
    parser.add_argument("--quick", action="store_true", help="small sizes only")
    parser.add_argument("--repeat", type=cli.positive_int, default=5)
    parser.add_argument("--ranks", type=cli.positive_int, nargs="+", default=[1, 2])
    parser.add_argument("--out", type=cli.file_path, default=Path(__file__).parent / "results" / "remesh.json")
    args = parser.parse_args()
    sizes = QUICK if args.quick else SIZES
    try:
        import triangle  # noqa: F401
        backends = ["qhull", "triangle"]
    except ImportError:
        backends = ["qhull"]
    if args.worker:
        worker(args.worker, sizes, args.repeat, backends)
        return

    rows, info = [], None
    for ranks in args.ranks:
        with tempfile.TemporaryDirectory() as tmp:
            part = Path(tmp) / "part.json"
            cmd = [sys.executable, __file__, "--worker", str(part), "--repeat", str(args.repeat)]
            cmd += ["--quick"] if args.quick else []
            if ranks > 1:
                cmd = cli.mpirun_prefix(ranks) + cmd
            print(f"running: {' '.join(cmd)}", flush=True)
            subprocess.run(cmd, check=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
            data = json.loads(part.read_text())
            rows += data["rows"]
            info = data["info"]
    rows.sort(key=lambda r: (r["gdim"], r["particles"], r["backend"], r["ranks"]))
    print(f"\nremesh phases, median ms (slowest rank), dolfinx {info['dolfinx']}, "
          f"Python {info['python']}, {info['cpus']} CPUs\n")
    print(table(rows))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"info": info, "rows": rows}, indent=1))
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
