"""One dataclass that configures a whole session."""

from __future__ import annotations

import dataclasses
import math
import os
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import gymnasium as gym

Algorithm = Literal["ppo", "a2c", "trpo"]
Termination = Literal["absorb", "env"]
QuerySelection = Literal["disagreement", "random"]
NormalizeOn = Literal["recent", "recent+labels", "labels"]

ALGORITHMS: tuple[str, ...] = ("ppo", "a2c", "trpo")
_DEVICE = re.compile(r"auto|cpu|cuda(:\d+)?|mps")

AUTO_TEACHER_ENV = "PREFRL_AUTO_TEACHER"
"""Environment variable naming a synthetic teacher that answers every labelling panel
(unattended notebooks); sessions run in lockstep while it is set (``Config.lockstep``)."""


@dataclass
class Config:
    """Everything that defines a session; saved in its database so it can be resumed."""

    env_id: str = "CartPole-v1"
    """Gymnasium id of the task (e.g. ``"Hopper-v5"``, ``"CartPole-v1"``)."""
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    """Extra keyword arguments for ``gymnasium.make``."""
    env_factory: Callable[[], gym.Env] | None = None
    """Builds the env instead of ``gymnasium.make(env_id)``; not saved (pass it again on open)."""
    true_reward: bool = True
    """The env's reward measures the task (plots and the teaching aid compare with it).
    False for a behaviour only the labels define: the env's reward is then ignored."""
    algorithm: Algorithm = "ppo"
    """RL algorithm trained on the learned reward: ``ppo``, ``a2c`` or ``trpo`` (sb3-contrib)."""
    algorithm_kwargs: dict[str, Any] = field(default_factory=dict)
    """Overrides of the algorithm's usual hyperparameters (SB3 constructor arguments), JSON
    values: a schedule as ``"lin_<x>"`` (x linearly down to 0) and an activation as
    ``"relu"``/``"tanh"``, as rl-baselines3-zoo writes them (``prefrl_nb.rl.agent_kwargs``)."""
    total_timesteps: int = 50_000
    """Environment steps the agent trains for."""
    label_budget: int = 100
    """Number of comparisons to ask for over the whole session."""
    initial_label_fraction: float = 0.25
    """Share of the budget asked on clips of the untrained policy before RL starts."""
    wait_for_initial_labels: bool = True
    """Hold RL until the initial labels are answered and r̂ is pre-fitted."""
    labels_done_at: float = 0.9
    """Fraction of ``total_timesteps`` by which the rest of the budget has been asked;
    queries come at a decreasing rate (∝ 1/√t) until then."""
    explore_steps: int = 0
    """Steps the agent first trains on novelty instead of r̂, before any label is asked
    (unsupervised pre-training, as PEBBLE does): each step's reward is its observation's
    distance to the 5th nearest of the rollout's observations (standardized), over the
    rollout's mean, a particle estimate of how much new ground the agent covers; a
    failure ends that stream (what follows is worth 0). The initial labels are then asked
    on the explorer's clips, and r̂ takes over. Counted in ``total_timesteps``; the label
    schedule starts when it ends. Vector observations only. 0: none, the initial labels
    are asked on the untrained policy's clips. Measured with 30,000 (variant
    ``explore-30k``, ``docs/benchmarks.md``): Hopper-v5, 300k steps, 100 labels, seeds
    10–14: 2,011 ± 680 against 1,881 ± 1,452, the agents that dived hop. Not the default:
    on tasks that never fail it does not pay (HalfCheetah-v5 at 700 labels, seeds 10–16,
    3,406 ± 1,308 against 4,262 ± 800, lower on five; Reacher-v5, seeds 10–14, −28.3 ±
    22.0 against −25.3 ± 11.0)."""
    max_labels_behind: int | None = None
    """Pause RL while more than this many asked queries wait for an answer (None: never)."""
    segment_length: int | None = None
    """Steps per segment; None: about 1.5 s of the env's own time, within [20, 60] and at
    most half an episode's time limit (Reacher: 25 of its 50 steps)."""
    clip_fps: float | None = None
    """Playback rate of clips; None: the segment plays in about 1.5 s."""
    clip_size: tuple[int, int] = (160, 160)
    """Clip width and height in pixels."""
    render_clips: bool | None = None
    """Render clips for queries. None: when the env can render and a viewer (the panel) is
    open, only the next pairs it will show; True: every pair, viewer or not; False: never."""
    prefetch: int = 2
    """Pairs kept ready ahead of the labeller."""
    n_members: int = 3
    """Reward-model ensemble size."""
    reward_hidden_sizes: tuple[int, ...] = (64, 64)
    """Hidden layers of each reward-model member (MLP on vector observations)."""
    reward_lr: float = 3e-4
    """Reward-model learning rate."""
    reward_input_norm: bool = False
    """Standardize the reward model's (vector) observations and Box actions by the first
    fit's labelled steps (``RewardEnsemble(input_norm=True)``). Off by default
    (``docs/benchmarks.md``, variant ``input-norm``): Reacher-v5 at 700 labels, seeds
    10–14, −13.5 ± 3.3 against the default's −25.3 ± 11.0 (better on every seed, still far
    below PPO on the true reward), but CartPole-v1 at 50 labels 353 on one seed of five
    where the default reaches 500 on all, and Hopper-v5 at 700 labels below the default on
    two seeds of three (840 and 1,858 against 1,491 and 3,212)."""
    reward_dropout: float = 0.0
    """Dropout inside each reward-model member."""
    reward_temporal_crop: float | None = None
    """SURF's temporal cropping, an augmentation for few labels: while fitting, each pair's
    two segments are cut to one random length of at least this fraction of them, each at
    its own random start (``RewardEnsemble(temporal_crop=...)``; variant
    ``temporal-crop``: 0.5). None: whole segments. Hopper-v5, seeds 10–12: 1,818 ± 963 at
    100 labels and 2,060 ± 1,064 at 350, against the default's 1,723 ± 964 and
    1,927 ± 1,186 (``docs/benchmarks.md``): within the seeds' spread, so not the default."""
    reward_val_fraction: float = 1.0 / math.e
    """The share of the labels each reward-model member holds out to adapt its L2
    coefficient (``RewardEnsemble(val_fraction=...)``): the paper's 1/e; the rest is each
    member's bootstrap pool. Variant ``input-norm-val15`` (with ``reward_input_norm``,
    0.15) on Reacher-v5 at 700 labels, seeds 10–14: −12.7 ± 2.8 against ``input-norm``'s
    −13.5 ± 3.3 (``docs/benchmarks.md``), within the seeds' spread."""
    reward_l2: float = 1e-4
    """Initial L2 coefficient of each reward-model member, adapted at every fit to keep the
    validation loss at 1.1–1.5× the training loss; 0 turns L2 regularization off."""
    reward_l2_max: float = 1.0
    """Upper bound of that coefficient. On a few hundred labels the adaptation meets the
    bound of 1 in every fit and flattens r̂ (``bench/bench_small_data_fit.py``); a lower one
    (e.g. 1e-3) is an experiment for small budgets, not yet the default."""
    reward_l2_adapt: bool = True
    """Adapt that coefficient at every epoch (the paper's refinement); False: it stays
    ``reward_l2`` (the ablation ``no-l2-adapt``)."""
    fit_patience: int | None = 5
    """Beside a running agent (the concurrent schedule), a refit stops once the reward
    model's held-out loss has not improved for this many epochs; None: every refit runs
    all its epochs. Each new label starts a refit from the last model, which is near its
    optimum already: on Hopper with a teacher answering once a second, full refits kept the
    spare core busy 42 % of the time and slowed the agent's own core by ~15 %
    (``bench/bench_profile.py``). Lockstep fits run in full unless
    ``lockstep_early_stopping``: their results are the ones the benchmarks and notebooks
    report.
    """
    normalize_on: NormalizeOn = "recent"
    """The steps r̂'s normalization (zero mean, unit std per member) is computed on.
    ``recent``: the agent's recent steps. ``recent+labels``: those and as many steps of the
    labelled segments. ``labels``: the labelled segments' steps only, a reference that
    changes with the labels and fits but not with what the agent does now (recent steps
    include the frozen absorbing steps after each failure, so their statistics follow the
    agent's failure rate). InvertedPendulum-v5, 50k steps, held-out seeds 10–14: 50 labels
    0.84 ± 0.37 of PPO against 0.56 ± 0.40 with ``recent``, 100 labels 0.94 ± 0.13 against
    0.37 ± 0.36 (``docs/benchmarks.md``, grid ``classic``); but CartPole-v1 at 50 labels
    0.86 ± 0.09 against 1.00. Experimental: it helps one task and hurts another."""
    agent_absorbing_floor: float | None = 5.0
    """Where the agent's reward takes the absorbing state's value γ·r̂_abs/(1−γ) after a
    failure, r̂_abs is taken as at least −B with B this (r̂ is normalized: B standard
    deviations below the mean of the steps it is normalized on, ``normalize_on``). r̂ and
    its plots are unchanged. Labels say only that failing is worse than living, not by
    how much; unbounded, r̂_abs reached −932 in a 50k-step CartPole session, against live
    steps' −2 … +2, and the agent learned to end episodes late rather than to balance.
    With B = 5, on held-out seeds 10–14 (``docs/benchmarks.md``, grids ``classic``,
    ``hopper``, ``walker``): CartPole-v1 and InvertedPendulum-v5 at 50 and 100 labels
    reach the task's maximum on all 20 rows (CartPole 444 and 432 on one seed each
    without); Walker2d-v5 at 700 labels 709 ± 60 against 571 ± 115 (seeds 10–12); Hopper-v5
    at 700 labels 2,640 ± 995 against 2,572 ± 1,025. Tasks that never fail (HalfCheetah,
    Reacher) are unchanged. None: r̂_abs as fitted (variant ``no-absorbing-floor``)."""
    agent_absorbing_ceiling: float | None = None
    """Where the agent's reward takes the absorbing state's value after a failure, r̂_abs is
    taken as at most −C with C this, after the floor (so C ≤ ``agent_absorbing_floor``): a
    failure costs at least C standard deviations of r̂ below an average step, for as long as
    the absorbing state lasts. A prior for few labels: few segments show a failure, and an
    agent for which a fall late in an episode costs little learns to dive forward and fall
    (Hopper-v5 at 100 labels, seeds 10 and 12: r̂_abs −1.68 and −1.51, the final policies
    fall after 180 steps). Measured with C = 3 (variant ``absorbing-ceiling-3``,
    ``docs/benchmarks.md``, results ``hopper-small-amd``): at 100 labels, seeds 10–14, the
    lowest seed rises (890 against 401) but the mean does not (1,744 ± 1,049 against 1,881 ±
    1,452): of the agents that fell, one stands through the episode (seed 12), one falls
    later (seed 10, after 404 steps), and two that hopped end lower; at 700 labels, seeds
    10–13, 2,577 ± 1,088 against 2,660 ± 873; CartPole-v1 and InvertedPendulum-v5 at 50
    labels reach the maximum on every seed, as without. None: as fitted (the default)."""
    agent_absorbing_value: float | None = None
    """An ablation: the agent's r̂_abs fixed at this value (normalized units; the floor
    and the ceiling then do not apply), whatever the labels made of it. 0 makes a failure worth an
    average step forever after, as a plain termination of normalized r̂ does, while the
    reward model still learns from segments that show the failure (variant
    ``absorbing-zero``). None: r̂_abs as fitted. Hopper-v5 at 700 labels, seeds 10–12:
    583 ± 146 with 0, against 2,640 ± 995 as fitted (``docs/benchmarks.md``)."""
    scale_agent_reward: bool | Literal["auto"] = "auto"
    """Divide the agent's reward by the running std of its discounted return, as SB3's
    ``VecNormalize(norm_reward=True)`` does (r̂, its plots and the best policy are
    unchanged: one positive factor per rollout). ``auto`` (the default): from the first
    rollout in which an episode failed, so on tasks that can end in failure (CartPole,
    InvertedPendulum, Hopper, Walker2d: the first rollout) and never on tasks that cannot
    (HalfCheetah, Reacher), nor with ``termination="env"``.

    Why: unscaled, normalized r̂ has unit std per step and a failure carries the absorbing
    state's value γ·r̂_abs/(1−γ), often −50 to −200: on InvertedPendulum PPO's value loss
    was ~1,000 against ~30 on the true reward, its critic explained nothing all run and the
    agent climbed slowly (``bench/bench_agent_stats.py``). Scaled, on held-out seeds 10–14,
    50k steps, fraction of PPO on the true reward: InvertedPendulum 1.00 on every seed at
    50 and 100 labels (0.56 and 0.37 unscaled), CartPole 0.98 and 0.97 (1.00 and 0.92);
    Hopper-v5, 300k steps, 700 labels, seeds 10–12: 1,402 / 3,003 / 3,310 against 1,175 /
    829 / 2,890 unscaled. Without failures there is no such value to tame, and on
    HalfCheetah scaling cost return on two seeds of three (980 / 1,058 / 802 against 885 /
    1,496 / 1,741; ``docs/benchmarks.md``, grids ``classic``, ``hopper``, ``halfcheetah``).
    True: scale from the first rollout on every task (the default from 2026-12-15 until
    ``auto``); False: the agent trains on r̂ as it is (the behaviour before)."""
    normalize_observations: bool = False
    """The agent reads its observations standardized by running statistics of the steps it
    collected, clipped to ±10, as SB3's ``VecNormalize(norm_obs=True)`` does for the zoo's
    tuned MuJoCo agents. The statistics live in the policy
    (:class:`prefrl_nb.rl.ObservationNormalizer`), so a saved or evaluated policy reads raw
    observations; they are updated between rollouts, after each update of the policy, from
    the rollout just trained on (first from the untrained policy's steps). r̂ always reads
    the raw observations. Vector observations only. With the zoo's hyperparameters
    (``prefrl_nb.rl.zoo_agent``) it took HalfCheetah-v5 (300k steps, 700 labels, seeds
    10–12) from 0.28 to 0.86 of the zoo's tuned PPO on the true reward; with SB3's defaults
    it gave 0.31 against 0.29 (``docs/benchmarks.md``)."""
    child_processes: bool = True
    """Fit the reward model and render clips in child processes, beside the agent rather
    than sharing its interpreter (see ``prefrl_nb.session.child``); False: in threads of this
    process (slower RL, but no processes to start)."""
    device: str = "auto"
    """Where the policy and the reward model compute: ``auto`` (CUDA when there is a GPU,
    else CPU), ``cpu``, ``cuda``, ``cuda:N`` or ``mps``. Worth a GPU on image observations
    (Atari); on vectors the nets are small enough that CPU is as fast."""
    query_selection: QuerySelection = "disagreement"
    """``disagreement``: ask about pairs whose P̂ varies most across members; or ``random``."""
    oversampling: int = 10
    """Candidate pairs considered per query asked."""
    termination: Termination = "absorb"
    """``absorb``: a failure leads to an absorbing state whose worth the labels decide; the
    agent's last reward is followed by that state's value forever, so ending early carries
    no reward of its own, and segments show the frozen aftermath (see ``prefrl_nb.envs.make``).
    ``env``: the env's own termination (what follows a failure is implicitly worth 0)."""
    absorb_steps: int | None = None
    """Frozen steps appended to a failed episode for segments (the agent never acts in
    them); None: one segment length."""
    buffer_steps: int = 20_000
    """Recent steps kept for cutting candidate segments (bounds memory)."""
    eval_every: int | None = None
    """Timesteps between deterministic evaluations on the true reward; None: 10 per run."""
    eval_episodes: int = 3
    """Episodes per evaluation."""
    checkpoint_every: float = 120.0
    """Seconds between checkpoints (and one on stop)."""
    seed: int = 0
    """Seed of the env, the agent, the reward model and query selection."""
    lockstep: bool | None = None
    """Reproducible schedule: the three processes take turns at fixed points (queries are
    made and answered, the fit for that label count is published, then RL runs to the
    next point), so a session with a synthetic teacher depends only on its seed. False:
    they run at the same time, as a person needs (the agent trains while you label).
    None: lockstep when ``PREFRL_AUTO_TEACHER`` is set (unattended notebooks), else not."""
    lockstep_rounds: int = 20
    """Lockstep only: rounds in which the labels after the initial batch are asked; each
    round's labels are answered and fitted before RL goes on."""
    lockstep_early_stopping: bool = False
    """Lockstep only: every fit after the first stops early as refits beside the agent do
    (``fit_patience``), starting from the last model. Still reproducible (the held-out loss
    decides, and it depends only on the seed), and the agent waits for shorter fits; but
    the fits, and so the run, differ from full ones (variant ``lockstep-early-stopping``).
    Hopper-v5, 300k steps, 700 labels, seeds 10–12: 2,266 ± 1,091 against 2,640 ± 995, and
    no wall time saved that shows (a lockstep row is mostly RL; ``docs/benchmarks.md``)."""
    lockstep_fit_lag: int = 0
    """Lockstep only: rollouts the agent trains on beside each fit after the first. The
    fit starts in the fit process at its round and is published at the start of the
    ``lockstep_fit_lag``-th rollout after it (or at the next round, if that comes first,
    or as training ends); the agent waits there only if it is not done. Still
    reproducible (the model changes at fixed points), and the fit uses the spare core
    instead of stopping the agent; but the agent trains on each round's new labels that
    many rollouts later (variant ``fit-lag-3``). 0: the agent waits for every fit.
    Measured with 3 (``docs/benchmarks.md``): Hopper-v5 no worse at 100, 350 and 700
    labels (seeds 10–14), a quarter less wall time at 700; HalfCheetah-v5 with the zoo's
    agent at 700 labels 3,904 ± 1,026 against 4,262 ± 800 (seeds 10–16) and 10 % less
    time, so not the default. Without child processes each fit is made in the agent's
    thread at its round and taken up as late: the same session as with them, no time
    saved."""
    panel_defaults: dict[str, Any] = field(default_factory=dict)
    """Keyword arguments for :meth:`Workbench.panel` (e.g. ``clip_scale``); not saved."""

    def __post_init__(self) -> None:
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
        if isinstance(self.explore_steps, bool) or not (
                isinstance(self.explore_steps, int)
                and 0 <= self.explore_steps < self.labels_done_at * self.total_timesteps):
            raise ValueError(
                "explore_steps must be a whole number of steps >= 0 (0: no exploration) and "
                "leave time to ask the labels, below labels_done_at × total_timesteps "
                f"({self.labels_done_at * self.total_timesteps:g}); got {self.explore_steps!r}")
        if not (self.reward_l2 >= 0 and math.isfinite(self.reward_l2)):
            raise ValueError(
                f"reward_l2 must be a number >= 0 (0: no L2 regularization), got {self.reward_l2}"
            )
        if not 1e-6 <= self.reward_l2_max < math.inf:
            raise ValueError(f"reward_l2_max must be a number >= 1e-6, got {self.reward_l2_max}")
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
        if self.normalize_on not in ("recent", "recent+labels", "labels"):
            raise ValueError(
                "normalize_on must be 'recent', 'recent+labels' or 'labels', "
                f"got {self.normalize_on!r}"
            )
        if not _optional_number(self.agent_absorbing_floor, lambda x: 0 < x < math.inf):
            raise ValueError("agent_absorbing_floor must be a positive number (standard "
                             f"deviations of r̂) or None, got {self.agent_absorbing_floor!r}")
        if not _optional_number(self.reward_temporal_crop, lambda x: 0 < x <= 1):
            raise ValueError("reward_temporal_crop must be a fraction in (0, 1] (the shortest "
                             f"crop of a segment) or None, got {self.reward_temporal_crop!r}")
        if not _optional_number(self.agent_absorbing_ceiling, lambda x: 0 < x < math.inf) or (
                self.agent_absorbing_ceiling is not None
                and self.agent_absorbing_floor is not None
                and self.agent_absorbing_ceiling > self.agent_absorbing_floor):
            raise ValueError("agent_absorbing_ceiling must be a positive number (standard "
                             "deviations of r̂) no larger than agent_absorbing_floor "
                             f"({self.agent_absorbing_floor!r}), or None, "
                             f"got {self.agent_absorbing_ceiling!r}")
        if not _optional_number(self.agent_absorbing_value, math.isfinite):
            raise ValueError("agent_absorbing_value must be a finite number (standard "
                             f"deviations of r̂) or None, got {self.agent_absorbing_value!r}")
        if not (isinstance(self.scale_agent_reward, bool) or self.scale_agent_reward == "auto"):
            raise ValueError(
                "scale_agent_reward must be 'auto', True or False, "
                f"got {self.scale_agent_reward!r}"
            )
        if not isinstance(self.normalize_observations, bool):
            raise ValueError("normalize_observations must be True or False, "
                             f"got {self.normalize_observations!r}")
        if isinstance(self.reward_val_fraction, bool) or not (
                isinstance(self.reward_val_fraction, int | float)
                and 0.0 < self.reward_val_fraction < 1.0):
            raise ValueError("reward_val_fraction must be the share of labels each member "
                             "holds out, in (0, 1) (the paper's 1/e ≈ 0.37), "
                             f"got {self.reward_val_fraction!r}")
        if not isinstance(self.reward_input_norm, bool):
            raise ValueError(
                f"reward_input_norm must be True or False, got {self.reward_input_norm!r}")
        if self.absorb_steps is not None and self.absorb_steps < 1:
            raise ValueError(f"absorb_steps must be at least 1, got {self.absorb_steps}")
        if self.n_members < 1:
            raise ValueError(f"n_members must be at least 1, got {self.n_members}")
        if self.lockstep_rounds < 1:
            raise ValueError(f"lockstep_rounds must be at least 1, got {self.lockstep_rounds}")
        if isinstance(self.lockstep_fit_lag, bool) or not (
                isinstance(self.lockstep_fit_lag, int) and self.lockstep_fit_lag >= 0):
            raise ValueError("lockstep_fit_lag must be a whole number of rollouts >= 0 "
                             f"(0: the agent waits for each fit), got {self.lockstep_fit_lag!r}")
        if self.lockstep not in (None, True, False):
            raise ValueError(f"lockstep must be True, False or None, got {self.lockstep!r}")
        if not isinstance(self.device, str) or not _DEVICE.fullmatch(self.device):
            raise ValueError(
                f"device must be 'auto', 'cpu', 'cuda', 'cuda:N' or 'mps', got {self.device!r}"
            )
        if self.prefetch < 1:
            raise ValueError(f"prefetch must be at least 1, got {self.prefetch}")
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
        """A JSON-ready dict of every field but ``env_factory`` and ``panel_defaults``."""
        out = {
            f.name: getattr(self, f.name)
            for f in dataclasses.fields(self)
            if f.name not in ("env_factory", "panel_defaults")
        }
        out["clip_size"] = list(self.clip_size)
        out["reward_hidden_sizes"] = list(self.reward_hidden_sizes)
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any], **overrides: Any) -> Config:
        """Rebuild a config saved by :meth:`to_dict` (unknown keys are refused)."""
        names = {f.name for f in dataclasses.fields(cls)}
        data = migrated(data)
        unknown = set(data) - names
        if unknown:
            raise ValueError(f"unknown config fields {sorted(unknown)}: saved by a newer version?")
        merged = {**data, **overrides}
        merged["clip_size"] = tuple(merged.get("clip_size", (160, 160)))
        merged["reward_hidden_sizes"] = tuple(merged.get("reward_hidden_sizes", (64, 64)))
        return cls(**merged)


def migrated(data: dict[str, Any]) -> dict[str, Any]:
    """A saved config (:meth:`Config.to_dict`) in today's field names:
    ``normalize_on_labels=True`` (before 2026-12-15) is ``normalize_on="recent+labels"``."""
    if "normalize_on_labels" not in data:
        return data
    data = dict(data)
    if data.pop("normalize_on_labels"):
        data["normalize_on"] = "recent+labels"
    return data


def _optional_number(value: Any, ok: Callable[[float], bool]) -> bool:
    """Whether ``value`` is None, or a real number (not a bool) for which ``ok`` holds."""
    if value is None:
        return True
    return not isinstance(value, bool) and isinstance(value, int | float) and bool(ok(value))
