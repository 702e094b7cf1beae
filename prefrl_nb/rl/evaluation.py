"""Measuring the agent on the true reward, and the baselines trained on it."""

from __future__ import annotations

import copy
import io
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecNormalize

from prefrl_nb.config import Config
from prefrl_nb.envs.make import make_env
from prefrl_nb.rl.agent import build_agent, load_agent, silent_logger


def evaluate_model(
    model: Any, config: Config, *, episodes: int = 5, seed: int | None = None,
    normalization: VecNormalize | None = None,
) -> float:
    """Mean true return of ``model``'s deterministic policy on the env with its own
    termination (the standard task, as RL on the true reward is scored).

    Args:
        model: The agent.
        config: Names the env (its ``env_kwargs`` too) and the seed.
        episodes: Episodes to average.
        seed: Seeds the evaluation env's first reset (default ``config.seed + 20_000``).
        normalization: The ``VecNormalize`` the agent was trained behind, if any: its
            observation statistics are used frozen (the agent never saw raw observations),
            and the return is the env's own, unnormalized.
    """
    return _evaluate(model, config, episodes, config.seed + 20_000 if seed is None else seed,
                     normalization)


def _evaluate(
    model: Any, config: Config, episodes: int, seed: int, normalization: VecNormalize | None,
) -> float:
    env = Monitor(make_env(config))
    env.reset(seed=seed)
    target: Any = env
    if normalization is not None:
        # The same start states as without normalization: the env was reset with the seed
        # above, and evaluate_policy's own reset continues from there in both cases.
        frozen = VecNormalize(DummyVecEnv([lambda: env]), training=False, norm_reward=False)
        frozen.obs_rms = copy.deepcopy(normalization.obs_rms)
        frozen.clip_obs, frozen.epsilon = normalization.clip_obs, normalization.epsilon
        target = frozen
    mean, _ = evaluate_policy(model, target, n_eval_episodes=episodes, deterministic=True)
    env.close()
    return float(np.asarray(mean))


def policy_bytes(model: Any) -> bytes:
    """``model``'s policy as SB3 saves one (its class's arguments and weights): what
    :class:`PolicyEvaluator` evaluates in another process. A millisecond for an MLP."""
    policy = model.policy
    out = io.BytesIO()
    # What BasePolicy.save writes, and the class, so that the receiver need not know it.
    torch.save({"cls": type(policy), "data": policy._get_constructor_parameters(),
                "state_dict": policy.state_dict()}, out)
    return out.getvalue()


class PolicyEvaluator:
    """Evaluates policies sent as :func:`policy_bytes`, as :func:`evaluate_model` would
    the model they came from (the same actions, so the same returns, to the bit on CPU).

    The policy object is built once and then only given new weights.
    """

    def __init__(self) -> None:
        self._policy: Any = None

    def __call__(self, data: bytes, config: Config, episodes: int, seed: int) -> float:
        saved = torch.load(io.BytesIO(data), map_location="cpu", weights_only=False)
        if self._policy is None or type(self._policy) is not saved["cls"]:
            self._policy = saved["cls"](**saved["data"])
        self._policy.load_state_dict(saved["state_dict"])
        return _evaluate(self._policy, config, episodes, seed, None)


def evaluate_saved_policy(
    config: Config, path: Path, *, episodes: int = 5, task: Config | None = None,
) -> float:
    """Mean true return of the policy saved at ``path`` (an SB3 zip of a session).

    Args:
        config: The session's settings (the env the policy acts in).
        path: The saved policy.
        episodes: Episodes to average.
        task: Config of the env that scores the policy, when it differs from the one the
            session trained on (e.g. the standard task after training without early
            termination); None: the session's own.
    """
    venv = DummyVecEnv([lambda: make_env(config)])
    model = load_agent(config, path, venv)
    try:
        return evaluate_model(model, task or config, episodes=episodes)
    finally:
        venv.close()


