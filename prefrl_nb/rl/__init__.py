"""The agent layer: an SB3 agent that trains on r̂ (on-policy rollouts scored in one batch,
or an off-policy replay buffer scored when sampled), its rollouts, and measuring a policy.

``load_agent(config, path, env)`` loads an agent a session saved; ``zoo_agent(env_id)``
gives ``Config`` fields for rl-baselines3-zoo's tuned PPO; ``LearnedReward`` and
``LearnedRewardVecWrapper`` give any agent's env a session's r̂.
"""

from prefrl_nb._lazy import namespace

__getattr__, __dir__ = namespace(__name__, (
    "agent", "hyperparameters", "learned_reward", "rollouts", "evaluation", "baseline", "episodes",
    "video", "reward_wrappers", "replay"))
