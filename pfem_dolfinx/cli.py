"""Argument types of the demo, validation and benchmark scripts.

``argparse`` turns a ``ValueError`` of a type function into a usage error that names
the option, so ``--resolution 0`` stops before any work with
``argument --resolution: must be a positive number, got '0'`` instead of a division by
zero deep in the set-up.
"""

from __future__ import annotations

import argparse
import math

__all__ = ["positive", "positive_int", "fraction"]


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


def positive_int(text: str) -> int:
    """A whole number above zero (steps, ranks, repeats)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number, got {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive whole number, got {text!r}")
    return value


def fraction(text: str) -> float:
    """A number in [0, 1) (a jitter as a fraction of the spacing)."""
    value = _number(text)
    if not 0 <= value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 0 and below 1, got {text!r}")
    return value
