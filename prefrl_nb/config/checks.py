"""The predicates the rules of ``Config`` and ``Experimental`` are written with."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any


def whole(value: Any, ok: Callable[[int], bool]) -> bool:
    """Whether ``value`` is an int (not a bool) for which ``ok`` holds."""
    return isinstance(value, int) and not isinstance(value, bool) and bool(ok(value))


def number(value: Any, ok: Callable[[float], bool]) -> bool:
    """Whether ``value`` is a real number (not a bool, not None) for which ``ok`` holds."""
    return value is not None and optional_number(value, ok)


def optional_number(value: Any, ok: Callable[[float], bool]) -> bool:
    """Whether ``value`` is None, or a real number (not a bool) for which ``ok`` holds."""
    if value is None:
        return True
    return not isinstance(value, bool) and isinstance(value, int | float) and bool(ok(value))


_WHOLE = {"int": False, "int | None": True}
_REAL = {"float": False, "float | None": True}


def numbers_checked(obj: Any, own_rules: tuple[str, ...] = ()) -> None:
    """Refuse a dataclass's number fields that hold something else, naming the field
    (``total_timesteps="1000"`` once failed later as "'<' not supported"), and store whole
    numbers written as floats as ints (``total_timesteps=1e6``); ``10.5`` labels are refused.
    Fields in ``own_rules`` are left to the rule that says what they must be."""
    import dataclasses
    import numbers
    import operator

    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        kind = "whole" if f.type in _WHOLE else "real" if f.type in _REAL else None
        if (kind is None or f.name in own_rules
                or (value is None and {**_WHOLE, **_REAL}[str(f.type)])):
            continue
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise TypeError(f"{f.name} must be a {'whole ' if kind == 'whole' else ''}number"
                            f"{' or None' if {**_WHOLE, **_REAL}[str(f.type)] else ''}, "
                            f"got {value!r} ({type(value).__name__})")
        if kind == "whole":
            if not float(value).is_integer():
                raise ValueError(f"{f.name} must be a whole number, got {value!r}")
            value = (operator.index(value) if isinstance(value, numbers.Integral)
                     else int(float(value)))  # exact for large ints (seeds)
        else:
            value = float(value)
        object.__setattr__(obj, f.name, value)  # frozen dataclasses too
