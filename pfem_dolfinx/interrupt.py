"""Stopping a run at the end of a step: Ctrl-C, SIGTERM and SIGUSR1, on every rank alike.

A step that is stopped half-way leaves the cloud half-updated, and under MPI a rank
that leaves a step while the others are in a collective call makes them wait for
ever. So while :meth:`Simulation.run <pfem_dolfinx.simulation.Simulation.run>` runs,
the first SIGINT, SIGTERM or SIGUSR1 is only noted; at the end of each step the ranks
agree on whether any of them got one (one small all-reduce), and if so they stop
together, the run writes its checkpoint and then raises ``KeyboardInterrupt`` (SIGINT)
or ``SystemExit`` (the others). A second signal stops at once, as without this; the same signal again within
``REPEAT_WINDOW`` seconds is the first delivered twice (a ``pkill -f`` that matches
mpirun and the ranks, which mpirun forwards it to), and is ignored.

Under ``mpirun``, Ctrl-C reaches the ranks as SIGTERM and mpirun kills them soon after
(Open MPI 4.1: SIGTERM after its ``odls_base_sigkill_timeout`` of 1 s and SIGKILL 1 s
later; Open MPI 5.0: SIGTERM at once and SIGKILL 0.5 s later, both measured; Open MPI
6.0.0rc2 kills them at once, with nothing to catch), and a
batch system's SIGTERM is followed by SIGKILL too. So the first signal also calls
``on_signal`` at once, in the handler: the run gives one that writes the checkpoint of
the last whole step, which a step longer than the grace time would otherwise lose. A
step that ends in time then writes its own. SIGUSR1 is why the third signal is caught:
mpirun forwards it to every rank and kills nothing (Open MPI 4.1, 5.0 and 6.0 alike), so
``kill -USR1 <mpirun's pid>`` stops a run at the end of its step however long the
step is.

After a run, :func:`closing_output` holds them the same way while a script writes what
it made of the run (plots, tables): outside ``run()`` SIGUSR1's default action ends the
process at once, and a batch system's early warning (``sbatch --signal=USR1@60``) that
came just after the last step lost the plot being written.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import time
from pathlib import Path

from mpi4py import MPI

__all__ = ["StopAtStepEnd", "abort_on_uncaught_exception", "closing_output", "launcher_pid",
           "raise_for"]

# A signal repeated within this many seconds is the first one delivered twice, not a
# second one (mpirun forwards within milliseconds; two Ctrl-C by hand are further apart).
REPEAT_WINDOW = 0.2

# The names mpirun's process has: Open MPI 5's mpirun runs prterun in its place, so
# ``pgrep mpirun`` finds nothing there; Debian's alternatives add ".openmpi".
_LAUNCHERS = ("mpirun", "mpiexec", "orterun", "prterun")


class StopAtStepEnd:
    """A context in which SIGINT, SIGTERM and SIGUSR1 ask for a stop at the next step's end.

    Args:
        comm: the communicator whose ranks stop together.
        signals: the signals to catch.
        on_signal: called with the signal's number when the first one comes, from the
            handler (so between two bytecodes of whatever the rank is doing): it must
            not use MPI, as the other ranks are elsewhere.

    Outside the main thread (where Python cannot install handlers) nothing is caught,
    and a signal the process ignores, or handles in C, is left as it is.
    """

    __slots__ = ("comm", "signals", "on_signal", "_previous", "_received", "_when")

    def __init__(self, comm, signals=(signal.SIGINT, signal.SIGTERM, signal.SIGUSR1),
                 on_signal=None):
        self.comm = comm
        self.signals = tuple(signals)
        self.on_signal = on_signal
        self._previous: dict = {}
        self._received = 0
        self._when = 0.0

    def __enter__(self) -> "StopAtStepEnd":
        if threading.current_thread() is threading.main_thread():
            for signum in self.signals:
                # An ignored signal stays ignored (a run started with nohup, or in the
                # background of a script, is not to be stopped by it); one handled from
                # C (None here) is left alone, as Python could not put it back.
                if signal.getsignal(signum) not in (signal.SIG_IGN, None):
                    self._previous[signum] = signal.signal(signum, self._note)
        return self

    def __exit__(self, *exc) -> None:
        self._restore()

    def _restore(self) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous = {}

    def _note(self, signum, frame) -> None:
        now = time.monotonic()
        if self._received == signum and now - self._when < REPEAT_WINDOW:
            # The same request delivered twice: `pkill -USR1 -f run.py` matches mpirun
            # too, which forwards it, and a batch system signals every process of the
            # job, mpirun included. Taken as the second signal, it killed the run
            # without its checkpoint (2 of 3 trials).
            return
        if self._received:
            # The second one: the user does not want to wait for the step.
            self._restore()
            if signum == signal.SIGINT:
                raise KeyboardInterrupt
            os.kill(os.getpid(), signum)
            return
        self._received, self._when = signum, now
        if self.on_signal is not None:
            self.on_signal(signum)

    def requested(self) -> int:
        """The signal any rank got (0 for none): collective, call it on every rank."""
        return int(self.comm.allreduce(self._received, op=MPI.MAX))


def launcher_pid() -> int | None:
    """The pid to send SIGUSR1 to: this process's parent when it is an Open MPI
    launcher (mpirun, mpiexec, orterun, prterun), else None (not started by mpirun on
    this node, or no ``/proc``)."""
    parent = os.getppid()
    try:
        name = Path(f"/proc/{parent}/comm").read_text().strip()
    except OSError:
        return None
    return parent if name.split(".")[0] in _LAUNCHERS else None


def raise_for(signum: int) -> None:
    """What the signal would have done: ``KeyboardInterrupt`` for SIGINT, else
    ``SystemExit`` with the shell's code for a signal (128 + its number)."""
    if signum == signal.SIGINT:
        raise KeyboardInterrupt
    raise SystemExit(128 + signum)


