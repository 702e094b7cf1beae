"""Train SB3's SAC on a session's learned reward, then score it on the task's true reward.

The session's reward model is loaded on its own (no workbench); the agent acts in the
session's task, made from its saved settings, with r̂ in place of the env's reward. SAC
needs continuous actions (Pendulum, Hopper, ...).

    python examples/sac_on_learned_reward.py runs/pendulum.sqlite --steps 20000 \
        --output runs/pendulum-sac.zip
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

import gymnasium as gym
import numpy as np
from stable_baselines3 import SAC
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from prefrl_nb.envs.make import make_env
from prefrl_nb.reward.portable import load_reward
from prefrl_nb.rl.reward_wrappers import LearnedRewardVecWrapper


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("session", type=Path, help="the session's database (runs/x.sqlite)")
    parser.add_argument("--steps", type=int, default=20_000, help="SAC's environment steps")
    parser.add_argument("--output", type=Path, default=Path("sac_on_learned_reward.zip"),
                        help="where to save the trained SAC agent")
    parser.add_argument("--episodes", type=int, default=5,
                        help="episodes of the evaluation on the true reward")
    parser.add_argument("--gamma", type=float, default=0.99,
                        help="SAC's discount, also that of the absorbing state's value")
    parser.add_argument("--net", type=int, nargs="+", default=[256, 256],
                        help="hidden layers of SAC's actor and critics")
    parser.add_argument("--seed", type=int, default=0, help="seed of SAC and of the envs")
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> tuple[float, float]:
    """Train, save and evaluate; the true return's mean and std over the episodes."""
    args = parse_args(argv)
    # --- the learned reward, and the session's task with it
    reward = load_reward(args.session)
    config = reward.config
    if not isinstance(reward.action_space, gym.spaces.Box):
        raise SystemExit(f"SAC needs continuous actions; {config.env_id}'s are "
                         f"{reward.action_space}: train PPO on it instead")
    venv = LearnedRewardVecWrapper(DummyVecEnv([lambda: Monitor(make_env(config))]), reward,
                                   gamma=args.gamma)
    venv.seed(args.seed)

    # --- SAC on r̂
    model = SAC("MlpPolicy", venv, gamma=args.gamma, seed=args.seed, verbose=0,
                learning_starts=min(1_000, args.steps // 2),
                policy_kwargs={"net_arch": list(args.net)})
    model.learn(args.steps)
    args.output.parent.mkdir(parents=True, exist_ok=True)
    model.save(args.output)

    # --- scored on the env's own reward and termination
    eval_env = Monitor(make_env(config))
    eval_env.reset(seed=args.seed + 10_000)
    returns, _ = evaluate_policy(model, eval_env, n_eval_episodes=args.episodes,
                                 deterministic=True, return_episode_rewards=True)
    mean, std = float(np.mean(returns)), float(np.std(returns))
    eval_env.close()
    venv.close()
    print(f"{config.env_id}: SAC on the learned reward, {args.steps} steps, true return "
          f"{mean:.1f} ± {std:.1f} over {args.episodes} episodes; "
          f"saved to {args.output}")
    return mean, std


if __name__ == "__main__":
    main()
