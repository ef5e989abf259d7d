"""Every demo runs, coarse and short, on the ranks pytest runs on (1, and 2 under mpirun)."""

import csv
import os
import importlib.util
import warnings
from types import SimpleNamespace
from pathlib import Path

import numpy as np
import pytest

from pfem_dolfinx import Kind
from pfem_dolfinx.mesher import FlatSimplexWarning

DEMOS = sorted((Path(__file__).parents[1] / "demos").glob("*.py"))


def _load(path):
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("path", DEMOS, ids=[p.stem for p in DEMOS])
def test_demo_runs_and_writes_its_output(path, shared_tmp, comm):
    out = shared_tmp / path.stem
    with warnings.catch_warnings():
        if path.stem == "column_3d":
            # Its exact lattice, once moved, makes slivers at the walls: the demo says
            # it warns, and that warning is not news in a test log.
            warnings.simplefilter("ignore", FlatSimplexWarning)
        _load(path).main(["--ci", "--out", str(out)])
    comm.barrier()
    assert list(out.glob("*.pvd")), "no ParaView file"
    assert list(out.glob("*.png")), "no PNG snapshot"


BAD_ARGUMENTS = {"dam_break": ["--resolution", "0"], "falling_square": ["--sizes", "0.05", "-1"],
                 "column_3d": ["--t-end", "nan"], "water_column": ["--steps", "0"]}


@pytest.mark.parametrize("path", DEMOS, ids=[p.stem for p in DEMOS])
def test_a_demo_refuses_a_bad_argument_by_its_name(path, shared_tmp, capsys):
    bad = BAD_ARGUMENTS[path.stem]
    with pytest.raises(SystemExit) as stop:
        _load(path).main(bad + ["--out", str(shared_tmp / "never")])
    assert stop.value.code == 2   # argparse's usage error, before any work
    assert f"argument {bad[0]}: must be" in capsys.readouterr().err
    assert not (shared_tmp / "never").exists()


@pytest.mark.parametrize("bad", [["--wall-refinement", "5"], ["--wall-refinement", "0.05"],
                                 ["--seed", "-3"], ["--length", "0.5"]])
def test_the_dam_break_demo_refuses_its_other_bad_options_by_name(bad, shared_tmp, capsys):
    # They ended in tracebacks from RemeshSettings, geometry.box and the cloud's checks.
    demo = _load(DEMOS[[p.stem for p in DEMOS].index("dam_break")])
    with pytest.raises(SystemExit) as stop:
        demo.main(bad + ["--out", str(shared_tmp / "never")])
    assert stop.value.code == 2
    assert f"argument {bad[0]}: must be" in capsys.readouterr().err
    assert not (shared_tmp / "never").exists()


def test_draw_options_give_one_lattice_run_one_jittered_run_or_n_draws():
    import argparse

    from pfem_dolfinx.cli import add_draw_options, draw_seeds

    parser = argparse.ArgumentParser()
    add_draw_options(parser, "size", "square")
    assert draw_seeds(parser.parse_args([])) == (0.0, [None])
    assert draw_seeds(parser.parse_args(["--jitter", "0.1"])) == (0.1, [1])
    assert draw_seeds(parser.parse_args(["--seeds", "3"])) == (0.02, [1, 2, 3])
    for bad in (["--seeds", "0"], ["--jitter", "1"], ["--jitter", "0.5"], ["--jitter", "-0.1"]):
        with pytest.raises(SystemExit):
            parser.parse_args(bad)


def test_dam_break_demo_runs_with_wall_refinement(shared_tmp, comm):
    demo = _load(DEMOS[[p.stem for p in DEMOS].index("dam_break")])
    sim = demo.main(["--ci", "--wall-refinement", "0.5", "--out", str(shared_tmp / "db_refined")])
    fluid = sim.history[-1]["fluid_particles"]
    assert fluid > sim.history[0]["fluid_particles"]      # the band was filled
    assert sim.remesh.wall_refinement == 0.5
    assert max(abs(r["volume_drift"]) for r in sim.history) < 0.01


