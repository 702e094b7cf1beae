"""The benchmark grid: variants, rows and the named grids, checked before anything runs."""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

CONVERGED_STEPS = 1_000_000
"""Steps of the converged reference (the zoo's budget for its tuned MuJoCo entries)."""


@dataclass(frozen=True)
class Variant:
    """How one row is trained: a learned-reward session, or PPO on the true reward."""

    name: str
    kind: Literal["prefrl", "ppo-default", "true-reward", "ppo-tuned", "imitation", "random"]
    """``prefrl``: a session with a PerfectTeacher; ``ppo-default``: the session's
    algorithm with SB3's defaults on the true reward; ``true-reward``: the algorithm and
    settings of the variant's ``overrides`` on the true reward (``sac-true``: a SAC
    session's own agent without the learned reward); ``ppo-tuned``: PPO with the
    published tuned hyperparameters (``prefrl_nb.rl.hyperparameters.TUNED_PPO``);
    ``imitation``: the imitation library's PreferenceComparisons with synthetic labels,
    in its own virtual environment (``bench/vs_imitation.py``); ``random``: uniformly random
    actions, trained on nothing (a normalized score's floor)."""
    doc: str
    """One line for ``grids`` and the report."""
    overrides: dict[str, Any] = field(default_factory=dict)
    """``Config`` fields this variant sets (ablations)."""
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    """Extra ``gymnasium.make`` arguments for training; the final evaluation is on the
    standard task."""
    families: tuple[str, ...] | None = None
    """Tasks it applies to (e.g. ``("Hopper",)``); None: all."""
    steps: int | None = None
    """Fixed training steps (the converged reference), whatever the grid says."""
    imitation_setting: Literal["basic", "ensemble"] | None = None
    """``imitation`` only: ``basic`` (one reward net, random fragment pairs) or
    ``ensemble`` (a RewardEnsemble, pairs chosen by its disagreement)."""
    fixed_horizon: bool = False
    """``imitation`` only: train on seals' fixed-horizon version of the task."""
    agent_settings: Literal["zoo"] | None = None
    """``prefrl`` only: the session's agent takes the zoo's PPO hyperparameters for the task
    (``TUNED_PPO`` without its VecNormalize) instead of SB3's defaults."""
    ppo_settings: Literal["zoo", "paper"] = "zoo"
    """``ppo-tuned`` only: rl-baselines3-zoo's per-task entry (``TUNED_PPO``) or the PPO
    paper's MuJoCo settings (``PAPER_MUJOCO_PPO``)."""
    versus: tuple[str, ...] = ()
    """``imitation`` only: the prefrl-nb variants its rows are compared with, same env,
    steps, labels and seed (``bench.report.versus_imitation``)."""

    @property
    def is_baseline(self) -> bool:
        """Trained on the true reward, or on nothing: uses no labels."""
        return self.kind in ("ppo-default", "true-reward", "ppo-tuned", "random")

    @property
    def own_fields(self) -> set[str]:
        """The ``Config`` fields this variant sets itself."""
        return (set(self.overrides) | ({"algorithm_kwargs"} if self.agent_settings else set())
                | ({"env_kwargs"} if self.env_kwargs else set()))

    def ppo_hyperparameters(self, env_id: str) -> dict[str, Any] | None:
        """A ``ppo-tuned`` variant's PPO settings for ``env_id``; None for other kinds.

        Raises:
            ValueError: the zoo publishes none for that task.
        """
        from bench.baselines import paper_ppo_hyperparameters
        from prefrl_nb.rl.hyperparameters import tuned_ppo_hyperparameters

        if self.kind != "ppo-tuned":
            return None
        lookup = tuned_ppo_hyperparameters if self.ppo_settings == "zoo" else (
            paper_ppo_hyperparameters)
        return lookup(env_id)

    @property
    def is_session(self) -> bool:
        """A prefrl-nb session."""
        return self.kind == "prefrl"


_UNHEALTHY = ("Hopper", "Walker2d", "Ant", "Humanoid")  # envs with terminate_when_unhealthy
_MUJOCO = ("Hopper", "HalfCheetah", "Walker2d", "Ant", "Humanoid", "Swimmer", "Reacher",
           "InvertedPendulum", "InvertedDoublePendulum", "Pusher")
"""Tasks the PPO paper's MuJoCo settings are published for (continuous actions)."""
_SEALS = ("CartPole", "Hopper", "HalfCheetah", "Walker2d", "Ant", "Humanoid", "Swimmer")
"""Tasks seals 0.2 has a fixed-horizon version of."""

