"""Import paths of modules that moved into the layer folders, kept working.

``import prefrl_nb.database`` and ``from prefrl_nb.reward_model import RewardEnsemble``
(code and notebooks written before the layout of layer folders) get the module that holds
those names now. New code imports from the new paths.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import importlib.util
import sys
import types

MOVED: dict[str, str] = {
    "prefrl_nb.database": "prefrl_nb.data",
    "prefrl_nb.segments": "prefrl_nb.data.segments",
    "prefrl_nb.stats": "prefrl_nb.reward.stats",
    "prefrl_nb.reward_model": "prefrl_nb.reward",
    "prefrl_nb.reward_features": "prefrl_nb.reward.features",
    "prefrl_nb.query_selection": "prefrl_nb.reward.query_selection",
    "prefrl_nb.reward_wrapper": "prefrl_nb.rl.learned_reward",
    "prefrl_nb.rollouts": "prefrl_nb.rl.rollouts",
    "prefrl_nb.evaluation": "prefrl_nb.rl",
    "prefrl_nb.clips": "prefrl_nb.media",
    "prefrl_nb.child": "prefrl_nb.session.child",
    "prefrl_nb.fit_process": "prefrl_nb.session.fit_process",
    "prefrl_nb.clip_process": "prefrl_nb.session.clip_process",
    "prefrl_nb.panel": "prefrl_nb.ui",
    "prefrl_nb.plots": "prefrl_nb.ui.plots",
}
"""Old module path → where its names are now (``prefrl_nb.envs``, ``.rl``, ``.teachers`` and
``.analysis`` kept their paths as folders)."""


class _MovedFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    def find_spec(self, fullname: str, path: object, target: object = None
                  ) -> importlib.machinery.ModuleSpec | None:
        if fullname not in MOVED:
            return None
        return importlib.util.spec_from_loader(fullname, self)

    def __init__(self) -> None:
        self._specs: dict[str, importlib.machinery.ModuleSpec | None] = {}

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> types.ModuleType:
        module = importlib.import_module(MOVED[spec.name])
        self._specs[module.__name__] = module.__spec__
        return module

    def exec_module(self, module: types.ModuleType) -> None:
        # The module it stands for is already executed. The import machinery has just given
        # it the old path's spec, which is no package's: give it its own back, or
        # importlib.resources.files("prefrl_nb.ui") (the widget's files) fails once
        # prefrl_nb.panel has been imported.
        module.__spec__ = self._specs.pop(module.__name__, module.__spec__)


def install() -> None:
    """Make the old paths importable (once per interpreter)."""
    if not any(isinstance(f, _MovedFinder) for f in sys.meta_path):
        sys.meta_path.append(_MovedFinder())
