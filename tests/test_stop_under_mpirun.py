"""A run under ``mpirun`` whose steps are longer than the time mpirun gives its ranks
after Ctrl-C: SIGUSR1 to mpirun stops it at the end of a step, with its checkpoint.

Runs mpirun itself, so only from the 1-rank pytest (an MPI rank that starts mpirun is
not something every MPI allows).
"""

import os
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


@pytest.mark.skipif(shutil.which("mpirun") is None, reason="no mpirun on PATH")
def test_sigusr1_to_mpirun_stops_every_rank_at_a_step_end_with_a_checkpoint(comm, tmp_path):
    if comm.size > 1:
        pytest.skip("starts mpirun itself: run from the 1-rank pytest")
    script, path = tmp_path / "slow_run.py", tmp_path / "run.npz"
    script.write_text(SCRIPT)
    # os.environ is the environment this process started with: MPI's singleton start
    # added variables to the C one that would make mpirun take itself for a rank.
    run = subprocess.Popen([*cli.mpirun_prefix(2), sys.executable, str(script), str(path)],
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                           env=dict(os.environ))
    lines = []
    try:
        for line in run.stdout:          # wait for a step to end, then ask for the stop
            lines.append(line)
            if line.startswith("step     1 "):
                time.sleep(0.3)          # inside step 2, which takes 2.5 s more
                run.send_signal(signal.SIGUSR1)
                break
        lines += run.stdout.readlines()
        run.wait(timeout=120)
    finally:
        if run.poll() is None:
            run.kill()
    text = "".join(lines)
    stopped = [line for line in lines if line.startswith("stopped by SIGUSR1 after step ")]
    assert stopped, text
    step = int(stopped[0].split()[5])
    assert step >= 2, text
    with np.load(path) as data:          # the checkpoint of the step it stopped after
        assert int(data["step"]) == step
    assert run.returncode != 0           # SystemExit(128 + SIGUSR1), as the shell's code