def test_water_column_only_isolated_droplets_fly(shared_tmp, comm):
    demo = _load(DEMOS[[p.stem for p in DEMOS].index("water_column")])
    cloud = demo.main(["--ci", "--out", str(shared_tmp / "wc")])
    start = demo.make_cloud(0.146, 0.146 / 12)
    moved = np.linalg.norm(cloud.x - start.x, axis=1) > 0
    # No fluid solver yet: only droplets isolated by the alpha shape move, thrown
    # leftwards and slowed upwards by gravity.
    droplets = np.arange(start.n - 6, start.n)
    assert moved.any() and set(np.flatnonzero(moved)) <= set(droplets.tolist())
    assert (cloud.x[moved, 0] < start.x[moved, 0]).all()
    assert (cloud.v[moved, 1] < start.v[moved, 1] - 9.81 * 5e-3 * 0.99).all()


def test_dam_break_front_is_the_surge_not_a_droplet_landed_ahead():
    from pfem_dolfinx import Kind, ParticleCloud, geometry

    demo = _load(DEMOS[[p.stem for p in DEMOS].index("dam_break")])
    a = 0.146
    h = a / 10
    surge = geometry.box([h, h], [2 * a, 0.3 * a], h)
    # On the floor 3 h ahead of the surge: the mesh joins it to the floor's wall
    # particles, but it is not the surge.
    droplet = ParticleCloud([[2 * a + 3 * h, h]], h)
    walls = geometry.tank([4 * a, a], h, layers=2)
    cloud = ParticleCloud.concatenate([surge, droplet, walls])
    sim = SimpleNamespace(cloud=cloud, flying=np.zeros(cloud.n, dtype=bool))
    row = demo.front_and_column(a, h)(sim)
    fluid_x = cloud.x[cloud.kind == Kind.FLUID, 0]
    assert row["front_any"] == pytest.approx(fluid_x.max())
    assert row["front"] == pytest.approx(surge.x[:, 0].max())


def test_front_validation_compares_successive_resolutions(shared_tmp, comm):
    path = Path(__file__).parents[1] / "validation" / "dam_break_front.py"
    validation = _load(path)
    # A table of the experiment's form (six lines of header): the clone CI tests has no
    # ../shared, and the numbers here need not be the experiment's.
    reference = shared_tmp / "front_reference.csv"
    if comm.rank == 0:
        reference.write_text("#\n#\n#\n#\n#\nT,Z\n0.41,1.11\n0.84,1.22\n1.19,1.44\n")
    comm.barrier()
    results = validation.main(["--resolutions", "10", "20", "--t-end", "0.1",
                               "--reference", str(reference),
                               "--out", str(shared_tmp / "front_validation"),
                               "--checkpoints", str(shared_tmp / "front_checkpoints")])
    assert sorted(results) == [10, 20] and all(sim is not None for sim, _, _ in results.values())
    comm.barrier()
    assert [p.name for p in sorted((shared_tmp / "front_checkpoints").glob("*.npz"))] == \
        ["a10.npz", "a20.npz"]
    # A run 2 % ahead of another at every time is 2 % ahead on average and at most.
    demo = validation.load_demo()
    coarse = [{"t": t, "front": 0.146 * (1 + 3 * t)} for t in np.linspace(0, 0.3, 31)]
    fine = [dict(row, front=1.02 * row["front"]) for row in coarse]
    mean, largest = validation.resolution_gap(demo, SimpleNamespace(history=coarse),
                                              SimpleNamespace(history=fine), reference)
    assert mean == pytest.approx(0.02) and largest == pytest.approx(0.02)
    with pytest.raises(SystemExit, match="reference data .* is not there"):
        validation.main(["--reference", str(shared_tmp / "missing.csv")])


def test_front_validation_draws_jittered_runs_and_reports_their_spread(shared_tmp, comm, capsys):
    validation = _load(Path(__file__).parents[1] / "validation" / "dam_break_front.py")
    reference = shared_tmp / "front_reference.csv"
    if comm.rank == 0:
        reference.write_text("#\n#\n#\n#\n#\nT,Z\n0.41,1.11\n0.84,1.22\n")
    comm.barrier()
    draws = validation.main(["--resolutions", "10", "20", "--t-end", "0.04", "--seeds", "2",
                             "--reference", str(reference), "--out", str(shared_tmp / "draws")])
    assert sorted(draws) == [1, 2]
    assert all(sorted(results) == [10, 20] for results in draws.values())
    # Each draw is the same case: as many particles (that the column itself moves is
    # test_dam_break_cloud_jitter_moves_the_column_only).
    first, second = (draws[seed][10][0] for seed in (1, 2))
    assert first.history[0]["fluid_particles"] == second.history[0]["fluid_particles"]
    if comm.rank == 0:
        out = capsys.readouterr().out
        assert "seed 1 (jitter 0.02 h)" in out and "seed 2 (jitter 0.02 h)" in out
        assert "over 2 draws (jitter 0.02 h)" in out
        assert "a/20 against a/10, mean difference at the data points" in out