SAC_SETTINGS: dict[str, Any] = {
    "train_freq": 4, "gradient_steps": 1, "batch_size": 256, "learning_starts": 100,
    "policy_kwargs": {"net_arch": [64, 64]},
}
"""The grid's SAC agent (variants ``sac``, ``sac-true`` and ``sac-true-1M``): SB3's SAC
with a gradient step every four env steps on 64×64 nets (SB3's defaults: every step,
256×256), what two shared cores afford for 100k-step Hopper rows; the cost scan behind it
is ``bench/bench_sac_settings.py`` (method.md, "Off-policy agents")."""

SAC_SB3_SETTINGS: dict[str, Any] = {
    "train_freq": 1, "gradient_steps": 1, "batch_size": 256, "learning_starts": 100,
    "policy_kwargs": {"net_arch": [256, 256]},
}
"""SB3's own SAC defaults, written out (variants ``sac-sb3`` and ``sac-sb3-true``): a
gradient step per env step on 256×256 nets, ~2.5× SAC_SETTINGS' CPU per step. On Hopper at
100k steps SAC_SETTINGS' true-reward agent reached 242 (seed 20) and these 828
(``docs/results/sac_settings.jsonl``): what a 100k-step SAC row needs to learn at all."""

SAC_ZOO_SETTINGS: dict[str, Any] = {**SAC_SB3_SETTINGS, "learning_starts": 10_000}
"""rl-baselines3-zoo's SAC for the MuJoCo tasks (``hyperparameters/sac.yml``: SB3's defaults
with ``learning_starts: 10000``, its published 1M-step scores; variants ``sac-zoo`` and
``sac-zoo-true``): the first 10,000 steps are random actions, as PEBBLE's unsupervised phase
is a time of exploring. SAC_SB3_SETTINGS' true-reward agent, learning from the 100th step,
stayed near 300 on Hopper at 100k steps (seeds 21 and 22: 515 and 308)."""