def record_video(
    model: Any, config: Config, path: Path, *, episodes: int = 1, fps: float | None = None,
    size: tuple[int, int] = (320, 320), seed: int | None = None,
) -> Path:
    """Write an MP4 of ``model``'s deterministic policy on the true task.

    Where the simulator state can be restored (MuJoCo ``qpos``/``qvel``, classic control's
    ``state``), the episodes run without rendering and their states are then rendered by
    :class:`prefrl_nb.media.render.ClipRenderer` (fast settings, the camera following the robot),
    as clips are. Other envs (Box2D's LunarLander, whose physics cannot be set back to a
    recorded state) render each frame as they play, with ``render_mode="rgb_array"``.

    Args:
        model: An SB3 model (e.g. from ``Workbench.agent()``).
        config: The session's settings (which env, its arguments).
        path: The file to write (folders are created).
        episodes: Episodes, one after the other.
        fps: Frames per second; default the env's own (``render_fps``).
        size: (width, height) in pixels.
        seed: Seed of the first reset (default ``config.seed + 30_000``).

    Raises:
        prefrl_nb.media.render.ClipsUnavailable: the env cannot render images here.
    """
    from prefrl_nb.media.mp4 import encode_mp4
    from prefrl_nb.media.render import ClipsUnavailable

    seed = config.seed + 30_000 if seed is None else seed
    probe = make_env(config)
    try:
        u: Any = probe.unwrapped
        restorable = hasattr(u, "data") or hasattr(u, "state")
        modes = probe.metadata.get("render_modes", [])
        rate = fps or probe.metadata.get("render_fps") or 30
    finally:
        probe.close()
    if "rgb_array" not in modes:
        raise ClipsUnavailable(
            f"{config.env_id} cannot render images (its render modes are {modes or 'none'}, "
            "'rgb_array' is needed), so no video can be made of it"
        )
    record = _frames_from_states if restorable else _frames_as_played
    frames = record(model, config, episodes=episodes, seed=seed, size=size)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(encode_mp4(frames, round(rate)))
    return path


def _frames_from_states(
    model: Any, config: Config, *, episodes: int, seed: int, size: tuple[int, int],
) -> np.ndarray:
    """Play without rendering, then re-render the recorded states, (k, H, W, 3)."""
    from prefrl_nb.data.segments import Segment, Step
    from prefrl_nb.media.render import ClipRenderer

    env = make_env(config)
    steps: list[Step] = []
    try:
        u: Any = env.unwrapped
        obs, _ = env.reset(seed=seed)
        for _ in range(episodes):
            done = False
            while not done:
                action, _ = model.predict(obs, deterministic=True)
                qpos = np.array(u.data.qpos) if hasattr(u, "data") else None
                qvel = np.array(u.data.qvel) if hasattr(u, "data") else None
                state = np.array(u.state) if hasattr(u, "state") else None
                nxt, reward, terminated, truncated, _ = env.step(action)
                steps.append(Step(obs=np.asarray(obs), action=np.asarray(action),
                                  next_obs=np.asarray(nxt), true_reward=float(reward), info={},
                                  qpos=qpos, qvel=qvel, state=state, failed=False))
                obs = nxt
                done = terminated or truncated
            obs, _ = env.reset()
    finally:
        env.close()
    video = Segment.from_steps(steps, env_id=config.env_id, timestep=0, episode=0, start=0)
    renderer = ClipRenderer(config.env_id, width=size[0], height=size[1],
                            env_kwargs=config.env_kwargs)
    try:
        return renderer.render(video)
    finally:
        renderer.close()


def _frames_as_played(
    model: Any, config: Config, *, episodes: int, seed: int, size: tuple[int, int],
) -> np.ndarray:
    """Play in an env that renders, one frame before each step, (k, H, W, 3)."""
    from prefrl_nb.media.frames import fit_frame
    from prefrl_nb.media.render import ClipsUnavailable

    env = make_env(config, render_mode="rgb_array")
    frames: list[np.ndarray] = []
    try:
        obs, _ = env.reset(seed=seed)
        for _ in range(episodes):
            done = False
            while not done:
                frame = env.render()
                if not isinstance(frame, np.ndarray) or frame.ndim != 3:
                    raise ClipsUnavailable(
                        f"{config.env_id} returned no image from render() (got "
                        f"{type(frame).__name__}), so no video can be made of it"
                    )
                frames.append(fit_frame(np.asarray(frame, dtype=np.uint8), size[1], size[0]))
                action, _ = model.predict(obs, deterministic=True)
                obs, _, terminated, truncated, _ = env.step(action)
                done = terminated or truncated
            obs, _ = env.reset()
    finally:
        env.close()
    return np.stack(frames)


def train_on_true_reward(
    config: Config, *, eval_episodes: int = 5, progress: bool = False,
) -> tuple[list[tuple[int, float]], float]:
    """The baseline: the same algorithm and settings trained on the env's own reward.

    Returns:
        (timestep, true return) of every training episode, and the final evaluation.
    """
    from tqdm import tqdm

    returns: list[tuple[int, float]] = []
    venv = DummyVecEnv([lambda: Monitor(make_env(config))])
    venv.seed(config.seed)
    model = build_agent(config, venv)
    bar = tqdm(total=config.total_timesteps, unit="step", disable=not progress,
               desc=f"{config.env_id} on the true reward", dynamic_ncols=True)

    class Record(BaseCallback):
        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                if "episode" in info:
                    returns.append((self.num_timesteps, float(info["episode"]["r"])))
            if self.num_timesteps % 1024 == 0:
                bar.n = self.num_timesteps
                bar.refresh()
            return True

    model.learn(config.total_timesteps, callback=Record())
    bar.close()
    final = evaluate_model(model, config, episodes=eval_episodes)
    venv.close()
    return returns, final


