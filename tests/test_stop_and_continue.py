"""A run stopped with Ctrl-C, SIGTERM or SIGUSR1, and continued from its checkpoint: the state
and every output file are those of a run that was never stopped."""

import csv
import xml.etree.ElementTree as ET
import os
import re
import signal
import time

import numpy as np
import pytest

from pfem_dolfinx import ParticleCloud, RemeshSettings, geometry, interrupt
from pfem_dolfinx.fluid import FluidSettings
from pfem_dolfinx.interrupt import REPEAT_WINDOW
from pfem_dolfinx.simulation import Simulation, TimeSettings

# Wall-clock columns differ from run to run; everything else must not.
TIMING = {"ms", "ms_remesh", "ms_assembly", "ms_solve"}


def _cloud(h=0.04):
    fluid = geometry.box([h, h], [0.16, 0.24], h)
    return ParticleCloud.concatenate([fluid, geometry.tank([0.5 + h, 0.4], h, layers=2)])


def _simulation(comm, extractors=()):
    return Simulation(comm, _cloud(), FluidSettings(), RemeshSettings(),
                      TimeSettings(dt_max=4e-3, courant=1.0), extractors=list(extractors))


@pytest.fixture
def handlers():
    """Python's own handlers for the test (a CI shell may start it with SIGINT
    ignored), and the caller's back after it."""
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGUSR1)}
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGUSR1, signal.SIG_DFL)
    yield
    for signum, handler in before.items():
        signal.signal(signum, handler)


def _signal_at(step: int, signum, times: int = 1, ranks=(0,), pause: float = 0.0):
    """An extractor that sends ``signum`` to this process after ``step`` (on ``ranks``),
    ``times`` times, ``pause`` seconds apart."""
    def send(sim):
        if sim.step_count == step and sim.comm.rank in ranks:
            for k in range(times):
                if k:
                    time.sleep(pause)
                os.kill(os.getpid(), signum)
        return {}
    return send


def _continued_and_whole(comm, path, more: int, total: int):
    """The run continued from ``path`` for ``more`` steps, and one of ``total`` steps
    never stopped, checked to be at the same time with the same particles."""
    whole = _simulation(comm)
    whole.run(np.inf, max_steps=total, progress_every=0)
    again = _simulation(comm)
    again.restore(path)
    again.run(np.inf, max_steps=more, progress_every=0)
    assert again.t == whole.t and np.array_equal(again.cloud.x, whole.cloud.x)
    return again, whole


@pytest.mark.parametrize("signum, raised", [(signal.SIGINT, KeyboardInterrupt),
                                            (signal.SIGTERM, SystemExit),
                                            (signal.SIGUSR1, SystemExit)])
def test_a_signal_stops_every_rank_at_the_end_of_the_step_with_a_checkpoint(
        comm, shared_tmp, handlers, signum, raised):
    # Only rank 0 gets the signal: the ranks agree at the step's end and stop together.
    path = shared_tmp / f"stopped_{signum}.npz"
    sim = _simulation(comm, [_signal_at(3, signum)])
    lines = []
    with pytest.raises(raised) as stop:
        sim.run(1.0, progress_every=0, checkpoint_every=100, checkpoint_path=path,
                log=lambda line, flush=False: lines.append(line))
    if raised is SystemExit:
        assert stop.value.code == 128 + signum
    assert sim.step_count == 3
    comm.barrier()
    with np.load(path) as data:
        assert int(data["step"]) == 3 and float(data["t"]) == sim.t
    if comm.rank == 0:
        assert lines[-1].startswith(f"stopped by {signal.Signals(signum).name} after step 3")
        assert lines[-1].endswith(f"continue from {path}")
    # The handlers are the caller's again.
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL
    assert signal.getsignal(signal.SIGUSR1) == signal.SIG_DFL
    # And the run continues from the checkpoint as if it had not stopped.
    again, whole = _continued_and_whole(comm, path, 3, 6)
    # Its history is the whole run's: the checkpoint holds the rows before it.
    untimed = [[{k: v for k, v in r.items() if k not in TIMING} for r in sim_.history]
               for sim_ in (again, whole)]
    assert untimed[0] == untimed[1]


def test_a_second_signal_stops_at_once(comm, shared_tmp, handlers):
    path = shared_tmp / "twice.npz"
    sim = _simulation(comm, [_signal_at(3, signal.SIGINT, times=2, ranks=range(comm.size),
                                        pause=2 * REPEAT_WINDOW)])
    with pytest.raises(KeyboardInterrupt):
        sim.run(1.0, progress_every=0, checkpoint_path=path)
    comm.barrier()
    # No periodic checkpoint: the first signal wrote that of step 2, the last whole
    # one, before the second cut step 3 short.
    with np.load(path) as data:
        assert int(data["step"]) == 2
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


