"""``Experimental``: the options under measurement, each a change to the method that is not
the default yet."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Literal

from prefrl_nb.config.checks import number, optional_number, whole

NormalizeOn = Literal["recent", "recent+labels", "labels"]


@dataclass(frozen=True)
class Experimental:
    """Options under measurement: each changes the method, none is the default on every
    task (a task's rule sets some where they were measured to pay: ``prefrl_nb.task_defaults``).

    Set them as ``Config(experimental=Experimental(explore_steps=30_000))``. Every field's
    default is the method as the benchmarks report it; ``docs/method.md`` says what each
    option was measured to do and where it pays.
    """

    explore_steps: int = 0
    """Steps the agent first trains on novelty (distance to the 5th nearest observation of
    its rollout, or SAC's batch) instead of r̂, before any label is asked, as PEBBLE's
    pre-training; counted in ``total_timesteps``. Vector observations only. 0: none."""
    reward_input_norm: bool = False
    """Standardize the reward model's vector observations and Box actions by the first
    fit's labelled steps."""
    reward_temporal_crop: float | None = None
    """SURF's temporal crop: while fitting, a pair's segments are cut to one random length
    of at least this fraction, each at its own start. None: whole segments."""
    reward_val_fraction: float = 1.0 / math.e
    """Share of the labels each reward-model member holds out to adapt its L2 coefficient
    (the paper's 1/e); the rest is the member's bootstrap pool."""
    reward_l2_max: float = 1.0
    """Upper bound of the adapted L2 coefficient."""
    reward_l2_adapt: bool = True
    """Adapt the L2 coefficient at every epoch (the paper's refinement); False: it stays
    ``Config.reward_l2``."""
    normalize_on: NormalizeOn = "recent"
    """Steps r̂'s normalization is computed on: ``recent`` (the agent's recent steps),
    ``recent+labels`` (those and as many labelled steps) or ``labels`` (labelled steps
    only)."""
    agent_absorbing_ceiling: float | None = None
    """After a failure, the agent's r̂ of the absorbing state is at most −C, C this (in
    standard deviations of r̂; no more than ``Config.agent_absorbing_floor``). None: as
    fitted."""
    agent_absorbing_value: float | None = None
    """An ablation: the agent's r̂ of the absorbing state fixed at this value (normalized
    units; floor and ceiling then do not apply). None: as fitted."""
    lockstep_early_stopping: bool = False
    """Lockstep only: fits after the first stop early as fits beside a running agent do
    (``Config.fit_patience``); still reproducible, but not the full fits."""
    lockstep_fit_lag: int = 0
    """Lockstep only: rollouts the agent trains on while each fit after the first runs on
    the other core; the new r̂ is taken up that many rollouts after its round. Still
    reproducible. 0: the agent waits for each fit."""
    labeller_reliability: bool = False
    """Learn each labeller's rate of flipped answers with r̂ (Dawid–Skene style, see
    :mod:`prefrl_nb.reward.reliability`): an adversary's answers then count flipped, a
    random one's for little; ``wb.labellers()`` shows the rates. For many labellers."""

    def __post_init__(self) -> None:
        if not whole(self.explore_steps, lambda n: n >= 0):
            raise ValueError("explore_steps must be a whole number of steps >= 0 (0: no "
                             f"exploration), got {self.explore_steps!r}")
        if not isinstance(self.reward_input_norm, bool):
            raise ValueError(
                f"reward_input_norm must be True or False, got {self.reward_input_norm!r}")
        if not optional_number(self.reward_temporal_crop, lambda x: 0 < x <= 1):
            raise ValueError("reward_temporal_crop must be a fraction in (0, 1] (the shortest "
                             f"crop of a segment) or None, got {self.reward_temporal_crop!r}")
        if not number(self.reward_val_fraction, lambda x: 0 < x < 1):
            raise ValueError("reward_val_fraction must be the share of labels each member "
                             "holds out, in (0, 1) (the paper's 1/e ≈ 0.37), "
                             f"got {self.reward_val_fraction!r}")
        if not number(self.reward_l2_max, lambda x: 1e-6 <= x < math.inf):
            raise ValueError(f"reward_l2_max must be a number >= 1e-6, got {self.reward_l2_max}")
        if not isinstance(self.reward_l2_adapt, bool):
            raise ValueError(
                f"reward_l2_adapt must be True or False, got {self.reward_l2_adapt!r}")
        if self.normalize_on not in ("recent", "recent+labels", "labels"):
            raise ValueError("normalize_on must be 'recent', 'recent+labels' or 'labels', "
                             f"got {self.normalize_on!r}")
        if not optional_number(self.agent_absorbing_ceiling, lambda x: 0 < x < math.inf):
            raise ValueError("agent_absorbing_ceiling must be a positive number (standard "
                             "deviations of r̂) no larger than agent_absorbing_floor, or None, "
                             f"got {self.agent_absorbing_ceiling!r}")
        if not optional_number(self.agent_absorbing_value, math.isfinite):
            raise ValueError("agent_absorbing_value must be a finite number (standard "
                             f"deviations of r̂) or None, got {self.agent_absorbing_value!r}")
        if not isinstance(self.lockstep_early_stopping, bool):
            raise ValueError("lockstep_early_stopping must be True or False, "
                             f"got {self.lockstep_early_stopping!r}")
        if not isinstance(self.labeller_reliability, bool):
            raise ValueError("labeller_reliability must be True or False, "
                             f"got {self.labeller_reliability!r}")
        if not whole(self.lockstep_fit_lag, lambda n: n >= 0):
            raise ValueError("lockstep_fit_lag must be a whole number of rollouts >= 0 "
                             f"(0: the agent waits for each fit), got {self.lockstep_fit_lag!r}")


EXPERIMENTAL_FIELDS: frozenset[str] = frozenset(f.name for f in dataclasses.fields(Experimental))
"""Names of the ``Experimental`` fields (flat ``Config`` fields in sessions saved before
the group existed)."""