VARIANTS: dict[str, Variant] = {v.name: v for v in (
    Variant("prefrl", "prefrl", "learned reward, PerfectTeacher, the defaults"),
    Variant("sac", "prefrl", "an off-policy session: SAC (SAC_SETTINGS: a gradient step "
            "every four env steps, 64×64 nets) on a replay buffer scored by the current r̂",
            overrides={"algorithm": "sac", "algorithm_kwargs": SAC_SETTINGS}),
    Variant("sac-true", "true-reward", "SAC on the true reward with the sac variant's "
            "settings (SAC_SETTINGS) and steps: what a SAC session is divided by",
            overrides={"algorithm": "sac", "algorithm_kwargs": SAC_SETTINGS}),
    Variant("sac-true-1M", "true-reward", "sac-true for 1M steps: SAC's converged "
            "reference on these settings", steps=CONVERGED_STEPS,
            overrides={"algorithm": "sac", "algorithm_kwargs": SAC_SETTINGS}),
    Variant("sac-sb3", "prefrl", "an off-policy session: SAC with SB3's own defaults "
            "(SAC_SB3_SETTINGS: a gradient step per env step, 256×256 nets) on a replay "
            "buffer scored by the current r̂",
            overrides={"algorithm": "sac", "algorithm_kwargs": SAC_SB3_SETTINGS}),
    Variant("sac-sb3-true", "true-reward", "SAC on the true reward with the sac-sb3 "
            "variant's settings (SAC_SB3_SETTINGS) and steps: what a sac-sb3 session is "
            "divided by", overrides={"algorithm": "sac", "algorithm_kwargs": SAC_SB3_SETTINGS}),
    Variant("sac-zoo", "prefrl", "an off-policy session: rl-baselines3-zoo's SAC for MuJoCo "
            "(SAC_ZOO_SETTINGS: SB3's defaults, random actions for the first 10,000 steps) "
            "on a replay buffer scored by the current r̂",
            overrides={"algorithm": "sac", "algorithm_kwargs": SAC_ZOO_SETTINGS}),
    Variant("sac-zoo-true", "true-reward", "SAC on the true reward with the sac-zoo "
            "variant's settings (SAC_ZOO_SETTINGS) and steps: what a sac-zoo session is "
            "divided by", overrides={"algorithm": "sac", "algorithm_kwargs": SAC_ZOO_SETTINGS}),
    Variant("random-queries", "prefrl", "queries chosen at random, not by disagreement",
            overrides={"query_selection": "random"}),
    Variant("ensemble-1", "prefrl", "one reward model instead of an ensemble of three",
            overrides={"n_members": 1}),
    Variant("agent-zoo", "prefrl", "the agent with rl-baselines3-zoo's tuned PPO "
            "hyperparameters for the task (as ppo-tuned, without VecNormalize)",
            agent_settings="zoo"),
    Variant("agent-zoo-norm", "prefrl", "agent-zoo with the agent's observations "
            "standardized by running statistics, as the zoo's VecNormalize does "
            "(normalize_observations; r̂ scaled as the session scales it)",
            agent_settings="zoo", overrides={"normalize_observations": True}),
    Variant("agent-zoo-vecnorm", "prefrl", "agent-zoo-norm with the agent's reward also "
            "divided by its return's running std on every task (scale_agent_reward=True): "
            "what the zoo's VecNormalize, which normalizes rewards too, gives its agent",
            agent_settings="zoo",
            overrides={"normalize_observations": True, "scale_agent_reward": True}),
    Variant("agent-zoo-norm-lag-3", "prefrl", "agent-zoo-norm with every fit after the "
            "first run beside the agent and taken up three rollouts after its round "
            "(lockstep_fit_lag=3, as fit-lag-3)", agent_settings="zoo",
            overrides={"normalize_observations": True, "lockstep_fit_lag": 3}),
    Variant("agent-zoo-norm-explore-30k", "prefrl", "agent-zoo-norm with the agent first "
            "training 30,000 steps on novelty before the first labels (explore_steps=30000, "
            "as explore-30k)", agent_settings="zoo",
            overrides={"normalize_observations": True, "explore_steps": 30_000}),
    Variant("obs-norm", "prefrl", "SB3's defaults with the agent's observations "
            "standardized by running statistics (normalize_observations)",
            overrides={"normalize_observations": True}),
    Variant("absorbing-floor", "prefrl", "the agent's r̂_abs taken as at least −5 (five "
            "standard deviations of r̂ below its mean) where a failure brings the absorbing "
            "state's value: today's default, kept so that its rows count as prefrl",
            overrides={"agent_absorbing_floor": 5.0}),
    Variant("no-absorbing-floor", "prefrl", "the agent's r̂_abs as fitted, however low "
            "(agent_absorbing_floor=None, the default before 2026-12-17)",
            overrides={"agent_absorbing_floor": None}),
    Variant("absorbing-ceiling-3", "prefrl", "the agent's r̂_abs taken as at most −3 (and "
            "at least −5, the floor): a failure costs at least three standard deviations of "
            "r̂ below an average step (agent_absorbing_ceiling=3)",
            overrides={"agent_absorbing_ceiling": 3.0}),
    Variant("absorbing-zero", "prefrl", "the agent's r̂_abs fixed at 0 (an average step) "
            "whatever the labels made of it; segments still show the failure "
            "(agent_absorbing_value=0)", overrides={"agent_absorbing_value": 0.0}),
    Variant("temporal-crop", "prefrl", "SURF's temporal cropping of the labelled segments "
            "while fitting: each pair cut to a random length of at least half its segments, "
            "at random starts (reward_temporal_crop=0.5)",
            overrides={"reward_temporal_crop": 0.5}),
    Variant("lockstep-early-stopping", "prefrl", "every fit after the first stops once "
            "the held-out loss has not improved for fit_patience epochs, as refits beside "
            "a running agent do (lockstep_early_stopping)",
            overrides={"lockstep_early_stopping": True}),
    Variant("fit-lag-3", "prefrl", "every fit after the first runs in the fit process "
            "while the agent trains on, and is taken up three rollouts after its round "
            "(lockstep_fit_lag=3): the agent does not wait for fits",
            overrides={"lockstep_fit_lag": 3}),
    Variant("no-l2-adapt", "prefrl", "the reward model's L2 coefficient fixed at its "
            "initial value, not adapted to the validation loss",
            overrides={"reward_l2_adapt": False}),
    Variant("offline-labels", "prefrl", "every label asked before training starts, none "
            "online (initial_label_fraction=1)", overrides={"initial_label_fraction": 1.0}),
    Variant("segments-2", "prefrl", "segments of two steps (the shortest a session takes; "
            "the paper's ablation used one) instead of the task's default length",
            overrides={"segment_length": 2}),
    Variant("env-termination", "prefrl", "the env's own termination, no absorbing state",
            overrides={"termination": "env"}),
    Variant("scale-reward", "prefrl",
            "the agent's reward divided by the running std of its discounted return on "
            "every task (the default 'auto' does so on tasks that can fail)",
            overrides={"scale_agent_reward": True}),
    Variant("unscaled", "prefrl", "the agent trains on r̂ as it is, not scaled by its "
            "return's running std", overrides={"scale_agent_reward": False}),
    Variant("input-norm", "prefrl",
            "the reward model's observations and Box actions standardized by the first fit's "
            "labelled steps (actions too since 2026-12-19)",
            overrides={"reward_input_norm": True}),
    Variant("no-input-norm", "prefrl",
            "the reward model's inputs as the env gives them (reward_input_norm=False): on "
            "Reacher, whose default standardizes them, the method before that rule",
            overrides={"reward_input_norm": False}),
    Variant("input-norm-val15", "prefrl",
            "input-norm, with each reward-model member holding out 15 % of the labels for "
            "its L2 controller instead of the paper's 1/e (more labels to fit)",
            overrides={"reward_input_norm": True, "reward_val_fraction": 0.15}),
    Variant("input-norm-explore-30k", "prefrl",
            "input-norm with the agent first training 30,000 steps on novelty before the "
            "first labels (reward_input_norm=True, explore_steps=30000)",
            overrides={"reward_input_norm": True, "explore_steps": 30_000}),
    Variant("normalize-labels", "prefrl",
            "r̂ normalized on the agent's recent steps and as many labelled steps",
            overrides={"normalize_on": "recent+labels"}),
    Variant("normalize-labels-only", "prefrl",
            "r̂ normalized on the labelled segments' steps only, not on the agent's",
            overrides={"normalize_on": "labels"}),
    Variant("explore-30k", "prefrl",
            "the agent first trains 30,000 steps on novelty (each step's distance to its "
            "5th nearest neighbour among the rollout's observations), unsupervised "
            "pre-training as PEBBLE's, before the first labels are asked on its clips "
            "(explore_steps=30000, counted in the run's steps)",
            overrides={"explore_steps": 30_000}),
    Variant("explore-30k-lag-3", "prefrl",
            "explore-30k with every fit after the first run beside the agent, taken up "
            "three rollouts after its round (explore_steps=30000, lockstep_fit_lag=3)",
            overrides={"explore_steps": 30_000, "lockstep_fit_lag": 3}),
    Variant("small-first-batch", "prefrl",
            "a person's shorter wait: 7 % of the budget asked before RL (49 of 700, the "
            "default 25 %: 175), the agent exploring 30,000 steps first so the first "
            "labels' clips are of varied behaviour (initial_label_fraction=0.07, "
            "explore_steps=30000)",
            overrides={"initial_label_fraction": 0.07, "explore_steps": 30_000}),
    Variant("no-early-termination", "prefrl",
            "trained with terminate_when_unhealthy=False (fixed-length episodes)",
            env_kwargs={"terminate_when_unhealthy": False}, families=_UNHEALTHY),
    Variant("ppo-default", "ppo-default", "PPO on the true reward, SB3's defaults"),
    Variant("ppo-tuned", "ppo-tuned", "PPO on the true reward, rl-baselines3-zoo's tuned "
            "hyperparameters (VecNormalize on MuJoCo)"),
    Variant("ppo-tuned-1M", "ppo-tuned", "ppo-tuned for 1M steps: the converged reference",
            steps=CONVERGED_STEPS),
    Variant("ppo-paper", "ppo-tuned", "PPO on the true reward, the PPO paper's MuJoCo "
            "settings (VecNormalize, step size annealed)", ppo_settings="paper",
            families=_MUJOCO),
    Variant("ppo-paper-1M", "ppo-tuned", "ppo-paper for 1M steps: the converged reference",
            ppo_settings="paper", families=_MUJOCO, steps=CONVERGED_STEPS),
    Variant("random-policy", "random", "uniformly random actions, no training: the floor "
            "of a normalized score, (R − R_random) ÷ (R_PPO − R_random), where returns are "
            "negative (Reacher)"),
    Variant("imitation-basic", "imitation", "imitation's PreferenceComparisons: one reward "
            "net, random fragment pairs", imitation_setting="basic",
            versus=("prefrl", "fit-lag-3")),
    Variant("imitation-ensemble", "imitation", "imitation's PreferenceComparisons: "
            "RewardEnsemble, active selection by disagreement", imitation_setting="ensemble",
            versus=("prefrl", "fit-lag-3")),
    Variant("imitation-basic-seals", "imitation", "imitation-basic trained on seals' "
            "fixed-horizon task", imitation_setting="basic", fixed_horizon=True,
            families=_SEALS, versus=("prefrl", "no-early-termination")),
    Variant("imitation-ensemble-seals", "imitation", "imitation-ensemble trained on seals' "
            "fixed-horizon task", imitation_setting="ensemble", fixed_horizon=True,
            families=_SEALS, versus=("prefrl", "no-early-termination")),
)}
"""Every variant a row can name. Add an ablation here: a name, ``kind="prefrl"`` and the
``Config`` fields it changes."""


