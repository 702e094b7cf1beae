"""The agent layer: an SB3 agent that trains on r̂, its rollouts, and evaluating a policy.

``load_agent(config, path, env)`` loads an agent a session saved.
"""

from prefrl_nb._lazy import namespace

__getattr__, __dir__ = namespace(__name__, ("agent", "learned_reward", "rollouts", "evaluation"))
