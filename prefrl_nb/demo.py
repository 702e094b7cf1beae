"""A headless demo: CartPole learns to balance from a synthetic teacher's preferences.

Run with ``python -m prefrl_nb.demo`` (or ``make demo``).
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path


def main() -> int:
    import torch

    from prefrl_nb.cli import run_session
    from prefrl_nb.config import Config
    from prefrl_nb.teachers.simulated import PerfectTeacher

    torch.set_num_threads(1)
    config = Config(env_id="CartPole-v1", total_timesteps=30_000, label_budget=60, seed=0,
                    render_clips=False)
    out = Path(tempfile.mkdtemp(prefix="prefrl-demo-"))
    print("CartPole-v1: the agent never sees the env's reward; a synthetic teacher compares")
    print("pairs of 1.5 s segments and a reward model learns from its answers.")
    metrics = run_session(config, PerfectTeacher(), out)
    print(f"\nlabels used: {metrics['labels']}; final true return: "
          f"{metrics['final_eval_return']:.0f} (500 is the maximum, a random policy gets ~20)")
    print(f"report and curves: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