def family(env_id: str) -> str:
    """``Hopper-v5`` → ``Hopper`` (namespaces dropped: ``ALE/Pong-v5`` → ``Pong``)."""
    return env_id.split("/")[-1].split("-v")[0]


# --------------------------------------------------------------------------- rows and grids
@dataclass(frozen=True)
class Row:
    """One run of the grid. Its key is (env, steps, labels, seed, variant)."""

    env: str
    steps: int
    labels: int
    """Label budget; 0 for baselines (they use none, so one baseline row serves every
    budget)."""
    seed: int
    variant: str

    @property
    def key(self) -> tuple[str, int, int, int, str]:
        return (self.env, self.steps, self.labels, self.seed, self.variant)

    @property
    def slug(self) -> str:
        """A file-name-safe name of the row."""
        text = f"{self.env}-{self.steps}-{self.labels}-s{self.seed}-{self.variant}"
        return re.sub(r"[^A-Za-z0-9._-]", "_", text)

    def describe(self) -> str:
        labels = "" if self.labels == 0 else f" {self.labels} labels"
        return f"{self.env} {steps_text(self.steps)}{labels} seed {self.seed} {self.variant}"


def make_row(env: str, steps: int, labels: int, seed: int, variant: str) -> Row:
    """The row for these axes, with the variant's fixed steps and no labels for baselines."""
    v = variant_named(variant)
    return Row(env=env, steps=v.steps or steps, labels=0 if v.is_baseline else labels,
               seed=seed, variant=variant)


