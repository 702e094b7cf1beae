"""Each labeller's reliability learned with r̂: the loss by hand, a real fit that finds
the adversary and the noisy labellers of a synthetic crowd, the rates kept in the state,
the labellers read from both engines, and a lockstep session that repeats with it."""

from __future__ import annotations

import doctest
import hashlib
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from bench.random_segments import random_action_segments
from prefrl_nb import Config, Experimental, Workbench
from prefrl_nb.data.segments import Label, Segment
from prefrl_nb.data.store import PreferenceDB
from prefrl_nb.reward import reliability
from prefrl_nb.reward.ensemble import RewardEnsemble
from prefrl_nb.reward.loss import preference_loss
from prefrl_nb.reward.reliability import FLIP_START, flipped_loss
from prefrl_nb.session.fit_process import fit_from_db
from prefrl_nb.teachers import MistakeTeacher, PerfectTeacher

PENDULUM = "Pendulum-v1"


def pendulum_segments(n: int, seed: int, k: int = 25) -> list[Segment]:
    """``n`` segments of random-action Pendulum episodes, with the env's true rewards."""
    return random_action_segments(PENDULUM, n, k, seed)


# --------------------------------------------------------------------------- the loss
def test_the_flipped_loss_is_bradley_terry_at_zero_its_mirror_at_one_and_log2_at_half() -> None:
    d = torch.tensor([[3.0, -1.0, 0.5, 40.0]])
    mu = torch.tensor([1.0, 1.0, 0.0, 0.5])
    never, always = torch.full_like(d, -30.0), torch.full_like(d, 30.0)
    plain = preference_loss(d, torch.zeros_like(d), mu, noise=0.1, reduction="none")
    mirrored = preference_loss(-d, torch.zeros_like(d), mu, noise=0.1, reduction="none")
    assert torch.allclose(flipped_loss(d, mu, never, noise=0.1), plain, atol=1e-6)
    assert torch.allclose(flipped_loss(d, mu, always, noise=0.1), mirrored, atol=1e-6)
    # ε = ½: every answer is a coin, whatever r̂ says: −log ½.
    half = flipped_loss(d, mu, torch.zeros_like(d), noise=0.1)
    assert torch.allclose(half, torch.full_like(d, math.log(2)), atol=1e-6)
    # By hand, no random-answer term: d = 1, ε = 0.2, μ = 1:
    # P = σ(1) = 0.731059, P′ = 0.8 · P + 0.2 · (1 − P) = 0.638635, loss = −log P′.
    theta = torch.tensor([[math.log(0.2 / 0.8)]])
    one = flipped_loss(torch.ones(1, 1), torch.ones(1), theta, noise=0.0)
    assert float(one) == pytest.approx(-math.log(0.8 * 0.731059 + 0.2 * 0.268941), abs=1e-5)


def test_the_modules_examples_hold() -> None:
    assert doctest.testmod(reliability).failed == 0


def test_the_flipped_loss_and_its_gradient_stay_finite_for_extreme_values() -> None:
    d = torch.tensor([[1e4, -1e4, 0.0]], requires_grad=True)
    theta = torch.tensor([[80.0, -80.0, 0.0]], requires_grad=True)
    loss = flipped_loss(d, torch.tensor([1.0, 1.0, 0.0]), theta, noise=0.1).sum()
    loss.backward()
    assert torch.isfinite(loss)
    assert d.grad is not None and theta.grad is not None
    assert torch.isfinite(d.grad).all() and torch.isfinite(theta.grad).all()
    assert float(F.softplus(torch.tensor(80.0))) > 0  # the prior's term is finite too


# --------------------------------------------------------------------------- a real fit
CROWD = (("perfect", 0.0, 4), ("noisy", 0.3, 2), ("adversary", 1.0, 1))


def crowd_session(path: Path, seed: int, n_labels: int = 500) -> None:
    """Pendulum segments, ``n_labels`` random pairs of them, each answered by one of 4
    perfect, 2 noisy (flip 30 %) and 1 adversarial labeller, drawn at random."""
    teachers: list[Any] = []
    for kind, eps, count in CROWD:
        for i in range(count):
            s = 100 * seed + len(teachers)
            teachers.append(PerfectTeacher(name=f"{kind}-{i}", seed=s) if eps == 0
                            else MistakeTeacher(eps, name=f"{kind}-{i}", seed=s))
    rng = np.random.default_rng(seed)
    segs = pendulum_segments(160, seed)
    with PreferenceDB(path) as db:
        ids = db.add_segments(segs)
        pairs = [tuple(int(x) for x in rng.choice(len(ids), 2, replace=False))
                 for _ in range(n_labels)]
        queries = db.add_queries([(ids[i], ids[j], None) for i, j in pairs], timestep=0)
        for q in queries:
            teachers[int(rng.integers(len(teachers)))].answer_query(db, q)