@pytest.mark.parametrize("signum", [signal.SIGUSR1, signal.SIGTERM])
def test_one_signal_delivered_twice_still_stops_at_the_end_of_the_step(
        comm, shared_tmp, handlers, signum):
    # `pkill -USR1 -f dam_break.py` (the README's) matched mpirun as well as the ranks,
    # and mpirun forwarded it: each rank got it twice, took the second for "stop at
    # once" and died without its checkpoint.
    path = shared_tmp / f"twice_at_once_{signum}.npz"
    sim = _simulation(comm, [_signal_at(3, signum, times=2, ranks=range(comm.size))])
    with pytest.raises(SystemExit) as stop:
        sim.run(1.0, progress_every=0, checkpoint_every=100, checkpoint_path=path)
    assert stop.value.code == 128 + signum
    assert sim.step_count == 3
    comm.barrier()
    with np.load(path) as data:
        assert int(data["step"]) == 3


def test_a_signal_writes_the_last_whole_step_at_once_in_case_the_step_cannot_end(
        comm, shared_tmp, handlers):
    # As mpirun's SIGTERM, which it follows with SIGKILL 0.5-2 s later: what is on disk
    # while the step goes on must already be a checkpoint to continue from.
    path, early = shared_tmp / "at_once.npz", shared_tmp / "at_once_early.npz"
    seen = []

    def look(sim):
        if sim.step_count == 3:
            os.kill(os.getpid(), signal.SIGTERM)
            if sim.comm.rank == 0:
                with np.load(path) as data:
                    seen.append((int(data["step"]), float(data["t"])))
                early.write_bytes(path.read_bytes())
        return {}

    sim = _simulation(comm, [look])
    lines = []
    with pytest.raises(SystemExit):
        sim.run(1.0, progress_every=0, checkpoint_path=path,
                log=lambda line, flush=False: lines.append(line))
    comm.barrier()
    if comm.rank == 0:
        assert seen == [(2, sim.history[1]["t"])]
        assert lines[0] == (f"SIGTERM in step 3: {path} holds step 2 (t={seen[0][1]:.4f}) "
                            "in case this step cannot end; stopping at its end")
        assert lines[-1].startswith("stopped by SIGTERM after step 3")
    with np.load(path) as data:       # and then the step that did end
        assert int(data["step"]) == 3 and float(data["t"]) == sim.t
    assert not list(shared_tmp.glob(".at_once.npz.tmp*"))
    # What it held is the run after step 2: continued, it is the run never stopped.
    _continued_and_whole(comm, early, 3, 5)


def test_an_ignored_signal_stays_ignored(comm, handlers):
    signal.signal(signal.SIGINT, signal.SIG_IGN)      # as nohup leaves it
    sim = _simulation(comm, [_signal_at(2, signal.SIGINT, ranks=range(comm.size))])
    sim.run(np.inf, max_steps=4, progress_every=0)
    assert sim.step_count == 4
    assert signal.getsignal(signal.SIGINT) == signal.SIG_IGN


@pytest.mark.parametrize("signum, raised", [(signal.SIGUSR1, SystemExit),
                                            (signal.SIGINT, KeyboardInterrupt)])
def test_a_signal_during_the_closing_output_waits_for_it(comm, shared_tmp, handlers, signum,
                                                         raised):
    """After a run, SIGUSR1's default would end the process in the middle of its plot:
    in ``closing_output`` the block ends first, then every rank stops as a run does."""
    path = shared_tmp / f"closing_{signal.Signals(signum).name}.txt"
    lines = []
    with pytest.raises(raised) as stop:
        # One positional argument, as a logger's method takes (flush= was passed before).
        with interrupt.closing_output(comm, log=lines.append):
            if comm.rank == 0:
                os.kill(os.getpid(), signum)
                path.write_text("the whole plot")
    if raised is SystemExit:
        assert stop.value.code == 128 + signum
    assert signal.getsignal(signal.SIGUSR1) == signal.SIG_DFL
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    if comm.rank == 0:
        assert path.read_text() == "the whole plot"
        assert lines == [f"{signal.Signals(signum).name}: stopping once the output is written"]
    # No signal: nothing is raised.
    with interrupt.closing_output(comm):
        pass


