"""The benchmark's own logic (its runs are measured by hand and smoke-run in CI)."""

import importlib.util
import sys
from pathlib import Path

SCRIPT = Path(__file__).parents[1] / "bench" / "bench_fluid.py"


def _load():
    # As when it runs as a script: its folder first on the path (its argument_types).
    if str(SCRIPT.parent) not in sys.path:
        sys.path.insert(0, str(SCRIPT.parent))
    spec = importlib.util.spec_from_file_location("bench_fluid", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _row(ms, **extra):
    return {"gdim": 2, "fluid_particles": 2888, "ranks": 1, "steps": 100, "ms_per_step": ms,
            "iterations_per_step": 2.7, "share": {"remesh": 25.0, "assembly": 38.0, "solve": 12.0,
                                                  "rest": 25.0},
            "ms_per_1k_particles": ms / 2.888, "peak_rss_mb": 120.0, "rss_growth_mb": 1.0, **extra}


def test_repeats_report_the_median_run_and_the_spread():
    bench = _load()
    row = bench.median_of_repeats([_row(57.0), _row(50.0), _row(64.0)])
    assert row["ms_per_step"] == 57.0 and row["repeats"] == [57.0, 50.0, 64.0]
    assert "50.0-64.0" in bench.table([row])
    timed = bench.median_of_repeats([_row(50.0, time_to_t_s=15.0), _row(60.0, time_to_t_s=14.0)])
    assert timed["time_to_t_s"] == 14.0          # ranked by the time to t_end when run to it


def test_a_failed_repeat_is_the_row_reported():
    bench = _load()
    failed = {"case": "2d-3k", "gdim": 2, "resolution": 38, "ranks": 1, "error": "timed out"}
    assert bench.median_of_repeats([_row(50.0), failed]) is failed


def test_the_launcher_gives_open_mpi_its_flags_and_mpich_none(monkeypatch):
    from pfem_dolfinx import cli

    monkeypatch.delenv("MPIRUN", raising=False)
    open_mpi = "mpirun (Open MPI) 4.1.4\n\nReport bugs to http://www.open-mpi.org/community/help/"
    mpich = "HYDRA build details:\n    Version:                                 4.1"
    assert cli.mpirun_prefix(2, open_mpi) == ["mpirun", "--allow-run-as-root",
                                              "--oversubscribe", "-n", "2"]
    assert cli.mpirun_prefix(3, mpich) == ["mpirun", "-n", "3"]
    # What this machine's mpirun is, asked: the flags only with Open MPI.
    asked = cli.mpirun_prefix(2)
    assert asked[0] == "mpirun" and asked[-2:] == ["-n", "2"]
    monkeypatch.setenv("MPIRUN", "mpiexec --bind-to none")
    assert cli.mpirun_prefix(2, open_mpi) == ["mpiexec", "--bind-to", "none", "-n", "2"]
