"""How the saved session beside this file was made (2026-12-23, the code before the
``Experimental`` group: its options were flat ``Config`` fields then).

Run from a checkout of that code: ``python tests/data/saved-2026-12-23/make_session.py``.
The checkpoint's ``runner.lock`` was deleted afterwards.
"""

import torch

from prefrl_nb import Config, Workbench
from prefrl_nb.teachers import PerfectTeacher

torch.set_num_threads(1)
cfg = Config(  # type: ignore[call-arg]  # flat experimental keys, as they were then
    env_id="CartPole-v1", total_timesteps=1024, label_budget=6, seed=3, lockstep=True,
    child_processes=False, n_members=2, reward_hidden_sizes=(8,), buffer_steps=2000,
    reward_l2_max=0.5, normalize_on="labels", lockstep_fit_lag=1, segment_length=10,
    lockstep_rounds=2, render_clips=False,
    algorithm_kwargs={"n_steps": 256, "batch_size": 64})
wb = Workbench(cfg, db_path="session-2026-12-23.sqlite")
wb.start()
wb.teach(PerfectTeacher())
print(wb.wait(finished=True, timeout=600))
wb.stop()
print(wb.num_labels(), wb.evaluate(episodes=2), wb.status().timesteps)
wb.close()
