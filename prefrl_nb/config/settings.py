"""``Config``: everything that defines a session, the settings a person chooses; saved in the
session's database (:meth:`Config.to_dict`) so it can be resumed."""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import re
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import gymnasium as gym

from prefrl_nb.config.checks import numbers_checked, optional_number
from prefrl_nb.config.experimental import EXPERIMENTAL_FIELDS, Experimental
from prefrl_nb.config.migration import migrated

Algorithm = Literal["ppo", "a2c", "trpo", "sac", "td3"]
Termination = Literal["absorb", "env"]
QuerySelection = Literal["disagreement", "random"]
RewardCnn = Literal["paper", "small"]

ALGORITHMS: tuple[str, ...] = ("ppo", "a2c", "trpo", "sac", "td3")
OFF_POLICY: tuple[str, ...] = ("sac", "td3")
"""The algorithms that learn from a replay buffer, scored when sampled."""
_DEVICE = re.compile(r"auto|cpu|cuda(:\d+)?|mps")

AUTO_TEACHER_ENV = "PREFRL_AUTO_TEACHER"
"""Environment variable naming a synthetic teacher that answers every labelling panel
(unattended notebooks); sessions run in lockstep while it is set (``Config.lockstep``)."""


@dataclass
class Config:
    """Everything that defines a session; saved in its database so it can be resumed."""

    # --- the task
    env_id: str = "CartPole-v1"
    """Gymnasium id of the task (e.g. ``"Hopper-v5"``, ``"ALE/Pong-v5"``)."""
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    """Extra keyword arguments for ``gymnasium.make``."""
    env_factory: Callable[[], gym.Env] | None = None
    """Builds the env instead of ``gymnasium.make(env_id)``; not saved (pass it again on open)."""
    true_reward: bool = True
    """The env's reward measures the task (plots and evaluations compare with it). False
    for a behaviour only the labels define: the env's reward is then ignored."""
    termination: Termination = "absorb"
    """``absorb``: a failure leads to an absorbing state whose worth the labels decide
    (``prefrl_nb.envs``); ``env``: the env's own termination (worth 0 after a failure)."""
    absorb_steps: int | None = None
    """Frozen steps appended to a failed episode for segments; None: one segment length."""
    task_defaults: bool = True
    """Fields you leave unset take what was measured to pay on this task, when the config
    is made (``prefrl_nb.task_defaults``: e.g. HalfCheetah's agent is the zoo's tuned PPO on
    standardized observations); False: the same defaults on every task."""

    # --- the agent
    algorithm: Algorithm = "ppo"
    """RL algorithm trained on the learned reward: ``ppo``, ``a2c``, ``trpo`` (sb3-contrib),
    or off-policy ``sac`` or ``td3`` (Box actions; rewards scored when replayed)."""
    algorithm_kwargs: dict[str, Any] = field(default_factory=dict)
    """SB3 constructor arguments overriding the algorithm's defaults, as JSON values
    (``"lin_<x>"`` schedules, ``"relu"``/``"tanh"``: ``prefrl_nb.rl.agent_kwargs``)."""
    total_timesteps: int = 50_000
    """Environment steps the agent trains for."""
    normalize_observations: bool = False
    """Standardize the agent's observations by running statistics (as SB3's
    ``VecNormalize(norm_obs=True)``), kept inside the policy. Vector observations only."""
    scale_agent_reward: bool | Literal["auto"] = "auto"
    """Divide the agent's reward by the running std of its discounted return (as
    ``VecNormalize(norm_reward=True)``). ``auto``: from the first rollout with a failure.
    On-policy agents only: SAC and TD3 take r̂ as normalized (``auto`` is off for them)."""
    agent_absorbing_floor: float | None = 5.0
    """After a failure, the agent's r̂ of the absorbing state is at least −B, B this (in
    standard deviations of r̂); r̂ itself is unchanged. None: as fitted."""
    device: str = "auto"
    """Where the nets compute: ``auto`` (CUDA when there is a GPU), ``cpu``, ``cuda``,
    ``cuda:N`` or ``mps``. Worth a GPU on images (Atari)."""

    # --- the labels
    label_budget: int = 100
    """Comparisons asked for over the whole session."""
    initial_label_fraction: float = 0.25
    """Share of the budget asked on clips of the untrained policy before RL starts."""
    wait_for_initial_labels: bool = True
    """Hold RL until the initial labels are answered and r̂ is pre-fitted."""
    labels_done_at: float = 0.9
    """Fraction of ``total_timesteps`` by which the whole budget has been asked (at a
    rate falling as 1/√t)."""
    max_labels_behind: int | None = None
    """Pause RL while more than this many asked queries wait for an answer (None: never)."""
    query_selection: QuerySelection = "disagreement"
    """``disagreement``: ask about pairs whose P̂ varies most across members; or ``random``."""
    oversampling: int = 10
    """Candidate pairs considered per query asked."""

    # --- segments and clips
    segment_length: int | None = None
    """Steps per segment; None: about 1.5 s of the env's time, within [20, 60] and at most
    half an episode's time limit."""
    buffer_steps: int = 20_000
    """Recent steps kept for cutting candidate segments (bounds memory)."""
    clip_fps: float | None = None
    """Playback rate of clips; None: the segment plays in about 1.5 s."""
    clip_size: tuple[int, int] = (160, 160)
    """Clip width and height in pixels."""
    render_clips: bool | None = None
    """None: render the next pairs a viewer (the panel) will show, when one is open;
    True: every pair; False: never."""
    prefetch: int = 2
    """Pairs kept ready ahead of the labeller (on a shared session: free in the pool)."""
    overlap: float = 0.0
    """Share of pairs asked twice, of two labellers, to measure their agreement; only on a
    session on a PostgreSQL server (a file has one labeller: there it asks nothing twice)."""
    lease_seconds: float = 120.0
    """On a shared session, how long a pair handed to a labeller stays theirs unanswered
    (a closed laptop, an idle panel) before it goes back to the pool, for another."""
    server_away_seconds: float = 300.0
    """On a shared session, how long the runner waits for its database server when it
    cannot be reached (a restart, a cut network) before it stops; back within it, the
    session goes on by itself."""

    # --- the reward model
    n_members: int = 3
    """Reward-model ensemble size."""
    reward_hidden_sizes: tuple[int, ...] = (64, 64)
    """Hidden layers of each member's MLP (vector observations)."""
    reward_cnn: RewardCnn = "paper"
    """Image observations: r̂'s CNN, ``paper`` (the paper's Atari net) or ``small`` (on
    frames averaged over 2×2 pixels: a fifth of the CPU a fit, for less accuracy)."""
    reward_lr: float = 3e-4
    """Reward-model learning rate."""
    reward_l2: float = 1e-4
    """Initial L2 coefficient, adapted at every fit to keep validation loss at 1.1–1.5×
    training loss; 0 turns L2 off."""
    fit_patience: int | None = 5
    """Beside a running agent, a refit stops after this many epochs without a better
    held-out loss; None: every epoch runs. Lockstep fits run in full."""

    # --- how the session runs
    seed: int = 0
    """Seed of the env, the agent, the reward model and query selection."""
    lockstep: bool | None = None
    """True: the three processes take turns at fixed points, so a session with a synthetic
    teacher depends only on its seed; False: they run at once, as a person needs. None:
    lockstep while ``PREFRL_AUTO_TEACHER`` is set."""
    lockstep_rounds: int = 20
    """Lockstep only: rounds in which the labels after the initial batch are asked."""
    child_processes: bool = True
    """Fit the reward model and render clips in child processes beside the agent; False:
    in threads of this process."""
    eval_every: int | None = None
    """Timesteps between deterministic evaluations on the true reward; None: 10 per run."""
    eval_episodes: int = 3
    """Episodes per evaluation."""
    checkpoint_every: float = 120.0
    """Seconds between checkpoints (and one on stop)."""
    tensorboard_log: str | None = None
    """A folder for TensorBoard: the session writes its run to ``<folder>/<database name>``
    (the agent's SB3 scalars, labels, fits, evaluations); None: no log. Needs the
    ``tensorboard`` package."""
    panel_defaults: dict[str, Any] = field(default_factory=dict)
    """Keyword arguments for :meth:`Workbench.panel` (e.g. ``clip_scale``); not saved."""

    # --- options under measurement
    experimental: Experimental = field(default_factory=Experimental)
    """Options not (yet) the default: :class:`Experimental`."""

    def __post_init__(self) -> None:
        numbers_checked(self, own_rules=("agent_absorbing_floor",))
        if self.algorithm not in ALGORITHMS:
            raise ValueError(
                f"unknown algorithm {self.algorithm!r}: use one of {', '.join(ALGORITHMS)}"
            )
        if self.label_budget < 1:
            raise ValueError(
                f"label_budget must be at least 1 (got {self.label_budget}): "
                "learning from preferences needs some labels"
            )
        if self.total_timesteps < 1:
            raise ValueError(f"total_timesteps must be positive, got {self.total_timesteps}")
        if not 0.0 <= self.initial_label_fraction <= 1.0:
            raise ValueError(
                f"initial_label_fraction must be in [0, 1], got {self.initial_label_fraction}"
            )
        if not 0.0 < self.labels_done_at <= 1.0:
            raise ValueError(f"labels_done_at must be in (0, 1], got {self.labels_done_at}")
        if not (self.reward_l2 >= 0 and math.isfinite(self.reward_l2)):
            raise ValueError(
                f"reward_l2 must be a number >= 0 (0: no L2 regularization), got {self.reward_l2}"
            )
        if self.fit_patience is not None and self.fit_patience < 1:
            raise ValueError(
                f"fit_patience must be at least 1 epoch, or None to run every epoch; "
                f"got {self.fit_patience}"
            )
        if self.segment_length is not None and self.segment_length < 2:
            raise ValueError(f"segment_length must be at least 2, got {self.segment_length}")
        if self.termination not in ("absorb", "env"):
            raise ValueError(f"termination must be 'absorb' or 'env', got {self.termination!r}")
        if self.query_selection not in ("disagreement", "random"):
            raise ValueError(
                f"query_selection must be 'disagreement' or 'random', got {self.query_selection!r}"
            )
        if not optional_number(self.agent_absorbing_floor, lambda x: 0 < x < math.inf):
            raise ValueError("agent_absorbing_floor must be a positive number (standard "
                             f"deviations of r̂) or None, got {self.agent_absorbing_floor!r}")
        if not (isinstance(self.scale_agent_reward, bool) or self.scale_agent_reward == "auto"):
            raise ValueError(
                "scale_agent_reward must be 'auto', True or False, "
                f"got {self.scale_agent_reward!r}"
            )
        if not isinstance(self.normalize_observations, bool):
            raise ValueError("normalize_observations must be True or False, "
                             f"got {self.normalize_observations!r}")
        if self.absorb_steps is not None and self.absorb_steps < 1:
            raise ValueError(f"absorb_steps must be at least 1, got {self.absorb_steps}")
        if self.n_members < 1:
            raise ValueError(f"n_members must be at least 1, got {self.n_members}")
        if self.reward_cnn not in ("paper", "small"):
            raise ValueError(f"reward_cnn must be 'paper' or 'small', got {self.reward_cnn!r}")
        if self.lockstep_rounds < 1:
            raise ValueError(f"lockstep_rounds must be at least 1, got {self.lockstep_rounds}")
        if not 0.0 <= self.overlap <= 1.0:
            raise ValueError(f"overlap must be a share in [0, 1] (0.1: one pair in ten is "
                             f"asked of two labellers), got {self.overlap!r}")
        if not (self.lease_seconds > 0 and math.isfinite(self.lease_seconds)):
            raise ValueError(f"lease_seconds must be a positive number, got {self.lease_seconds!r}")
        if not (self.server_away_seconds > 0 and math.isfinite(self.server_away_seconds)):
            raise ValueError("server_away_seconds must be a positive number of seconds, got "
                             f"{self.server_away_seconds!r}")
        if self.lockstep not in (None, True, False):
            raise ValueError(f"lockstep must be True, False or None, got {self.lockstep!r}")
        if not isinstance(self.device, str) or not _DEVICE.fullmatch(self.device):
            raise ValueError(
                f"device must be 'auto', 'cpu', 'cuda', 'cuda:N' or 'mps', got {self.device!r}"
            )
        if self.prefetch < 1:
            raise ValueError(f"prefetch must be at least 1, got {self.prefetch}")
        if isinstance(self.experimental, dict):  # e.g. from JSON
            self.experimental = Experimental(**self.experimental)
        if not isinstance(self.experimental, Experimental):
            raise ValueError("experimental must be an Experimental(...) (from prefrl_nb import "
                             f"Experimental), got {type(self.experimental).__name__}")
        # Rules that join a Config field and an Experimental one.
        exp = self.experimental
        if self.algorithm in OFF_POLICY:
            _check_off_policy(self)
        if exp.explore_steps >= self.labels_done_at * self.total_timesteps:
            raise ValueError(
                "explore_steps must leave time to ask the labels: below labels_done_at × "
                f"total_timesteps ({self.labels_done_at * self.total_timesteps:g}); "
                f"got {exp.explore_steps!r}")
        if (exp.agent_absorbing_ceiling is not None and self.agent_absorbing_floor is not None
                and exp.agent_absorbing_ceiling > self.agent_absorbing_floor):
            raise ValueError("agent_absorbing_ceiling must be a positive number (standard "
                             "deviations of r̂) no larger than agent_absorbing_floor "
                             f"({self.agent_absorbing_floor!r}), or None, "
                             f"got {exp.agent_absorbing_ceiling!r}")
        self.clip_size = (int(self.clip_size[0]), int(self.clip_size[1]))
        self.reward_hidden_sizes = tuple(int(h) for h in self.reward_hidden_sizes)

    @property
    def uses_lockstep(self) -> bool:
        """Whether this session runs in lockstep (``lockstep=None`` resolved)."""
        if self.lockstep is None:
            return bool(os.environ.get(AUTO_TEACHER_ENV, "").strip())
        return self.lockstep

    @property
    def torch_device(self) -> str:
        """The device the nets run on (``device="auto"`` resolved).

        Raises:
            ValueError: the device asked for is not available on this machine.
        """
        import torch

        if self.device == "auto":
            return "cuda" if torch.cuda.is_available() else "cpu"
        if self.device.startswith("cuda"):
            index = int(self.device.partition(":")[2] or 0)
            if not torch.cuda.is_available() or index >= torch.cuda.device_count():
                raise ValueError(
                    f"device {self.device!r} is not available here (CUDA available: "
                    f"{torch.cuda.is_available()}, GPUs: {torch.cuda.device_count()}); "
                    "use device='auto' or 'cpu'"
                )
        if self.device == "mps" and not torch.backends.mps.is_available():
            raise ValueError("device 'mps' is not available here; use device='auto' or 'cpu'")
        return self.device

    @property
    def initial_labels(self) -> int:
        """Labels asked before RL starts."""
        return min(self.label_budget, round(self.label_budget * self.initial_label_fraction))

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict of every field but ``env_factory`` and ``panel_defaults``
        (``experimental`` as a dict of its fields)."""
        out = {
            f.name: getattr(self, f.name)
            for f in dataclasses.fields(self)
            if f.name not in ("env_factory", "panel_defaults")
        }
        out["clip_size"] = list(self.clip_size)
        out["reward_hidden_sizes"] = list(self.reward_hidden_sizes)
        out["experimental"] = dataclasses.asdict(self.experimental)
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any], **overrides: Any) -> Config:
        """Rebuild a config saved by :meth:`to_dict`, today's or an older one (see
        :func:`migrated`); unknown keys are refused. ``overrides`` may name
        ``Experimental`` fields too."""
        names = {f.name for f in dataclasses.fields(cls)}
        data = migrated({**data, **overrides})
        unknown = set(data) - names
        if unknown:
            raise ValueError(f"unknown config fields {sorted(unknown)}: saved by a newer version?")
        data["clip_size"] = tuple(data.get("clip_size", (160, 160)))
        data["reward_hidden_sizes"] = tuple(data.get("reward_hidden_sizes", (64, 64)))
        return cls(**data)


def _init_with_moved_fields(init: Callable[..., None]) -> Callable[..., None]:
    """``Config(explore_steps=...)``, as written before ``Experimental`` existed, still
    works: the value goes into ``experimental``, with a ``DeprecationWarning``."""

    @functools.wraps(init)
    def __init__(self: Config, *args: Any, **kwargs: Any) -> None:  # noqa: N807
        kwargs = {**_task_settings(args, kwargs), **kwargs}
        moved = {k: kwargs.pop(k) for k in sorted(set(kwargs) & EXPERIMENTAL_FIELDS)}
        if moved:
            shown = ", ".join(f"{k}={v!r}" for k, v in moved.items())
            warnings.warn(f"Config({shown}): these options moved into Config.experimental; "
                          f"write Config(experimental=Experimental({shown}))",
                          DeprecationWarning, stacklevel=2)
            given = kwargs.get("experimental") or Experimental()
            if isinstance(given, dict):
                given = Experimental(**given)
            kwargs["experimental"] = dataclasses.replace(given, **moved)
        init(self, *args, **kwargs)

    return __init__


def _task_settings(args: tuple[Any, ...], kwargs: dict[str, Any]) -> dict[str, Any]:
    """The fields the task's rules set (``Config.task_defaults``) for ``Config(*args,
    **kwargs)``: none of them given there."""
    from prefrl_nb.task_defaults import task_settings

    given = dict(zip((f.name for f in dataclasses.fields(Config)), args, strict=False))
    given.update(kwargs)
    if not given.get("task_defaults", True) or given.get("env_factory") is not None:
        return {}
    return task_settings(given.get("env_id", Config.env_id), given.get("algorithm", "ppo"),
                         given.get("total_timesteps", Config.total_timesteps), given)


Config.__init__ = _init_with_moved_fields(Config.__init__)  # type: ignore[method-assign]


def _check_off_policy(config: Config) -> None:
    """What an off-policy agent (SAC, TD3) does not do yet, said before it starts."""
    name = config.algorithm
    if config.scale_agent_reward is True:
        raise ValueError(
            f"scale_agent_reward=True divides by the running std of the return, which "
            f"{name} replays long after: set scale_agent_reward='auto' (off for {name}) or "
            "False; r̂ reaches the agent normalized (docs/method.md, 'Off-policy agents')")
    if config.normalize_observations:
        raise ValueError(f"normalize_observations is for on-policy agents; {name} reads raw "
                         "observations: set normalize_observations=False")