# --------------------------------------------------------------------- tuned PPO baseline
# PPO hyperparameters tuned per task, as published in rl-baselines3-zoo's
# hyperparams/ppo.yml (entries CartPole-v1, InvertedPendulum-v4 (-v2/-v3),
# InvertedDoublePendulum-v4 (-v2/-v3), Hopper-v4 (= -v3), HalfCheetah-v4 (= -v3),
# Walker2d-v4, Swimmer-v4, Reacher-v2; the values are the same in every version of those
# entries; read at commit 208b6fd). Keyed by the task's family, so they apply to -v5 too.
# "lin_<x>" is the zoo's linear schedule from x down to 0 over training; "normalize" is
# VecNormalize on observations and rewards with the agent's gamma, as the zoo builds it.
_ZOO_MUJOCO_POLICY = {
    "log_std_init": -2, "ortho_init": False, "activation_fn": "relu",
    "net_arch": {"pi": [256, 256], "vf": [256, 256]},
}
TUNED_PPO: dict[str, dict[str, Any]] = {
    "CartPole": {
        "n_envs": 8, "normalize": False, "n_steps": 32, "batch_size": 256,
        "gae_lambda": 0.8, "gamma": 0.98, "n_epochs": 20, "ent_coef": 0.0,
        "learning_rate": "lin_0.001", "clip_range": "lin_0.2",
    },
    "InvertedPendulum": {
        "n_envs": 1, "normalize": True, "batch_size": 64, "n_steps": 32, "gamma": 0.999,
        "learning_rate": 0.000222425, "ent_coef": 1.37976e-07, "clip_range": 0.4,
        "n_epochs": 5, "gae_lambda": 0.9, "max_grad_norm": 0.3, "vf_coef": 0.19816,
    },
    "InvertedDoublePendulum": {
        "n_envs": 1, "normalize": True, "batch_size": 512, "n_steps": 128, "gamma": 0.98,
        "learning_rate": 0.000155454, "ent_coef": 1.05057e-06, "clip_range": 0.4,
        "n_epochs": 10, "gae_lambda": 0.8, "max_grad_norm": 0.5, "vf_coef": 0.695929,
    },
    "Hopper": {
        "n_envs": 1, "normalize": True, "batch_size": 32, "n_steps": 512, "gamma": 0.999,
        "learning_rate": 9.80828e-05, "ent_coef": 0.00229519, "clip_range": 0.2,
        "n_epochs": 5, "gae_lambda": 0.99, "max_grad_norm": 0.7, "vf_coef": 0.835671,
        "policy_kwargs": _ZOO_MUJOCO_POLICY,
    },
    "HalfCheetah": {
        "n_envs": 1, "normalize": True, "batch_size": 64, "n_steps": 512, "gamma": 0.98,
        "learning_rate": 2.0633e-05, "ent_coef": 0.000401762, "clip_range": 0.1,
        "n_epochs": 20, "gae_lambda": 0.92, "max_grad_norm": 0.8, "vf_coef": 0.58096,
        "policy_kwargs": _ZOO_MUJOCO_POLICY,
    },
    "Walker2d": {
        "n_envs": 1, "normalize": True, "batch_size": 32, "n_steps": 512, "gamma": 0.99,
        "learning_rate": 5.05041e-05, "ent_coef": 0.000585045, "clip_range": 0.1,
        "n_epochs": 20, "gae_lambda": 0.95, "max_grad_norm": 1, "vf_coef": 0.871923,
    },
    "Swimmer": {
        "n_envs": 4, "normalize": True, "gamma": 0.9999, "n_steps": 1024, "batch_size": 256,
        "learning_rate": 6e-4, "gae_lambda": 0.98,
    },
    "Reacher": {
        "n_envs": 1, "normalize": True, "batch_size": 32, "n_steps": 512, "gamma": 0.9,
        "learning_rate": 0.000104019, "ent_coef": 7.52585e-08, "clip_range": 0.3,
        "n_epochs": 5, "gae_lambda": 1.0, "max_grad_norm": 0.9, "vf_coef": 0.950368,
    },
}
PAPER_MUJOCO_PPO: dict[str, Any] = {
    "n_envs": 1, "normalize": True, "n_steps": 2048, "batch_size": 64, "n_epochs": 10,
    "learning_rate": "lin_0.0003", "gamma": 0.99, "gae_lambda": 0.95, "clip_range": 0.2,
    "ent_coef": 0.0,
}
"""PPO's published MuJoCo settings, the same for every task: the PPO paper's Table 3
(Schulman et al. 2017: horizon 2048, Adam 3e-4, 10 epochs, minibatches of 64, gamma 0.99,
lambda 0.95, clip 0.2) as openai/baselines' ``ppo2`` ``mujoco()`` defaults and CleanRL's
``ppo_continuous_action`` run them: the step size annealed linearly to 0 and VecNormalize
on observations and rewards. The policy is SB3's default (64×64 tanh, separate value net),
as in those. Used on tasks where the zoo's per-task entry does not learn (its Hopper entry
stands still at a return of about 1,000: rl-baselines3-zoo issue #376, and our own runs)."""
_ACTIVATIONS: dict[str, type[torch.nn.Module]] = {"relu": torch.nn.ReLU, "tanh": torch.nn.Tanh}