def test_an_error_in_the_closing_output_on_one_rank_leaves_none_waiting(comm, handlers,
                                                                        no_hang):
    """Rank 0's plot fails (a full disk, a missing matplotlib): its error goes on, and
    the other ranks are not left in the closing all-reduce (they waited for ever,
    where the script without ``closing_output`` ended with the error)."""
    with pytest.raises(OSError, match="disk full") if comm.rank == 0 else _nothing():
        with interrupt.closing_output(comm):
            if comm.rank == 0:
                raise OSError("disk full")
    # Every rank is out of the block, at the same collective.
    assert comm.allreduce(1) == comm.size
    assert signal.getsignal(signal.SIGUSR1) == signal.SIG_DFL


def _nothing():
    import contextlib

    return contextlib.nullcontext()


def test_the_pid_to_stop_is_that_of_mpirun_or_none(comm):
    """``launcher_pid``, the pid the run's first line names for ``kill -USR1``: the
    parent process when mpirun (or prterun, its name under Open MPI 5) started this
    one, and None under plain pytest."""
    pid = interrupt.launcher_pid()
    parent = os.getppid()
    with open(f"/proc/{parent}/comm") as f:
        name = f.read().strip()
    if name.split(".")[0] in ("mpirun", "mpiexec", "orterun", "prterun"):
        assert pid == parent            # the 2-rank pytest, under Open MPI's mpirun
    else:
        assert pid is None              # plain pytest, or another launcher


def _rows(path):
    with open(path, newline="") as f:
        return [{k: v for k, v in row.items() if k not in TIMING} for row in csv.DictReader(f)]


def _series(folder, name):
    text = (folder / f"{name}.pvd").read_text()
    return re.findall(r'timestep="([^"]+)" part="(\d)" file="([^"]+)"', text)


def _run_into(comm, out, every: int, steps: int, png_every: int = 0, **run):
    """A new simulation writing to ``out`` every ``every`` steps, run ``steps`` steps."""
    sim = _simulation(comm)
    sim.output(out, every=every, png_every=png_every, name="run")
    sim.run(np.inf, max_steps=steps, progress_every=0, **run)
    return sim


def _stopped_past_checkpoint(comm, out, path, steps: int, past: int, every: int = 2):
    """A run writing to ``out`` with its checkpoint at step ``steps``, killed ``past``
    steps later: those steps are on disk, to be redone by the run that goes on."""
    first = _run_into(comm, out, every=every, steps=steps, checkpoint_every=steps,
                      checkpoint_path=path)
    first.run(np.inf, max_steps=past, progress_every=0)
    comm.barrier()


def _continued(comm, out, path, steps: int, every: int = 2, restore_first: bool = True):
    """A new simulation restored from ``path`` that goes on writing to ``out``."""
    second = _simulation(comm)
    if restore_first:
        second.restore(path)
    second.output(out, every=every, name="run")
    if not restore_first:     # the same: what to keep is decided at the first step
        second.restore(path)
    second.run(np.inf, max_steps=steps, progress_every=0)
    comm.barrier()


def _snapshots(folder):
    return sorted(p.name for p in folder.glob("run_*.png"))


def _assert_same_series(parted_out, whole_out):
    """The same ParaView series and files, byte for byte, and the same PNG snapshots."""
    assert _series(parted_out, "run") == _series(whole_out, "run")
    assert _snapshots(parted_out) == _snapshots(whole_out)
    files = sorted(p.name for p in parted_out.glob("run_*.vtu"))
    assert files == sorted(p.name for p in whole_out.glob("run_*.vtu"))
    for name in files:
        assert (parted_out / name).read_bytes() == (whole_out / name).read_bytes(), name


@pytest.mark.parametrize("restore_first", [True, False], ids=["restore_output", "output_restore"])
def test_output_of_a_continued_run_is_that_of_a_run_never_stopped(comm, shared_tmp, restore_first):
    whole_out, parted_out = shared_tmp / "whole", shared_tmp / "parted"
    _run_into(comm, whole_out, every=2, steps=12)

    path = shared_tmp / "at_6.npz"
    # Killed some steps after its last checkpoint: steps 7-9 are on disk, and are redone.
    _stopped_past_checkpoint(comm, parted_out, path, steps=6, past=3)
    _continued(comm, parted_out, path, steps=6, restore_first=restore_first)

    assert _rows(parted_out / "run_diagnostics.csv") == _rows(whole_out / "run_diagnostics.csv")
    assert len(_series(whole_out, "run")) == 2 * (1 + 6)     # the start, then every second step
    _assert_same_series(parted_out, whole_out)    # the last steps' files: the redone steps'