# --------------------------------------------------------------------------- the method a row ran
ABSENT_MEANS: dict[str, Any] = {"scale_agent_reward": False, "agent_absorbing_floor": None,
                                "normalize_observations": False, "explore_steps": 0,
                                "lockstep_fit_lag": 0, "reward_input_norm": False}
"""What a saved config without one of these fields ran with: the fields whose default
changed after they were added (``normalize_observations``, ``explore_steps``,
``lockstep_fit_lag``, ``reward_input_norm``: on some tasks, by
``prefrl_nb.task_defaults``). A field missing from an older row otherwise ran with
today's default (a new field's default keeps the behaviour from before it)."""

_NOT_METHOD = frozenset({"checkpoint_every", "clip_fps", "clip_size", "prefetch",
                         "render_clips", "panel_defaults", "env_factory"})
"""Config fields that do not change what a row learns."""

_BASELINE_METHOD = ("env_id", "env_kwargs", "algorithm", "algorithm_kwargs",
                    "total_timesteps", "seed", "device")
"""The fields a baseline (PPO on the true reward) depends on."""

_IMITATION_METHOD = (*_BASELINE_METHOD, "label_budget", "segment_length", "n_members",
                     "oversampling", "initial_label_fraction")
"""The fields an imitation row takes from the config (``bench/vs_imitation.py``)."""


def method_differences(row: dict[str, Any]) -> dict[str, Any]:
    """The fields in which the method a results row ran differs from what the same row
    would run today (its variant and ``--set`` overrides on today's ``Config``), with the
    row's values: ``{}`` when it is today's method.

    Rows are the same run when their key and their method agree: after a default changes,
    the runner runs the rows again and the report lists the older ones apart, named by
    what differed (e.g. ``prefrl [scale_agent_reward=False]``).
    """
    from prefrl_nb.config import flat

    name = row["variant"]
    if name not in VARIANTS or "config" not in row:
        return {}
    try:
        today, _ = build_row_config(Row(env=row["env"], steps=int(row["steps"]),
                                        labels=int(row["labels"]), seed=int(row["seed"]),
                                        variant=name), row.get("overrides", {}))
    except (TypeError, ValueError):
        if crashed(row):
            return {}  # a crash of a config today's code refuses too: the same run
        raise
    now = flat(today.to_dict())
    saved = flat(row["config"])
    kind = VARIANTS[name].kind
    fields = (_BASELINE_METHOD if VARIANTS[name].is_baseline else
              _IMITATION_METHOD if kind == "imitation" else
              [f for f in now if f not in _NOT_METHOD])
    out = {}
    for f in fields:
        theirs = saved.get(f, ABSENT_MEANS.get(f, now[f]))
        if f == "scale_agent_reward" and now[f] == "auto" and isinstance(theirs, bool):
            # True or False ran "auto"'s method where it resolves to the same: "auto"
            # scales once a failure brings the absorbing state's value. What the row
            # recorded of its own failures says so (its lowest r̂_abs, from 2026-12-16;
            # its own "scaled" only repeats True or False); older rows: the probe.
            if "lowest_absorbing_value" in row:
                would_scale = row["lowest_absorbing_value"] is not None
            else:
                would_scale = auto_scales(today)
            if theirs == would_scale:
                continue
        if f == "agent_absorbing_floor" and not _floor_bound(row, saved, theirs, now[f], today):
            continue  # no failure brought r̂_abs below either floor: the same run
        if f == "segment_length" and theirs is None and now[f] is None:
            # Both the env's default: the length that default gave then (rows record it
            # from 2026-12-15; older ones ran today's rule, which was the same for them).
            used = row.get("segment_length_used")
            if used is not None and used != default_segment_length_of(today):
                out[f] = used
            continue
        if _jsonable(theirs) != _jsonable(now[f]):
            out[f] = theirs
    return out