def test_dam_break_cloud_jitter_moves_the_column_only():
    demo = _load(Path(__file__).parents[1] / "demos" / "dam_break.py")
    a, h = 0.146, 0.146 / 10
    lattice, jittered = demo.make_cloud(a, h), demo.make_cloud(a, h, jitter=0.02, seed=3)
    fluid = lattice.kind == Kind.FLUID
    assert (jittered.kind == lattice.kind).all()
    moved = np.abs(jittered.x - lattice.x).max(axis=1)
    assert moved[fluid].max() <= 0.02 * h and moved[fluid].min() > 0
    assert (moved[~fluid] == 0).all()
    assert np.array_equal(demo.make_cloud(a, h, jitter=0.02, seed=3).x, jittered.x)


def test_falling_square_validation_counts_single_node_peaks():
    validation = _load(Path(__file__).parents[1] / "validation" / "falling_square_volume.py")
    rows = [{"p_max_over_neighbours": r, "p_max": p}
            for r, p in [(0.9, 100.0), (1.6, 900.0), (1.5, 300.0), (3.0, 2500.0)]]
    assert validation.pressure_peaks(SimpleNamespace(history=rows)) == (2, 2500.0)
    # In free fall every pressure is rounding, and one of it alone is no peak.
    rows.append({"p_max_over_neighbours": 40.0, "p_max": 2e-13})
    assert validation.pressure_peaks(SimpleNamespace(history=rows)) == (3, 2500.0)
    floor = validation.noise_floor(0.05, validation.load_demo())
    assert 1.0 < floor < 10.0
    assert validation.pressure_peaks(SimpleNamespace(history=rows), floor=floor) == (2, 2500.0)


def test_falling_square_validation_draws_jittered_squares(shared_tmp, comm, capsys):
    validation = _load(Path(__file__).parents[1] / "validation" / "falling_square_volume.py")
    out = shared_tmp / "square_draws"
    draws = validation.main(["--sizes", "0.05", "--t-end", "0.03", "--seeds", "2",
                             "--out", str(out)])
    assert sorted(draws) == [1, 2] and all(list(runs) == [0.05] for runs in draws.values())
    first, second = (draws[seed][0.05][0] for seed in (1, 2))
    assert first.cloud.n == second.cloud.n
    comm.barrier()
    # Each draw writes its own files.
    assert {p.name for p in out.glob("*.csv")} == {"falling_square_h50mm_seed1_diagnostics.csv",
                                                    "falling_square_h50mm_seed2_diagnostics.csv"}
    if comm.rank == 0:
        printed = capsys.readouterr().out
        assert "seed 2 (jitter 0.02 h): h = 0.05" in printed
        assert "over 2 draws (jitter 0.02 h)" in printed and "single-node peak steps" in printed


def test_falling_square_jitter_moves_the_square_only():
    demo = _load(Path(__file__).parents[1] / "demos" / "falling_square.py")
    lattice, jittered = demo.make_cloud(0.05), demo.make_cloud(0.05, jitter=0.02, seed=2)
    fluid = lattice.kind == Kind.FLUID
    moved = np.abs(jittered.x - lattice.x).max(axis=1)
    assert moved[fluid].max() <= 0.02 * 0.05 and moved[fluid].min() > 0
    assert (moved[~fluid] == 0).all()


