"""prefrl-nb: a Jupyter workbench for deep reinforcement learning from human preferences."""

from __future__ import annotations

import os
from typing import Any

# Headless MuJoCo rendering: EGL, set before mujoco is first imported (by any module of the
# package, or by a gymnasium env it makes). A value the user set wins.
os.environ.setdefault("MUJOCO_GL", "egl")

from prefrl_nb import _moved  # noqa: E402

_moved.install()  # old module paths (prefrl_nb.database, ...) keep working

__version__ = "0.1.0"

# Imported lazily so that `import prefrl_nb.data.store` does not pull in torch and SB3.
_LAZY = {
    "Config": "prefrl_nb.config",
    "Experimental": "prefrl_nb.config",
    "Workbench": "prefrl_nb.workbench",
    "PreferenceDB": "prefrl_nb.data.store",
    "RewardEnsemble": "prefrl_nb.reward.ensemble",
    "Segment": "prefrl_nb.data.segments",
    "Comparison": "prefrl_nb.data.segments",
    # A session's learned reward, for any agent (docs/learned_reward.md).
    "load_reward": "prefrl_nb.reward.portable",
    "RewardModel": "prefrl_nb.reward.portable",
    "LearnedReward": "prefrl_nb.rl.reward_wrappers",
    "LearnedRewardVecWrapper": "prefrl_nb.rl.reward_wrappers",
    # Label a session that runs elsewhere, on a PostgreSQL server (docs/many_labellers.md).
    "join": "prefrl_nb.joining",
    "Labeller": "prefrl_nb.joining",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'prefrl_nb' has no attribute {name!r}")