def _floor_bound(row: dict[str, Any], saved: dict[str, Any], theirs: Any, ours: Any,
                 today: Any) -> bool:
    """Whether the row's ``agent_absorbing_floor`` and today's could have given its agent
    different rewards: some r̂_abs it was given lay below the higher of the two floors.
    Rows record the lowest (from 2026-12-17); before, a row under ``"auto"`` scaling that
    never scaled had no failure reach its agent at all. ``today``: the row's config today."""
    if theirs == ours:
        return False
    floors = [float(f) for f in (theirs, ours) if f is not None]
    if "lowest_absorbing_value" in row:
        lowest = row["lowest_absorbing_value"]
        return lowest is not None and lowest < -min(floors)
    if saved.get("termination", "absorb") != "absorb":
        return False
    if saved.get("scale_agent_reward") == "auto" and "agent_reward_scaled" in row:
        return bool(row["agent_reward_scaled"])
    # Nothing recorded: by whether the task fails within a first rollout of random actions
    # (HalfCheetah and Reacher never do; a task that fails only later would be missed).
    return auto_scales(today)


@contextlib.contextmanager
def _task_env(env_id: str, env_kwargs: str) -> Iterator[Any]:
    """The task's env as a session makes it (``env_kwargs`` as sorted JSON), closed after."""
    from prefrl_nb.config import Config
    from prefrl_nb.envs.make import make_env

    env = make_env(Config(env_id=env_id, env_kwargs=json.loads(env_kwargs)))
    try:
        yield env
    finally:
        env.close()


@functools.cache
def _default_segment_length(env_id: str, env_kwargs: str) -> int:
    from prefrl_nb.envs.make import default_segment_length

    with _task_env(env_id, env_kwargs) as env:
        return default_segment_length(env)


def default_segment_length_of(config: Any) -> int:
    """The segment length a session of ``config`` gets without ``segment_length``."""
    return _default_segment_length(config.env_id, json.dumps(config.env_kwargs, sort_keys=True))


@functools.cache
def _fails_within(env_id: str, env_kwargs: str, termination: str, steps: int) -> bool:
    if termination != "absorb":
        return False
    with _task_env(env_id, env_kwargs) as env:
        env.action_space.seed(0)
        env.reset(seed=0)
        for _ in range(steps):
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            if terminated:
                return True
            if truncated:
                env.reset()
        return False


def auto_scales(config: Any, steps: int = 2048) -> bool:
    """Whether ``scale_agent_reward="auto"`` scales the agent's reward on this task: an
    episode fails within a first rollout of random actions (``Config.scale_agent_reward``).
    Used to recognise rows that ran True or False as today's method."""
    return _fails_within(config.env_id, json.dumps(config.env_kwargs, sort_keys=True),
                         config.termination, steps)


def _jsonable(value: Any) -> Any:
    return json.loads(json.dumps(value, sort_keys=True, default=str))


def build_row_config(row: Row, overrides: dict[str, Any]) -> tuple[Any, Any]:
    """The row's training config and the config of the task it is scored on.

    They differ only in the variant's ``env_kwargs``: the final evaluation is always on
    the standard task (with ``--set env_kwargs`` if given).
    """
    from prefrl_nb.config import EXPERIMENTAL_FIELDS, Config, Experimental

    v = variant_named(row.variant)
    base_kwargs = dict(overrides.get("env_kwargs", {}))
    fields = {**overrides, **v.overrides}
    fields["env_kwargs"] = {**base_kwargs, **v.env_kwargs}
    if v.agent_settings == "zoo":
        from prefrl_nb.rl.hyperparameters import zoo_agent

        # The zoo's hyperparameters; whether observations are normalized is the variant's.
        fields["algorithm_kwargs"] = {**zoo_agent(row.env)["algorithm_kwargs"],
                                      **fields.get("algorithm_kwargs", {})}
    if v.is_baseline:
        # A baseline is the agent its name says on every task, not the task's session agent.
        fields.setdefault("task_defaults", False)
    else:
        # Clips are for people; a PerfectTeacher reads the segments' true rewards.
        fields.setdefault("render_clips", False)
        fields.update(label_budget=row.labels, lockstep=True)
    # Variants and --set name experimental options flat, as they were written before the
    # group existed; they go into Config.experimental.
    # Only when one is set: a rule of the task's (prefrl_nb.task_defaults) may set the
    # group when the variant does not.
    experimental = {k: fields.pop(k) for k in sorted(set(fields) & EXPERIMENTAL_FIELDS)}
    if experimental:
        fields["experimental"] = Experimental(**experimental)
    train = Config(env_id=row.env, total_timesteps=row.steps, seed=row.seed, **fields)
    task = dataclasses.replace(train, env_kwargs=base_kwargs)
    return train, task