def test_dam_break_demo_continued_from_its_checkpoint_keeps_the_whole_run(shared_tmp, comm):
    demo = _load(DEMOS[[p.stem for p in DEMOS].index("dam_break")])
    out, checkpoint = shared_tmp / "db_continued", shared_tmp / "db_continued.npz"
    common = ["--resolution", "10", "--out", str(out), "--checkpoint", str(checkpoint)]
    demo.main(common + ["--t-end", "0.03"])
    second = demo.main(common + ["--t-end", "0.06"])
    comm.barrier()
    with open(out / "dam_break_diagnostics.csv", newline="") as f:
        rows = [{key: float(value) for key, value in row.items()} for row in csv.DictReader(f)]
    # One row for every step of both parts, in order, none twice.
    assert [int(r["step"]) for r in rows] == list(range(1, second.step_count + 1))
    assert rows[-1]["t"] == pytest.approx(0.06)
    # The restored history is the whole run's too, the same as the CSV's.
    assert [r["step"] for r in second.history] == list(range(1, second.step_count + 1))
    assert second.history[-1]["front"] == rows[-1]["front"]


def test_the_dam_break_demo_plots_a_run_its_checkpoint_had_ended(shared_tmp, comm, capsys):
    """A run stopped in its last step ends with its checkpoint and without its plot:
    the same command again has nothing to run, and plots the checkpoint's history."""
    demo = _load(DEMOS[[p.stem for p in DEMOS].index("dam_break")])
    out, checkpoint = shared_tmp / "db_ended", shared_tmp / "db_ended.npz"
    common = ["--resolution", "10", "--t-end", "0.02", "--out", str(out),
              "--checkpoint", str(checkpoint)]
    first = demo.main(common)
    comm.barrier()
    if comm.rank == 0:
        (out / "front.png").unlink()
    capsys.readouterr()
    again = demo.main(common)
    comm.barrier()
    assert again.step_count == first.step_count
    if comm.rank == 0:
        said = capsys.readouterr().out
        assert f"nothing to run: t = 0.0200 s is already at --t-end 0.02; the checkpoint's " \
               f"{first.step_count} steps: front RMS error" in said
        assert (out / "front.png").stat().st_size > 0


def test_a_stop_signal_during_the_dam_break_plot_waits_for_it(shared_tmp, comm, monkeypatch):
    """SIGUSR1 (mpirun forwards it to every rank) that comes while the demo plots: the
    plot is written whole, then the demo stops with SIGUSR1's code."""
    import signal

    demo = _load(DEMOS[[p.stem for p in DEMOS].index("dam_break")])
    plot_front = demo.plot_front

    def signalled(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGUSR1)
        return plot_front(*args, **kwargs)

    monkeypatch.setattr(demo, "plot_front", signalled)
    out = shared_tmp / "db_signalled"
    before = signal.signal(signal.SIGUSR1, signal.SIG_DFL)
    try:
        with pytest.raises(SystemExit) as stop:
            demo.main(["--ci", "--out", str(out)])
    finally:
        signal.signal(signal.SIGUSR1, before)
    assert stop.value.code == 128 + signal.SIGUSR1
    if comm.rank == 0:
        assert (out / "front.png").stat().st_size > 0
        assert not list(out.glob(".front.png*"))


def test_falling_square_demo_goes_on_from_its_checkpoints(shared_tmp, comm, capsys):
    demo = _load(DEMOS[[p.stem for p in DEMOS].index("falling_square")])
    out, folder = shared_tmp / "fs_continued", shared_tmp / "fs_checkpoints"
    common = ["--sizes", "0.05", "--out", str(out), "--checkpoints", str(folder)]
    first = demo.main(common + ["--t-end", "0.02"])[0.05]
    second = demo.main(common + ["--t-end", "0.04"])[0.05]
    comm.barrier()
    assert second.step_count > first.step_count and second.t == pytest.approx(0.04)
    assert [r["step"] for r in second.history] == list(range(1, second.step_count + 1))
    assert (folder / "falling_square_h50mm.npz").exists()
    assert demo.largest_drift(second) >= demo.largest_drift(first)
    # Run again to the same end: nothing to run, said so (it reported a run of 0 s).
    capsys.readouterr()
    third = demo.main(common + ["--t-end", "0.04"])[0.05]
    assert third.step_count == second.step_count
    if comm.rank == 0:
        assert "nothing to run: t = 0.0400 s is already at t_end 0.04" in capsys.readouterr().out


