"""Package namespaces that import their modules on first use.

A layer's ``__init__`` names the modules whose public names it offers
(``from prefrl_nb.data import PreferenceDB``); a name is looked up in them, in order, the
first time it is asked for. So ``import prefrl_nb.data.segments`` does not import the store,
and ``import prefrl_nb.reward.stats`` does not import torch.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Sequence
from typing import Any


def namespace(package: str, modules: Sequence[str]) -> tuple[Callable[[str], Any],
                                                             Callable[[], list[str]]]:
    """``__getattr__`` and ``__dir__`` for ``package``, offering the public names of
    ``modules`` (dotted names relative to ``package``)."""

    def __getattr__(name: str) -> Any:  # noqa: N807
        if not name.startswith("_"):
            for module in modules:
                found = importlib.import_module(f"{package}.{module}")
                if hasattr(found, name):
                    return getattr(found, name)
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def __dir__() -> list[str]:  # noqa: N807
        names: set[str] = set()
        for module in modules:
            names.update(n for n in vars(importlib.import_module(f"{package}.{module}"))
                         if not n.startswith("_"))
        return sorted(names)

    return __getattr__, __dir__
