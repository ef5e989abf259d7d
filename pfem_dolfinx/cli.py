"""Argument types of the demo, validation and benchmark scripts, and their MPI launcher.

``argparse`` turns a ``ValueError`` of a type function into a usage error that names
the option, so ``--resolution 0`` stops before any work with
``argument --resolution: must be a positive number, got '0'`` instead of a division by
zero deep in the set-up.
"""

from __future__ import annotations

import argparse
import functools
import math
import os
import shlex
import subprocess
from pathlib import Path

__all__ = ["positive", "positive_int", "count", "random_seed", "fraction", "refinement",
           "alpha", "folder", "file_path", "file_in_the_way", "add_draw_options", "draw_seeds",
           "mpirun_prefix"]


def _number(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
    return value


def positive(text: str) -> float:
    """A finite number above zero (a length, a time, a resolution)."""
    value = _number(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return value


def _whole(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number, got {text!r}") from None


def positive_int(text: str) -> int:
    """A whole number above zero (steps, ranks, repeats)."""
    value = _whole(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive whole number, got {text!r}")
    return value


def count(text: str) -> int:
    """A whole number at least zero (steps left out of a measurement)."""
    value = _whole(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be a whole number >= 0, got {text!r}")
    return value


def random_seed(text: str) -> int:
    """A whole number at least zero (a random seed, as ``geometry.box`` takes it)."""
    return count(text)


def _within(text: str, bounds: tuple[float, float], note: str = "") -> float:
    low, high = bounds
    value = _number(text)
    if not low <= value <= high:
        raise argparse.ArgumentTypeError(f"must be in [{low:g}, {high:g}]{note}, got {text!r}")
    return value


def refinement(text: str) -> float:
    """A number in the range ``RemeshSettings.wall_refinement`` takes (1 is off)."""
    from .mesher import WALL_REFINEMENT_RANGE

    return _within(text, WALL_REFINEMENT_RANGE, " (1 is off)")


def alpha(text: str) -> float:
    """A number in the range ``RemeshSettings.alpha`` takes."""
    from .mesher import ALPHA_RANGE

    return _within(text, ALPHA_RANGE)


def file_in_the_way(path: Path) -> Path | None:
    """The first existing ancestor of ``path`` that is not a folder, if any: the
    folders to make there could not be made (a ``FileExistsError`` after the work)."""
    for parent in path.parents:
        if parent.exists():
            return None if parent.is_dir() else parent
    return None


def _dangling(path: Path) -> bool:
    return path.is_symlink() and not path.exists()


def folder(text: str) -> Path:
    """A folder to write into, made when needed: not a file, nor inside one."""
    path = Path(text)
    if _dangling(path):
        raise argparse.ArgumentTypeError(f"is a link to nothing, got {text!r}")
    blocker = path if path.exists() and not path.is_dir() else file_in_the_way(path)
    if blocker is not None:
        raise argparse.ArgumentTypeError(f"{str(blocker)!r} is a file, not a folder: got {text!r}")
    return path


def file_path(text: str) -> Path:
    """A file to write, its folders made when needed: not a folder, nor inside a file."""
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"is a folder; give the file to write, got {text!r}")
    if _dangling(path.parent):
        raise argparse.ArgumentTypeError(f"{str(path.parent)!r} is a link to nothing, got {text!r}")
    blocker = file_in_the_way(path)
    if blocker is not None:
        raise argparse.ArgumentTypeError(f"{str(blocker)!r} is a file, not a folder: got {text!r}")
    return path


def fraction(text: str) -> float:
    """A number in [0, 0.5) (a jitter as a fraction of the spacing, as ``geometry.box``
    takes it: at half the spacing two neighbours may land on one point)."""
    value = _number(text)
    if not 0 <= value < 0.5:
        raise argparse.ArgumentTypeError(f"must be at least 0 and below 0.5, got {text!r}")
    return value


def add_draw_options(parser: argparse.ArgumentParser, runs: str, particles: str) -> None:
    """``--seeds N`` and ``--jitter F``: N draws of a case whose ``particles`` start
    off the lattice at random (see :func:`draw_seeds`)."""
    parser.add_argument("--seeds", type=positive_int, default=None,
                        help=f"run every {runs} this many times, the {particles} jittered by "
                             "--jitter h with seeds 1..N, and print the spread")
    parser.add_argument("--jitter", type=fraction, default=None,
                        help=f"jitter of the {particles}'s particles as a fraction of h "
                             "(default 0 for one run, 0.02 with --seeds)")


def draw_seeds(args) -> tuple[float, list]:
    """The jitter and the seeds the options of :func:`add_draw_options` ask for: seeds
    1 to N, or one run (seed None on the exact lattice, seed 1 with a jitter)."""
    jitter = args.jitter if args.jitter is not None else (0.02 if args.seeds else 0.0)
    return jitter, (list(range(1, args.seeds + 1)) if args.seeds else [1 if jitter else None])


def mpirun_prefix(ranks: int, version_text: str | None = None) -> list[str]:
    """The command that starts ``ranks`` MPI processes, as the Makefile's ``MPIRUN``.

    ``$MPIRUN`` if it is set (split as a shell would). Otherwise ``mpirun``, with
    ``--allow-run-as-root --oversubscribe`` where it is Open MPI's: as root Open MPI
    refuses to start without the first, and on 2 cores it needs the second for more
    than 2 ranks. MPICH's ``mpirun`` knows neither and would stop on them.

    Args:
        ranks: the number of processes.
        version_text: what ``mpirun --version`` prints (asked for when None).
    """
    if os.environ.get("MPIRUN"):
        return shlex.split(os.environ["MPIRUN"]) + ["-n", str(ranks)]
    if version_text is None:
        version_text = _mpirun_version()
    flags = ["--allow-run-as-root", "--oversubscribe"] if "Open MPI" in version_text else []
    return ["mpirun", *flags, "-n", str(ranks)]


@functools.lru_cache(maxsize=1)
def _mpirun_version() -> str:
    """What ``mpirun --version`` prints ("" without one), asked once: a benchmark
    starts mpirun for every case and rank count."""
    try:
        return subprocess.run(["mpirun", "--version"], capture_output=True, text=True,
                              timeout=30).stdout
    except (OSError, subprocess.TimeoutExpired):
        return ""