def tuned_ppo_hyperparameters(env_id: str) -> dict[str, Any]:
    """The published tuned PPO hyperparameters of ``env_id``'s task (see ``TUNED_PPO``).

    Raises:
        ValueError: none are published for that task.
    """
    family = env_id.split("/")[-1].split("-v")[0]
    if family not in TUNED_PPO:
        raise ValueError(
            f"no tuned PPO hyperparameters for {env_id!r}: known tasks are "
            f"{', '.join(sorted(TUNED_PPO))} (add an entry to TUNED_PPO)"
        )
    return copy.deepcopy(TUNED_PPO[family])


def paper_ppo_hyperparameters(env_id: str) -> dict[str, Any]:
    """``PAPER_MUJOCO_PPO``, for any task with a continuous action space (it does not
    depend on ``env_id``; the argument keeps the signature of the zoo's lookup)."""
    del env_id
    return copy.deepcopy(PAPER_MUJOCO_PPO)


def linear_schedule(start: float) -> Callable[[float], float]:
    """SB3 schedule going linearly from ``start`` (first update) to 0 (end of training)."""

    def schedule(progress_remaining: float) -> float:
        return progress_remaining * start

    return schedule


ENV_SETTINGS = ("n_envs", "normalize")
"""Keys of a ``TUNED_PPO``-style dict that set up the env, not the agent."""


def ppo_kwargs(hyperparameters: dict[str, Any]) -> dict[str, Any]:
    """SB3 constructor arguments from a ``TUNED_PPO``-style dict (which stays JSON-ready).

    ``ENV_SETTINGS`` describe the env, not the agent, and are left out. Values already in
    SB3's form (a schedule function, an activation class) pass through.

    Raises:
        ValueError: a ``lin_<x>`` whose x is not a number, or an unknown activation name.
    """
    kwargs: dict[str, Any] = {}
    for name, value in hyperparameters.items():
        if name in ENV_SETTINGS:
            continue
        if isinstance(value, str) and value.startswith("lin_"):
            try:
                value = linear_schedule(float(value[4:]))
            except ValueError:
                raise ValueError(f"{name}={value!r}: a linear schedule is written 'lin_<start>' "
                                 "with a number, e.g. 'lin_0.0003'") from None
        elif name == "policy_kwargs" and isinstance(value.get("activation_fn"), str):
            value = dict(value)
            if value["activation_fn"] not in _ACTIVATIONS:
                raise ValueError(f"policy_kwargs activation_fn={value['activation_fn']!r}: use "
                                 f"one of {', '.join(map(repr, _ACTIVATIONS))} or a torch "
                                 "module class")
            value["activation_fn"] = _ACTIVATIONS[value["activation_fn"]]
        kwargs[name] = value
    return kwargs


@dataclass(frozen=True)
class BaselineRun:
    """An agent trained on the true reward, and how it scored."""

    returns: tuple[tuple[int, float], ...]
    """(timestep, true return) of every training episode, in order of timestep."""
    eval_returns: tuple[tuple[int, float], ...]
    """(timestep, mean true return) of the deterministic evaluations during training,
    on the session's schedule (``Config.eval_every``, ``Config.eval_episodes``)."""
    final_return: float
    """Mean true return of the final deterministic evaluation."""
    hyperparameters: dict[str, Any]
    """What the agent was built with, JSON-ready: ``n_envs``, ``normalize`` and the
    algorithm's arguments (schedules as ``"lin_<start>"``)."""
    model: Any = field(default=None, repr=False, compare=False)
    """The trained agent (an SB3 model). With ``normalize`` it reads observations as
    :attr:`normalization` scales them."""
    normalization: VecNormalize | None = field(default=None, repr=False, compare=False)
    """The observation scaling the agent was trained behind, or ``None``."""


