"""A run under ``mpirun`` whose steps are longer than the time mpirun gives its ranks
after Ctrl-C: SIGUSR1 to mpirun stops it at the end of a step, with its checkpoint, and
Ctrl-C leaves the checkpoint of the step before.

Runs mpirun itself, so only from the 1-rank pytest (an MPI rank that starts mpirun is
not something every MPI allows).
"""

import os
import re
import shutil
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from pfem_dolfinx import cli

SCRIPT = textwrap.dedent("""
    import sys, time
    from mpi4py import MPI
    from pfem_dolfinx import ParticleCloud, RemeshSettings, geometry
    from pfem_dolfinx.fluid import FluidSettings
    from pfem_dolfinx.simulation import Simulation, TimeSettings

    h = 0.04
    cloud = ParticleCloud.concatenate([geometry.box([h, h], [0.16, 0.24], h),
                                       geometry.tank([0.5 + h, 0.4], h, layers=2)])
    # Each step 2.5 s longer: past the 0.5 s (Open MPI 5.0) to 2 s (4.1) mpirun leaves
    # its ranks after Ctrl-C, so only a stop that kills nothing keeps the step.
    slow = lambda sim: time.sleep(2.5) or {}
    sim = Simulation(MPI.COMM_WORLD, cloud, FluidSettings(), RemeshSettings(),
                     TimeSettings(dt_max=4e-3), extractors=[slow])
    sim.run(1.0, progress_every=1, checkpoint_path=sys.argv[1])
""")


def _open_mpi_major() -> int:
    """Open MPI's major version, 0 for another MPI."""
    found = re.search(r"Open MPI\)? (\d+)\.", cli._mpirun_version())
    return int(found.group(1)) if found else 0


@pytest.mark.skipif(shutil.which("mpirun") is None, reason="no mpirun on PATH")
@pytest.mark.parametrize("signum", [signal.SIGUSR1, signal.SIGINT])
def test_a_signal_to_mpirun_leaves_the_checkpoint_of_a_whole_step(comm, tmp_path, signum):
    """SIGUSR1: the run stops at the end of the step it is in. SIGINT (Ctrl-C): mpirun
    sends SIGTERM and kills the ranks before the step can end, and the checkpoint is
    that of the step before, written when the SIGTERM came."""
    if comm.size > 1:
        pytest.skip("starts mpirun itself: run from the 1-rank pytest")
    if signum == signal.SIGINT and _open_mpi_major() >= 6:
        # Measured with 6.0.0rc2 (Debian sid): on SIGINT or SIGTERM to mpirun the ranks
        # die at once, with no signal a handler sees, so nothing can be written.
        pytest.skip("Open MPI 6 kills its ranks on Ctrl-C without a SIGTERM first")
    script, path = tmp_path / "slow_run.py", tmp_path / "run.npz"
    script.write_text(SCRIPT)
    # os.environ is the environment this process started with: MPI's singleton start
    # added variables to the C one that would make mpirun take itself for a rank.
    run = subprocess.Popen([*cli.mpirun_prefix(2), sys.executable, str(script), str(path)],
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                           env=dict(os.environ))
    lines, named = [], None
    try:
        for line in run.stdout:          # wait for a step to end, then ask for the stop
            lines.append(line)
            found = re.match(r"to stop with .* written: kill -USR1 (\d+) ", line)
            if found:
                named = int(found.group(1))
            if line.startswith("step     1 "):
                time.sleep(0.3)          # inside step 2, which takes 2.5 s more
                # SIGUSR1 to the pid the run named, as a user would copy it (Open MPI
                # 5 names mpirun prterun: pgrep mpirun found nothing there).
                os.kill(named if signum == signal.SIGUSR1 and named else run.pid, signum)
                break
        lines += run.stdout.readlines()
        run.wait(timeout=120)
    finally:
        if run.poll() is None:
            run.kill()
    text = "".join(lines)
    if os.path.basename(cli.mpirun_prefix(2)[0]) == "mpirun":
        assert named == run.pid, text    # the first line names mpirun's pid
    assert run.returncode != 0, text     # SystemExit(128 + SIGUSR1), or killed
    if signum == signal.SIGUSR1:
        stopped = [line for line in lines if line.startswith("stopped by SIGUSR1 after step ")]
        assert stopped, text
        step = int(stopped[0].split()[5])
        assert step >= 2, text
    else:
        assert not any(line.startswith("stopped by") for line in lines), text
        # The last step whose progress line came before the kill. The ranks' line on
        # the SIGTERM reaches the terminal through Open MPI 4.1, not through 5.0,
        # which stops forwarding their output when it gets the SIGINT.
        step = max(int(line.split()[1]) for line in lines if line.startswith("step "))
        assert step >= 1, text
        early = [line for line in lines if line.startswith("SIGTERM in step ")]
        assert all(f"holds step {step} " in line for line in early), text
    with np.load(path) as data:          # a checkpoint, of the whole step it names
        assert int(data["step"]) == step
    assert not list(tmp_path.glob(".run.npz.tmp*")), text


ONE_RANK_FAILS = textwrap.dedent("""
    import sys
    from mpi4py import MPI
    from pfem_dolfinx.interrupt import abort_on_uncaught_exception

    if sys.argv[1] == "abort":
        abort_on_uncaught_exception()
    comm = MPI.COMM_WORLD
    if comm.rank == 1:
        raise ValueError("only on rank 1")
    comm.allreduce(1)        # rank 0 waits here for the rank that has gone
""")


@pytest.mark.skipif(shutil.which("mpirun") is None, reason="no mpirun on PATH")
def test_an_error_on_one_rank_ends_the_job_instead_of_hanging(comm, tmp_path):
    # Without the hook the job hung (measured: still waiting after 60 s, Open MPI 4.1);
    # that case is not run here, it would only show the timeout.
    if comm.size > 1:
        pytest.skip("starts mpirun itself: run from the 1-rank pytest")
    script = tmp_path / "one_rank_fails.py"
    script.write_text(ONE_RANK_FAILS)
    done = subprocess.run([*cli.mpirun_prefix(2), sys.executable, str(script), "abort"],
                          capture_output=True, text=True, timeout=120, env=dict(os.environ))
    assert done.returncode != 0
    # mpirun forwards the rank's stderr in pieces and prints its own abort message
    # where it likes: once it came between "ValueError: " and the message.
    said = done.stderr + done.stdout
    assert "ValueError" in said and "only on rank 1" in said
