"""Small segments, pairs and databases of answers for the analysis tests."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np

from prefrl_nb.analysis.calibration import answers_mu
from prefrl_nb.data.segments import Segment
from prefrl_nb.data.store import PreferenceDB
from prefrl_nb.envs.info import INFO_ABSORBING
from prefrl_nb.teachers.simulated import PerfectTeacher

OBS = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)
ACT = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
K = 5


def segment(rewards: list[float] | None, *, seed: int = 0, absorbing_from: int | None = None,
            ) -> Segment:
    """A K-step segment; ``rewards`` become its true rewards (None: a task without any)."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(K + 1, 2))
    infos = {}
    if absorbing_from is not None:
        infos[INFO_ABSORBING] = (np.arange(K) >= absorbing_from).astype(np.float64)
    return Segment(obs=obs[:-1], actions=rng.uniform(-1, 1, (K, 1)).astype(np.float32),
                   next_obs=obs[1:], infos=infos,
                   true_rewards=None if rewards is None else np.asarray(rewards, float))


def toy_pairs(n: int, seed: int = 0) -> tuple[list[Segment], list[Segment], np.ndarray]:
    """n pairs of random segments whose true reward is the first observation coordinate,
    answered by a perfect teacher."""
    rng = np.random.default_rng(seed)
    segs = []
    for _ in range(2 * n):
        obs = rng.normal(size=(K + 1, 2))
        segs.append(Segment(obs=obs[:-1], actions=rng.uniform(-1, 1, (K, 1)).astype(np.float32),
                            next_obs=obs[1:], true_rewards=obs[:-1, 0].copy()))
    left, right = segs[:n], segs[n:]
    labels = PerfectTeacher().judge_many(list(zip(left, right, strict=True)))
    return left, right, answers_mu(labels)


def db_with_answers(path: Path, answers: list[tuple[list[float] | None, list[float] | None,
                                                     str, str]]) -> PreferenceDB:
    """A database where each (left rewards, right rewards, label, labeller) is answered."""
    db = PreferenceDB(path)
    for i, (r_left, r_right, label, who) in enumerate(answers):
        a, b = db.add_segments([segment(r_left, seed=2 * i), segment(r_right, seed=2 * i + 1)])
        q = db.add_query(a, b, disagreement=0.1 * i, timestep=100 * i)
        db.answer(q.id, label, who, response_time=1.5)
    return db