def fitted(path: Path, seed: int, reliability: bool) -> RewardEnsemble:
    env = gym.make(PENDULUM)
    ensemble = RewardEnsemble(env.observation_space, env.action_space, seed=seed,
                              labeller_reliability=reliability)
    with PreferenceDB(path) as db:
        assert fit_from_db(ensemble, db, False, np.random.default_rng(seed), None) is not None
    return ensemble


def accuracy(ensemble: RewardEnsemble, segs: list[Segment]) -> float:
    """Share of pairs of ``segs`` (all of them, each once) that r̂ orders as the true
    returns do."""
    obs = np.stack([s.obs for s in segs])
    act = np.stack([s.actions for s in segs])
    pred = ensemble.segment_scores(obs, act)[1]
    true = np.array([s.true_return for s in segs])
    i, j = np.triu_indices(len(segs), 1)
    return float(np.mean(np.sign(pred[i] - pred[j]) == np.sign(true[i] - true[j])))


@pytest.mark.parametrize("seed", [0, 1])
def test_a_real_fit_finds_the_adversary_and_the_noisy_labellers(tmp_path: Path,
                                                                 seed: int) -> None:
    # Measured over seeds 0-5 (500 labels, about 71 each): the adversary's ε 0.88-0.91,
    # the noisy ones' 0.11-0.37, the perfect ones' at most 0.005; r̂'s accuracy on fresh
    # pairs 0.016-0.11 above the plain fit's (which takes the adversary's answers as
    # given), 0.065 and 0.074 at the seeds tested here.
    path = tmp_path / "crowd.sqlite"
    crowd_session(path, seed)
    plain, reliable = fitted(path, seed, False), fitted(path, seed, True)
    eps = {k.removeprefix("teacher:"): v for k, v in reliable.labeller_noise().items()}
    assert len(eps) == 7
    perfect = [v for k, v in eps.items() if k.startswith("perfect")]
    noisy = [v for k, v in eps.items() if k.startswith("noisy")]
    assert eps["adversary-0"] > 0.7, eps
    assert max(perfect) < 0.03, eps
    assert min(noisy) > 2 * max(perfect) and max(noisy) < 0.5, eps
    assert plain.labeller_noise() == {}
    test = pendulum_segments(120, 1000 + seed)
    assert accuracy(reliable, test) > accuracy(plain, test) + 0.01


def test_the_rates_travel_in_the_state_and_a_fit_without_labellers_is_refused(
        tmp_path: Path) -> None:
    path = tmp_path / "crowd.sqlite"
    crowd_session(path, 0, n_labels=120)
    ensemble = fitted(path, 0, True)
    env = gym.make(PENDULUM)
    again = RewardEnsemble(env.observation_space, env.action_space, labeller_reliability=True)
    again.load_state_dict(ensemble.state_dict())
    assert again.labeller_noise() == ensemble.labeller_noise() != {}
    # A new labeller starts at the prior's small rate.
    with PreferenceDB(path) as db:
        left, right, mu = db.training_set()
    with pytest.raises(ValueError, match="labeller of each of the 120 comparisons"):
        again.fit(left, right, mu)
    again.fit(left[:2], right[:2], mu[:2], labellers=["human:new", "human:new"], epochs=1)
    assert again.labeller_noise()["human:new"] == pytest.approx(FLIP_START, abs=0.02)
    with pytest.raises(ValueError, match="labeller_reliability must be True or False"):
        Experimental(labeller_reliability="yes")  # type: ignore[arg-type]


