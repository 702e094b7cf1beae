"""A real tiny session for the labels-file tests: CartPole, a few hundred PPO steps, a
perfect teacher's answers, then a person's "can't tell" and "equal", and one query left
unanswered."""

from __future__ import annotations

from pathlib import Path

from prefrl_nb import Config, Workbench
from prefrl_nb.data.store import PreferenceDB
from prefrl_nb.teachers import PerfectTeacher


def cartpole_session(path: Path) -> Path:
    """Run a tiny lockstep session into the database ``path``; returns ``path``."""
    cfg = Config(env_id="CartPole-v1", total_timesteps=768, label_budget=6, seed=0,
                 render_clips=False, lockstep=True, lockstep_rounds=1, eval_episodes=1,
                 algorithm_kwargs={"n_steps": 256, "batch_size": 64, "n_epochs": 1})
    with Workbench(cfg, path) as wb:
        wb.start()
        wb.teach(PerfectTeacher())
        assert wb.wait(finished=True, timeout=300), wb.status()
    with PreferenceDB(path) as db:
        first = db.comparisons()[0]
        db.add_comparison(first.right_id, first.left_id, "cant_tell", "human:ana",
                          response_time=4.5, timestep=first.timestep)
        db.add_comparison(first.left_id, first.right_id, "equal", "human:ana")
        db.add_query(first.left_id, first.right_id, disagreement=0.25, timestep=1)
    return path
