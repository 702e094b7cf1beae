"""Settings a session takes because of its task, where measurements showed they pay.

``Config(env_id=...)`` starts from the same defaults on every task; a rule here replaces
some of them for the tasks it names, and only when the person set none of the fields the
rule sets (``Config(normalize_observations=False)`` on HalfCheetah keeps SB3's agent as
given). ``Config(task_defaults=False)`` takes no rule. The rules are applied when the
``Config`` is made, so a saved session's config holds the values it ran with, and
:meth:`Config.from_dict` (a resumed session, a results row) never applies a rule again.

Each rule names the measurement it rests on; ``docs/method.md`` ("Defaults by task
property") shows them in one table with the defaults every task has.
"""

from __future__ import annotations

from collections.abc import Callable, Collection
from dataclasses import dataclass
from typing import Any

from prefrl_nb.zoo import zoo_agent


@dataclass(frozen=True)
class TaskDefault:
    """One rule: settings for some tasks, taken when the person set none of ``fields``."""

    name: str
    families: tuple[str, ...]
    """Task families it applies to: the env id without its version (``"HalfCheetah"``)."""
    algorithms: tuple[str, ...]
    """The agents whose settings these are."""
    fields: tuple[str, ...]
    """The ``Config`` fields it sets, all or none."""
    settings: Callable[[str], dict[str, Any]]
    """The fields' values for an env id."""
    what: str
    """What it does, in a phrase (the method doc's table, a session's summary)."""
    evidence: str
    """The measurement it rests on."""
    min_steps: int = 0
    """The shortest session it applies to (``Config.total_timesteps``): a rule measured at
    300k steps is not taken by a 30k-step test or a notebook's short run."""

    def applies_to(self, env_id: str, algorithm: str, total_timesteps: int) -> bool:
        return (family(env_id) in self.families and algorithm in self.algorithms
                and total_timesteps >= self.min_steps)


def family(env_id: str) -> str:
    """A task's family: its id without namespace and version (``HalfCheetah-v5`` →
    ``HalfCheetah``)."""
    return env_id.split("/")[-1].split("-v")[0]


def _experimental(**options: Any) -> Callable[[str], dict[str, Any]]:
    """A rule's settings that are ``Config.experimental``: these options, the rest as
    ``Experimental`` has them (imported when a config is made: ``prefrl_nb.config``
    imports this module)."""
    def settings(env_id: str) -> dict[str, Any]:
        from prefrl_nb.config.experimental import Experimental

        return {"experimental": Experimental(**options)}

    return settings


TASK_DEFAULTS: tuple[TaskDefault, ...] = (
    TaskDefault(
        name="zoo-agent",
        families=("HalfCheetah",),
        algorithms=("ppo",),
        fields=("algorithm_kwargs", "normalize_observations"),
        settings=zoo_agent,
        what="rl-baselines3-zoo's tuned PPO (`zoo_agent(env_id)`) on observations "
             "standardized by running statistics",
        evidence="HalfCheetah-v5, 300k steps, 700 labels, tuning seeds 10–16: 4,262 ± 800 "
                 "(lowest 3,420, 7 runs) and 4,265 ± 414 (5 runs, another machine), against "
                 "about 1,000 with SB3's defaults; 0.94 and 0.97 of the zoo's tuned PPO on "
                 "the true reward at the same steps (variant agent-zoo-norm in "
                 "docs/results/halfcheetah*.jsonl)",
    ),
    TaskDefault(
        name="reward-input-norm",
        families=("Reacher",),
        algorithms=("ppo",),
        fields=("experimental",),
        settings=_experimental(reward_input_norm=True),
        what="the reward model's observations and Box actions standardized by the first "
             "fit's labelled steps (`Experimental(reward_input_norm=True)`)",
        evidence="Reacher-v5, 300k steps, 700 labels, normalized against SB3's PPO on the "
                 "true reward and random actions: fresh seeds 20–24 0.82 ± 0.10 (lowest "
                 "0.67) against 0.73 ± 0.15 without, higher on 4 of 5; tuning seeds 10–14 "
                 "higher on every seed of five (variant input-norm in "
                 "docs/results/fresh-reacher.jsonl and reacher-amd.jsonl); on CartPole and "
                 "Hopper it lost seeds, so it is Reacher's only. Reported on seeds 25–29 "
                 "beside runs without it (variant no-input-norm): 0.73 ± 0.11 against "
                 "0.69 ± 0.12, higher on 3 of 5",
    ),
    TaskDefault(
        name="explore-first",
        families=("Hopper",),
        algorithms=("ppo",),
        fields=("experimental",),
        settings=_experimental(explore_steps=30_000, lockstep_fit_lag=3),
        what="the agent first trains 30,000 steps on novelty before the first labels are "
             "asked on its clips, and in lockstep each fit after the first is taken up three "
             "rollouts after its round, as beside a running agent "
             "(`Experimental(explore_steps=30_000, lockstep_fit_lag=3)`); sessions of 300k "
             "steps or more",
        evidence="Hopper-v5, 300k steps: on tuning seeds 10–14 at 100 labels 3,126 ± 141 "
                 "(lowest 2,904) against the default's 1,881 ± 1,452 (lowest 401), at 350 "
                 "labels 2,780 ± 851 (lowest 1,275) against 1,958 ± 784 (lowest 1,100); then "
                 "on fresh seeds 20–24 at 700 labels 3,111 ± 414 (lowest 2,571) against "
                 "2,643 ± 973 (lowest 1,216), 1.65 (lowest 0.90) of SB3's PPO on the true "
                 "reward at the same steps against 1.46 (lowest 0.39) (variant "
                 "explore-30k-lag-3 in docs/results/hopper-small-amd.jsonl and "
                 "fresh-hopper.jsonl); on Walker2d's fresh seeds it was lower than the "
                 "default (1,038 against 1,467), so it is Hopper's only. Reported on seeds "
                 "25–29: 3,129 ± 186 at 100 labels (lowest 2,848), 2,666 ± 928 at 700 "
                 "(lowest 1,227, a run that fell at the end of training)",
        min_steps=300_000,
    ),
)
"""The rules, applied in order (no two of one task set the same field)."""


def task_settings(env_id: str, algorithm: str, total_timesteps: int,
                  given: Collection[str]) -> dict[str, Any]:
    """The fields the rules set for a config of ``env_id``, ``algorithm`` and
    ``total_timesteps`` in which the person set the fields ``given``: each rule that
    applies and of whose fields none is given."""
    out: dict[str, Any] = {}
    for rule in TASK_DEFAULTS:
        if (rule.applies_to(env_id, algorithm, total_timesteps)
                and not set(rule.fields) & set(given)):
            out.update(rule.settings(env_id))
    return out


def rules_taken(config: Any) -> list[TaskDefault]:
    """The rules whose settings ``config`` holds: what its task changed from the defaults
    every task has (whether the rule set them or the person set the same values)."""
    return [rule for rule in TASK_DEFAULTS
            if config.task_defaults
            and rule.applies_to(config.env_id, config.algorithm, config.total_timesteps)
            and all(getattr(config, f) == v for f, v in rule.settings(config.env_id).items())]