def runs_default(row: dict[str, Any]) -> bool:
    """Whether a session row of another variant than ``prefrl``, which ran today's method
    of its own variant (callers check ``not method_differences(row)`` first), is also
    today's default method: ``scale-reward`` on a task where the default ``auto`` scales,
    ``unscaled`` on one where it does not. Such a row counts as a ``prefrl`` row too."""
    v = VARIANTS.get(row["variant"])
    return (v is not None and v.is_session and row["variant"] != "prefrl"
            and "config" in row and not method_differences({**row, "variant": "prefrl"}))


def crashed(row: dict[str, Any]) -> bool:
    """A run that ended in an error (its row has an ``error``, ``"<type>: <message>"``):
    a failure of its setting, counted as one."""
    return bool(row.get("error"))


def done_keys(rows: Sequence[dict[str, Any]], *, with_crashes: bool = True,
              ) -> set[tuple[str, int, int, int, str]]:
    """The keys of the rows that ran today's method (see :func:`method_differences`),
    and the ``prefrl`` key of every row that ran today's default (:func:`runs_default`),
    as the report counts them.

    Args:
        rows: A results file's rows.
        with_crashes: A crashed run's row makes its key done (the crash is that seed's
            result); False: only finished runs do, so that the runner tries it again.
    """
    keys = set()
    for r in rows:
        if crashed(r) and not with_crashes:
            continue
        if not method_differences(r):
            keys.add(row_key(r))
            if runs_default(r):
                keys.add(row_key({**r, "variant": "prefrl"}))
    return keys


def row_key(row: dict[str, Any]) -> tuple[str, int, int, int, str]:
    """The key of a row read back from a results file."""
    return (row["env"], int(row["steps"]), int(row["labels"]), int(row["seed"]),
            row["variant"])


@dataclass(frozen=True)
class Grid:
    """A named set of rows: every (env, steps) setting × label budget × seed × variant."""

    name: str
    doc: str
    settings: tuple[tuple[str, int, tuple[int, ...]], ...]
    """(env, steps, label budgets)."""
    seeds: tuple[int, ...]
    variants: tuple[str, ...]

    def rows(self) -> list[Row]:
        return expand(self.settings, self.seeds, self.variants)


def expand(
    settings: Sequence[tuple[str, int, Sequence[int]]], seeds: Sequence[int],
    variants: Sequence[str],
) -> list[Row]:
    """All rows of a grid, each once, seed-major so that early rows cover every setting."""
    rows: dict[tuple[Any, ...], Row] = {}
    for seed in seeds:
        for env, steps, budgets in settings:
            for variant in variants:
                for labels in budgets:
                    row = make_row(env, steps, labels, seed, variant)
                    rows.setdefault(row.key, row)
    return list(rows.values())


