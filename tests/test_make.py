"""Making the task's env: unknown ids and spaces refused clearly, the segment length from
the env's clock, MuJoCo's warnings through Python."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import pytest

from prefrl_nb.config import Config
from prefrl_nb.envs.make import UnsupportedEnvError, default_segment_length, make_env


def test_unsupported_spaces_and_unknown_ids_are_refused_clearly() -> None:
    with pytest.raises(UnsupportedEnvError, match="Check the id"):
        make_env(Config(env_id="NoSuchEnv-v0"))

    class DictEnv(gym.Env):  # type: ignore[type-arg]
        observation_space = gym.spaces.Dict({"a": gym.spaces.Box(-1, 1, (2,))})
        action_space = gym.spaces.Discrete(2)

    with pytest.raises(UnsupportedEnvError, match="FlattenObservation"):
        make_env(Config(env_factory=DictEnv))


def test_segment_length_follows_the_env_clock() -> None:
    assert default_segment_length(gym.make("CartPole-v1")) == 60  # 50 fps x 1.5 s = 75 -> 60
    assert default_segment_length(gym.make("InvertedPendulum-v5")) == 38  # 25 fps x 1.5 s
    # Reacher: 50 fps x 1.5 s = 75, but its episodes end after 50 steps: half of them.
    assert default_segment_length(gym.make("Reacher-v5")) == 25
    assert default_segment_length(gym.make("Reacher-v5", max_episode_steps=30)) == 15


def test_mujoco_warnings_go_through_python_and_gymnasiums_own_noise_is_dropped(
    capfd: pytest.CaptureFixture[str],
) -> None:
    import warnings

    import mujoco

    from prefrl_nb.envs.make import make_env

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        make_env(Config(env_id="HalfCheetah-v5")).close()  # its XML uses a deprecated attribute
        handler = mujoco.get_mju_user_warning()
        assert handler is not None
        handler("something else went wrong")
    assert "settotalmass" not in capfd.readouterr().out
    assert [str(w.message) for w in caught] == ["MuJoCo: something else went wrong"]


def test_a_closed_workbench_is_freed_whatever_it_imported_first(tmp_path: Path) -> None:
    # In a fresh interpreter, where the workbench imports MuJoCo (and PyOpenGL) first.
    code = f"""
import gc, sys
from prefrl_nb import Config, Workbench
assert "mujoco" not in sys.modules
with Workbench(Config(env_id="CartPole-v1"), {str(tmp_path / "s.sqlite")!r}) as wb:
    pass
del wb
gc.collect()
assert "mujoco" in sys.modules
print(sum(isinstance(o, Workbench) for o in gc.get_objects()))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    assert out.returncode == 0, out.stderr
    assert out.stdout.split()[-1] == "0"  # nothing kept it alive