def test_a_diagnostics_row_cut_short_by_a_kill_is_dropped_when_the_run_goes_on(comm, shared_tmp):
    # SIGKILL while a row is appended leaves its start, which may read as an earlier
    # step ("1" of "10,..."): the continued run must not keep it or write onto it.
    whole_out, parted_out = shared_tmp / "whole", shared_tmp / "parted"
    _run_into(comm, whole_out, every=2, steps=8)
    path = shared_tmp / "at_4.npz"
    _stopped_past_checkpoint(comm, parted_out, path, steps=4, past=2)
    if comm.rank == 0:
        with open(parted_out / "run_diagnostics.csv", "a", newline="") as f:
            f.write("1")
    comm.barrier()
    _continued(comm, parted_out, path, steps=4)
    assert _rows(parted_out / "run_diagnostics.csv") == _rows(whole_out / "run_diagnostics.csv")


def test_a_run_removes_the_partial_checkpoint_a_killed_run_left(comm, shared_tmp):
    # A SIGKILL while the checkpoint is written leaves its temporary file, as large as
    # a checkpoint, beside the last whole one; each such kill left one more.
    path = shared_tmp / "ck.npz"
    partial = shared_tmp / ".ck.npz.tmp0123456789ab"
    if comm.rank == 0:
        partial.write_bytes(b"PK partial")
    comm.barrier()
    _simulation(comm).run(np.inf, max_steps=1, progress_every=0, checkpoint_path=path)
    comm.barrier()
    assert path.exists() and not partial.exists()


@pytest.mark.parametrize("goes_on", ["same_simulation", "restored"])
def test_the_last_step_of_a_run_is_written_and_dropped_when_the_run_goes_on(comm, shared_tmp,
                                                                            goes_on):
    whole_out, parted_out = shared_tmp / "whole", shared_tmp / "parted"
    whole = _run_into(comm, whole_out, every=4, steps=10, png_every=4)

    path = shared_tmp / "at_6.npz"
    first = _run_into(comm, parted_out, every=4, steps=6, png_every=4, checkpoint_path=path)
    comm.barrier()
    assert _snapshots(parted_out) == ["run_000000.png", "run_000004.png", "run_000006.png"]
    # The start, steps 4 and 6: the run's end is not lost, though 6 is not one of every 4.
    written = _series(parted_out, "run")
    assert [float(t) for t, part, _ in written if part == "0"] == pytest.approx(
        [0.0, whole.history[3]["t"], first.t], rel=1e-10)
    assert first.t == pytest.approx(whole.history[5]["t"], rel=1e-12)
    # The mark is an XML comment: the file stays a well-formed collection.
    sets = ET.parse(parted_out / "run.pvd").getroot().iter("DataSet")
    assert [d.get("file") for d in sets] == [name for _, _, name in written]
    if goes_on == "same_simulation":
        first.run(np.inf, max_steps=4, progress_every=0)
    else:
        second = _simulation(comm)
        second.restore(path)
        second.output(parted_out, every=4, png_every=4, name="run")
        second.run(np.inf, max_steps=4, progress_every=0)
    comm.barrier()

    # The start, steps 4, 8 and the end, 10; step 6 and its files are gone.
    assert len(_series(whole_out, "run")) == 2 * 4
    assert _snapshots(whole_out) == ["run_000000.png", "run_000004.png", "run_000008.png",
                                     "run_000010.png"]
    _assert_same_series(parted_out, whole_out)


def test_a_run_that_ends_on_every_writes_its_last_step_once(comm, shared_tmp):
    sim = _run_into(comm, shared_tmp / "out", every=3, steps=6)
    comm.barrier()
    times = [float(t) for t, part, _ in _series(shared_tmp / "out", "run") if part == "0"]
    assert times == pytest.approx([0.0, sim.history[2]["t"], sim.t], rel=1e-10)
    assert "end of a run" not in (shared_tmp / "out" / "run.pvd").read_text()


def test_a_new_run_replaces_the_snapshots_of_an_earlier_one(comm, shared_tmp):
    out = shared_tmp / "out"
    _run_into(comm, out, every=0, steps=6, png_every=2)
    comm.barrier()
    assert _snapshots(out) == ["run_000000.png", "run_000002.png", "run_000004.png", "run_000006.png"]
    if comm.rank == 0:      # not the series' own: kept
        (out / "run_2_000001.png").write_bytes(b"")
        (out / "run_000003_notes.png").write_bytes(b"")
    comm.barrier()
    _run_into(comm, out, every=0, steps=3, png_every=2)
    comm.barrier()
    assert _snapshots(out) == ["run_000000.png", "run_000002.png", "run_000003.png",
                               "run_000003_notes.png", "run_2_000001.png"]