_SEEDS = (0, 1, 2)
_BASELINES = ("ppo-default", "ppo-tuned")
GRIDS: dict[str, Grid] = {g.name: g for g in (
    Grid("quick", "classic control: CartPole and InvertedPendulum, 50k steps, 100 labels",
         (("CartPole-v1", 50_000, (100,)), ("InvertedPendulum-v5", 50_000, (100,))),
         _SEEDS, ("prefrl", *_BASELINES)),
    Grid("mujoco", "Hopper and HalfCheetah, 300k steps, 700 labels, with the converged "
         "reference", (("Hopper-v5", 300_000, (700,)), ("HalfCheetah-v5", 300_000, (700,))),
         _SEEDS, ("prefrl", *_BASELINES, "ppo-tuned-1M")),
    Grid("labels", "Hopper, 300k steps, label budgets from 175 to 1,400 (the paper's Figure 2)",
         (("Hopper-v5", 300_000, (175, 350, 700, 1400)),), _SEEDS, ("prefrl", *_BASELINES)),
    Grid("sac-hopper", "Hopper, 100k steps, 700 and 100 labels, fresh seeds 20-22: the "
         "SAC session, the same SAC on the true reward, and the PPO session",
         (("Hopper-v5", 100_000, (700, 100)),), (20, 21, 22), ("sac", "sac-true", "prefrl")),
    Grid("sac-hopper-sb3", "Hopper, 100k steps, 100 and 700 labels, fresh seeds 21-22: the "
         "SAC session at SB3's own cadence and the same SAC on the true reward (seed 20 chose "
         "the cadence)", (("Hopper-v5", 100_000, (100, 700)),), (21, 22),
         ("sac-sb3-true", "sac-sb3")),
    Grid("sac-hopper-zoo", "Hopper, 100k steps, 100 and 700 labels, fresh seeds 21-23: the "
         "SAC session with rl-baselines3-zoo's MuJoCo settings and the same SAC on the true "
         "reward", (("Hopper-v5", 100_000, (100, 700)),), (21, 22, 23),
         ("sac-zoo-true", "sac-zoo")),
    Grid("ablations", "Hopper, 300k steps, 700 labels: one change to the method at a time",
         (("Hopper-v5", 300_000, (700,)),), _SEEDS,
         ("prefrl", "random-queries", "ensemble-1", "no-l2-adapt", "offline-labels",
          "segments-2", "env-termination", "no-early-termination", *_BASELINES)),
)}


# --------------------------------------------------------------------------- validation
class GridError(ValueError):
    """A grid that cannot run; the message says which input is wrong and what to use."""


def variant_named(name: str) -> Variant:
    if name not in VARIANTS:
        raise GridError(f"unknown variant {name!r}: choose from {', '.join(VARIANTS)}")
    return VARIANTS[name]


def validate(rows: Sequence[Row], overrides: dict[str, Any]) -> None:
    """Refuse a grid before anything runs: unknown envs, variants that do not apply,
    bad budgets or ``--set`` fields.

    Raises:
        GridError: the first problem found.
    """
    import gymnasium as gym

    from prefrl_nb.config import Config
    from prefrl_nb.rl.hyperparameters import tuned_ppo_hyperparameters

    if not rows:
        raise GridError("the grid has no rows: give at least one env, seed and variant")
    names = {f.name for f in dataclasses.fields(Config)}
    fixed = {"env_id", "total_timesteps", "label_budget", "seed", "lockstep", "env_factory"}
    for name in overrides:
        if name not in names:
            raise GridError(f"--set {name}: Config has no such field")
        if name in fixed:
            raise GridError(f"--set {name}: set by the grid itself (use --env/--steps/"
                            "--labels/--seeds)")
    for env in sorted({r.env for r in rows}):
        if env.startswith("ALE/"):
            try:
                import ale_py
            except ImportError:
                raise GridError(f"{env} needs the atari extra: pip install "
                                "'prefrl-nb[atari]'") from None
            gym.register_envs(ale_py)
        try:
            gym.spec(env)
        except gym.error.Error as err:
            raise GridError(f"unknown env {env!r}: {err}") from None
    for row in rows:
        v = variant_named(row.variant)
        if v.families is not None and family(row.env) not in v.families:
            raise GridError(f"variant {v.name!r} applies to {', '.join(v.families)} only, "
                            f"not {row.env}")
        if v.kind == "ppo-tuned" or v.agent_settings == "zoo":
            lookup = tuned_ppo_hyperparameters if v.agent_settings else v.ppo_hyperparameters
            try:
                lookup(row.env)
            except ValueError as err:
                raise GridError(f"variant {v.name!r}: {err}") from None
        if row.steps < 1:
            raise GridError(f"steps must be positive, got {row.steps}")
        if not v.is_baseline and row.labels < 1:
            raise GridError(f"label budget must be at least 1, got {row.labels}")
        if v.kind == "imitation":
            from bench.vs_imitation import imitation_envs

            imitation_envs(row.env, fixed_horizon=v.fixed_horizon)  # GridError if none
            if overrides.get("env_kwargs") or overrides.get("algorithm", "ppo") != "ppo":
                raise GridError(f"variant {v.name!r} trains PPO on imitation's own task: "
                                "--set env_kwargs and algorithm do not apply to it")


def steps_text(n: int) -> str:
    """``300000`` → ``300k``, ``1000000`` → ``1M``."""
    return f"{n // 1_000_000}M" if n % 1_000_000 == 0 else (
        f"{n // 1000}k" if n % 1000 == 0 else str(n))