def test_each_answers_labeller_is_read_with_it_on_both_engines(
        new_db: Callable[[str], str]) -> None:
    segs = pendulum_segments(4, 0, k=5)
    with PreferenceDB(new_db("s.db")) as db:
        a, b, c, d = db.add_segments(segs)
        q1, q2, q3 = db.add_queries([(a, b, None), (c, d, None), (a, d, None)], timestep=0)
        db.answer(q1.id, "left", "human:ana")
        db.answer(q2.id, "cant_tell", "human:bo")  # not trained on
        db.answer(q3.id, "equal", "teacher:perfect")
        left, right, mu, who = db.training_labellers()
        assert left.tolist() == [a, a] and right.tolist() == [b, d]
        assert mu.tolist() == [1.0, 0.5] and who == ["human:ana", "teacher:perfect"]
        assert [x.tolist() for x in db.training_ids()] == [x.tolist() for x in (left, right, mu)]


# --------------------------------------------------------------------------- a session
class Crowd:
    """A test's crowd as one teacher: each pair goes to the next of ``teachers`` in turn,
    and the answer is given under that teacher's name."""

    def __init__(self, teachers: list[Any]) -> None:
        self.teachers = teachers
        self.labeller = teachers[0].labeller
        self._turn = 0

    def judge(self, left: Segment, right: Segment) -> Label:
        teacher = self.teachers[self._turn % len(self.teachers)]
        self._turn += 1
        self.labeller = teacher.labeller
        return teacher.judge(left, right)  # type: ignore[no-any-return]


def digest(*arrays: Any) -> str:
    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]


def lockstep_crowd(path: Path) -> dict[str, Any]:
    cfg = Config(env_id="CartPole-v1", total_timesteps=2_000, label_budget=24, seed=3,
                 render_clips=False, algorithm_kwargs={"n_steps": 256, "batch_size": 64,
                                                      "n_epochs": 2},
                 lockstep=True, lockstep_rounds=2, eval_episodes=1,
                 experimental=Experimental(labeller_reliability=True))
    with Workbench(cfg, path) as wb:
        wb.start()
        wb.teach(Crowd([PerfectTeacher(name="a"), PerfectTeacher(name="b"),
                        MistakeTeacher(1.0, name="adversary")]))  # type: ignore[arg-type]
        assert wb.wait(finished=True, timeout=300), wb.status()
        wb.stop()
        reward = wb.reward_model
        assert reward is not None
        rows = wb.labellers()
        return {
            "answers": [(c.label, c.labeller) for c in wb.db.comparisons()],
            "reward": digest(*(v.numpy() for _, v in sorted(reward.state_dict().items())
                               if hasattr(v, "numpy"))),
            "noise": reward.labeller_noise(),
            "policy": digest(*(p.detach().numpy() for p in wb.agent().policy.parameters())),
            "table": {r.labeller: r.flip_rate for r in rows},
            "flagged": {r.labeller: r.why for r in rows if r.flagged},
        }


def test_a_lockstep_session_with_reliability_repeats_to_the_last_digit(tmp_path: Path) -> None:
    one = lockstep_crowd(tmp_path / "one.sqlite")
    two = lockstep_crowd(tmp_path / "two.sqlite")
    assert one == two
    assert {r for _, r in one["answers"]} == {"teacher:a", "teacher:b", "teacher:adversary"}
    # The table shows what the model learned, per labeller.
    assert one["table"] == one["noise"]
    assert one["noise"]["teacher:adversary"] > max(one["noise"]["teacher:a"],
                                                   one["noise"]["teacher:b"])
    # 8 answers each: the prior holds the adversary's ε near 0.12, short of the flag's gap,
    # but r̂ (which learned to read them flipped) disagrees with most of them.
    assert list(one["flagged"]) == ["teacher:adversary"]
    assert one["flagged"]["teacher:adversary"][0].startswith("agreement with r̂")


def test_the_labeller_table_shows_each_labellers_learned_rate() -> None:
    from prefrl_nb.analysis.crowd import labeller_stats, stats_html
    from prefrl_nb.data.segments import Comparison

    comps = [Comparison(left_id=1, right_id=2, label="left", labeller=who, created_at=t)
             for t, who in enumerate(("human:ana", "human:bo"))]
    plain = labeller_stats(comps)
    assert [r.flip_rate for r in plain] == [None, None]
    assert "flipped" not in stats_html(plain)
    rows = labeller_stats(comps, flip_rates={"human:ana": 0.02, "human:bo": 0.91})
    assert [(r.labeller, r.flip_rate) for r in rows] == [("human:ana", 0.02), ("human:bo", 0.91)]
    page = stats_html(rows)
    assert "<th>flipped (ε)</th>" in page and "<td>2 %</td>" in page and "<td>91 %</td>" in page