def train_baseline(
    config: Config, *, hyperparameters: dict[str, Any] | None = None, final_episodes: int = 10,
) -> BaselineRun:
    """Train on the env's own reward, with an evaluation curve.

    Args:
        config: The task, seed, steps and evaluation schedule. With ``hyperparameters``
            None the agent is the session's own algorithm with its usual settings
            (``build_agent``: SB3's defaults plus ``config.algorithm_kwargs``).
        hyperparameters: A ``TUNED_PPO``-style dict: PPO with those settings on
            ``n_envs`` copies of the env (stepped in one process), behind VecNormalize
            when ``normalize`` is set. ``config.algorithm_kwargs`` is then not used.
        final_episodes: Episodes of the final evaluation.
    """
    hp = hyperparameters or {"n_envs": 1, "normalize": False, "algorithm": config.algorithm,
                             **config.algorithm_kwargs}
    n_envs = int(hp.get("n_envs", 1))
    monitors = [Monitor(make_env(config)) for _ in range(n_envs)]
    venv: VecEnv = DummyVecEnv([lambda m=m: m for m in monitors])  # type: ignore[misc]
    venv.seed(config.seed)
    normalization = None
    if hp.get("normalize"):
        normalization = VecNormalize(venv, gamma=float(hp.get("gamma", 0.99)))
        venv = normalization
    if hyperparameters is None:
        model = build_agent(config, venv)
    else:
        with warnings.catch_warnings():
            # The zoo's InvertedPendulum entry asks for minibatches of 64 from rollouts of
            # 32 steps: SB3 warns and uses the whole rollout, as the zoo's runs did.
            warnings.filterwarnings("ignore", message="You have specified a mini-batch size")
            model = silent_logger(PPO("MlpPolicy", venv, seed=config.seed, verbose=0,
                                      device="cpu", **ppo_kwargs(hyperparameters)))
    curve = _EvalCurve(config, normalization)
    model.learn(config.total_timesteps, callback=curve)
    curve.close()
    final = evaluate_model(model, config, episodes=final_episodes, normalization=normalization)
    venv.close()
    return BaselineRun(
        returns=_training_returns(monitors), eval_returns=tuple(curve.points),
        final_return=final, hyperparameters=hp, model=model, normalization=normalization,
    )


def _training_returns(monitors: list[Monitor]) -> tuple[tuple[int, float], ...]:
    # DummyVecEnv steps its envs together, so after k steps of one env the agent has taken
    # k x n_envs steps: an episode ending at an env's k-th step ends at timestep k x n_envs.
    n = len(monitors)
    out: list[tuple[int, float]] = []
    for m in monitors:
        ends = np.cumsum(m.get_episode_lengths()) * n
        out.extend((int(t), float(r)) for t, r in zip(ends, m.get_episode_rewards(), strict=True))
    return tuple(sorted(out))


class _EvalCurve(BaseCallback):
    """Deterministic evaluations every ``eval_every`` steps, as a session makes them."""

    def __init__(self, config: Config, normalization: VecNormalize | None) -> None:
        super().__init__()
        self.config = config
        self.normalization = normalization
        self.every = config.eval_every or max(1, config.total_timesteps // 10)
        self.points: list[tuple[int, float]] = []
        self._next = self.every
        self._env: Any = None
        self._frozen: VecNormalize | None = None

    def _on_step(self) -> bool:
        if self.num_timesteps >= self._next:
            self._next += self.every
            self.points.append((self.num_timesteps, self._evaluate()))
        return True

    def _evaluate(self) -> float:
        cfg = self.config
        if self._env is None:
            # One env for the whole curve, seeded once, as the session's evaluations are.
            self._env = Monitor(make_env(cfg))
            self._env.reset(seed=cfg.seed + 10_000)
            if self.normalization is not None:
                self._frozen = VecNormalize(
                    DummyVecEnv([lambda: self._env]), training=False, norm_reward=False,
                    clip_obs=self.normalization.clip_obs,
                )
        target: Any = self._env
        if self._frozen is not None and self.normalization is not None:
            self._frozen.obs_rms = copy.deepcopy(self.normalization.obs_rms)
            target = self._frozen
        mean, _ = evaluate_policy(
            self.model, target, n_eval_episodes=cfg.eval_episodes, deterministic=True,
        )
        return float(np.asarray(mean))

    def close(self) -> None:
        if self._env is not None:
            self._env.close()