@contextlib.contextmanager
def closing_output(comm, log=print):
    """A block of closing output after a run, which a stop signal lets finish.

    SIGINT, SIGTERM or SIGUSR1 in the block is noted (a second one acts at once, as in
    a run); at its end the ranks agree on it, and every rank then raises what the
    signal would have (:func:`raise_for`), so that the script stops as a stopped run
    does, with its output written. Collective: enter and leave it on every rank,
    also where only rank 0 writes. An error in the block goes on as it is, after the
    ranks agreed (an error on rank 0 only does not leave the others waiting).

    Args:
        comm: the communicator whose ranks stop together.
        log: where rank 0 says that a signal waits for the output: any callable of
            one string (``print``, ``logging.getLogger(...).warning``).
    """
    def say(signum):
        if comm.rank == 0:
            # One argument, then a flush of our own: a logger's method takes no flush=.
            log(f"{signal.Signals(signum).name}: stopping once the output is written")
            sys.stdout.flush()

    with StopAtStepEnd(comm, on_signal=say) as stop:
        try:
            yield
        finally:
            # Also when the block raised on this rank only (rank 0's plot failed): the
            # other ranks are in this all-reduce, and without it waited for ever where
            # the script used to end with the error. The error then goes on.
            received = stop.requested()
    if received:
        raise_for(received)


def abort_on_uncaught_exception(comm=MPI.COMM_WORLD) -> None:
    """Make an error that ends a script on one rank end the whole job.

    Python ends a rank on an uncaught exception by finalising MPI, and under ``mpirun``
    that waits for the other ranks, which wait in their next collective call for the
    rank that has gone: the job hangs with the traceback on the screen (measured with
    Open MPI 4.1: an error on rank 1 of 2 before an all-reduce, still waiting after
    60 s). With this, the traceback is printed and then ``comm.Abort(1)`` ends every
    rank (mpirun exits with 1), as ``python -m mpi4py script.py`` does. The demos and
    validation scripts call it first; a script of one's own can too. ``SystemExit``
    (a stop signal, argparse's errors) is not an uncaught exception and ends as before.
    Nothing is done on one rank.
    """
    if comm.size == 1:
        return
    previous = sys.excepthook

    def hook(kind, value, traceback):
        previous(kind, value, traceback)
        sys.stdout.flush()
        sys.stderr.flush()
        comm.Abort(1)

    sys.excepthook = hook
