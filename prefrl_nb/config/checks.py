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