def test_column_3d_demo_goes_on_from_its_checkpoint(shared_tmp, comm, capsys):
    demo = _load(DEMOS[[p.stem for p in DEMOS].index("column_3d")])
    out, checkpoint = shared_tmp / "c3_continued", shared_tmp / "c3_continued.npz"
    common = ["--out", str(out), "--checkpoint", str(checkpoint)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FlatSimplexWarning)
        first = demo.main(common + ["--t-end", "0.01"])
        second = demo.main(common + ["--t-end", "0.02"])
    comm.barrier()
    assert second.step_count > first.step_count and second.t == pytest.approx(0.02)
    assert [r["step"] for r in second.history] == list(range(1, second.step_count + 1))
    capsys.readouterr()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FlatSimplexWarning)
        third = demo.main(common + ["--t-end", "0.02"])
    assert third.step_count == second.step_count
    if comm.rank == 0:
        assert "nothing to run: t = 0.0200 s is already at --t-end 0.02" in capsys.readouterr().out


def _script(folder: str, stem: str):
    return _load(Path(__file__).parents[1] / folder / f"{stem}.py")


@pytest.mark.parametrize("folder, stem, bad", [
    ("demos", "dam_break", ["--checkpoint", "{afile}/run.npz"]),
    ("demos", "dam_break", ["--out", "{afile}/out"]),
    ("demos", "dam_break", ["--reference", "{afile}"]),
    ("demos", "falling_square", ["--checkpoints", "{afile}"]),
    ("demos", "column_3d", ["--h", "0.5"]),
    ("demos", "water_column", ["--alpha", "20"]),
    ("validation", "dam_break_front", ["--reference", "{afile}"]),
    ("validation", "falling_square_volume", ["--checkpoints", "{afile}/ck"]),
    ("demos", "dam_break", ["--out", "{dangling}"]),
])
def test_scripts_refuse_paths_and_ranges_by_name_before_any_work(folder, stem, bad, shared_tmp,
                                                                 comm, capsys):
    # Each failed late before: a FileExistsError at the first checkpoint (100 steps in),
    # an IndexError after every run (a reference that is no table), or a ValueError from
    # RemeshSettings or geometry.box that named no option.
    afile, dangling = shared_tmp / "afile", shared_tmp / "dangling"
    if comm.rank == 0:
        afile.write_text("")
        if not dangling.is_symlink():
            dangling.symlink_to(shared_tmp / "nothing")   # a link to nothing
    comm.barrier()
    argv = [arg.format(afile=afile, dangling=dangling) for arg in bad]
    with pytest.raises(SystemExit) as stop:
        _script(folder, stem).main(argv + (["--out", str(shared_tmp / "never")]
                                           if "--out" not in argv else []))
    assert stop.value.code == 2
    assert f"argument {bad[0]}: " in capsys.readouterr().err
    assert not (shared_tmp / "never").exists()


def test_a_benchmark_refuses_a_bad_warmup_and_an_output_inside_a_file(tmp_path, comm):
    # --warmup -1 measured one step of three and recorded warmup -1; an --out inside a
    # file failed after the whole benchmark had run, and its JSON was lost.
    import subprocess
    import sys

    if comm.size > 1:
        pytest.skip("starts the benchmark's driver itself: run from the 1-rank pytest")
    (tmp_path / "afile").write_text("")
    bench = Path(__file__).parents[1] / "bench"
    for script, bad in (("bench_fluid.py", ["--warmup", "-1"]),
                        ("bench_fluid.py", ["--out", str(tmp_path / "afile" / "x.json")]),
                        ("bench_remesh.py", ["--out", str(tmp_path / "afile" / "x.json")])):
        done = subprocess.run([sys.executable, str(bench / script), "--quick", *bad],
                              capture_output=True, text=True, timeout=60)
        assert done.returncode == 2, done.stderr
        assert f"argument {bad[0]}: " in done.stderr


def test_the_front_validation_takes_the_cost_from_the_whole_history():
    # After a restart it divided this call's wall time by every step: half the cost.
    validation = _script("validation", "dam_break_front")
    demo = validation.load_demo()
    history = [{"t": 0.01 * k, "front": 0.146, "front_any": 0.146, "volume_drift": 0.0,
                "fluid_particles": 100, "ms": 80.0} for k in range(1, 11)]
    sim = SimpleNamespace(history=history, step_count=10, t=0.1)
    reference = SimpleNamespace()   # not read: front_error is replaced below
    demo.front_error = lambda *args, **kwargs: (0.1, None, None, None)
    line = validation.summary(demo, 38, sim, 0.4, "", reference)
    assert "10 steps to t = 0.100 s in 1 s (80 ms/step)" in line
