"""The type checks the settings dataclasses run on their fields when made.

A field that wants a number takes any real number, numpy's too (``np.float32(1000)``
was refused as "rho must be a positive number, got 1000.0"), and refuses a bool
(``rho=True`` ran with rho = 1) and anything else with a ``ValueError`` that names the
field, where a string or None failed later as a ``TypeError`` that named none. A
field that wants True or False refuses anything else (``keep_dry_wall_cells="no"`` is
truthy and did the opposite). The value is stored back normalised (a Python float,
int or bool): the dataclasses are frozen, so through ``object.__setattr__``.
"""

from __future__ import annotations

import numbers

import numpy as np

__all__ = ["is_real", "real_field", "integer_field", "flag_field", "refuse"]


def refuse(settings, name: str, what: str) -> None:
    """Raise the ``ValueError`` ``<Class>.<field> must be <what>, got <repr> (<type>)``."""
    value = getattr(settings, name)
    raise ValueError(f"{type(settings).__name__}.{name} must be {what}, got {value!r} "
                     f"({type(value).__name__})")


def is_real(value) -> bool:
    """A real number, numpy's too, but not a bool."""
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def real_field(settings, name: str, what: str = "a number", optional: bool = False):
    """Field ``name`` of ``settings`` as a float (None kept when ``optional``), stored back.

    Args:
        settings: the dataclass being made.
        name: the field.
        what: what the field must be, for the message (its range checks follow).
        optional: None is a value of the field (its default from the dimension).
    """
    value = getattr(settings, name)
    if optional and value is None:
        return None
    if not is_real(value):
        refuse(settings, name, what + (" or None" if optional else ""))
    object.__setattr__(settings, name, float(value))
    return float(value)


def integer_field(settings, name: str, what: str = "an integer") -> int:
    """Field ``name`` of ``settings`` as an int, stored back; a float is refused, not cut."""
    value = getattr(settings, name)
    if not (isinstance(value, numbers.Integral) and not isinstance(value, (bool, np.bool_))):
        refuse(settings, name, what)
    object.__setattr__(settings, name, int(value))
    return int(value)


def flag_field(settings, name: str, optional: bool = False):
    """Field ``name`` of ``settings`` as True or False (None kept when ``optional``)."""
    value = getattr(settings, name)
    if optional and value is None:
        return None
    if not isinstance(value, (bool, np.bool_)):
        refuse(settings, name, "True, False or None" if optional else "True or False")
    object.__setattr__(settings, name, bool(value))
    return bool(value)
