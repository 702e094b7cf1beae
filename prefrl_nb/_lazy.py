"""Package namespaces that import their modules on first use.

A layer's ``__init__`` names the modules whose public names it offers
(``from prefrl_nb.data import PreferenceDB``); a name is looked up in them, in order, the
first time it is asked for. So ``import prefrl_nb.data.segments`` does not import the store,
and ``import prefrl_nb.reward.stats`` does not import torch.
"""

from __future__ import annotations

import importlib
import inspect
import sys
from collections.abc import Callable, Sequence
from typing import Any


def _offered(module: Any, name: str) -> bool:
    """Whether ``module`` offers ``name``: defined in the package, not merely imported by it
    (``from prefrl_nb.data import Path`` is refused)."""
    if name.startswith("_") or not hasattr(module, name):
        return False
    value = getattr(module, name)
    if inspect.ismodule(value):
        return False
    owner = getattr(value, "__module__", None)
    return not ((inspect.isclass(value) or inspect.isfunction(value)) and owner is not None
                and not owner.startswith("prefrl_nb"))


def namespace(package: str, modules: Sequence[str]) -> tuple[Callable[[str], Any],
                                                             Callable[[], list[str]]]:
    """``__getattr__`` and ``__dir__`` for ``package``, offering the public names of
    ``modules`` (dotted names relative to ``package``)."""

    def __getattr__(name: str) -> Any:  # noqa: N807
        for module in modules:
            found = importlib.import_module(f"{package}.{module}")
            if _offered(found, name):
                value = getattr(found, name)
                setattr(sys.modules[package], name, value)  # found once: no lookup next time
                return value
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def __dir__() -> list[str]:  # noqa: N807
        names: set[str] = set()
        for module in modules:
            found = importlib.import_module(f"{package}.{module}")
            names.update(n for n in vars(found) if _offered(found, n))
        return sorted(names)

    return __getattr__, __dir__
