"""The teacher-spec grammar (``mistake:eps=0.1``) and building teachers by name."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from prefrl_nb.data.segments import Segment
from prefrl_nb.teachers.simulated import MistakeTeacher, SimulatedTeacher
from prefrl_nb.teachers.spec import (
    TEACHER_KINDS,
    make_teacher,
    parse_teacher_spec,
    teacher_from_spec,
)

PARAMS: dict[str, dict[str, Any]] = {
    "boltzmann": {"beta": 1}, "stochastic": {"beta": 1}, "myopic": {"gamma": 0.9},
    "mistake": {"eps": 0.1}, "skip": {"threshold": 1}, "equal": {"threshold": 1},
}
"""A value of each kind's own parameter."""


def _seg(rewards: list[float]) -> Segment:
    k = len(rewards)
    return Segment(obs=np.zeros((k, 2)), actions=np.zeros((k, 1)), next_obs=np.zeros((k, 2)),
                   true_rewards=np.asarray(rewards, dtype=np.float64))


def test_make_teacher_builds_every_kind() -> None:
    params: dict[str, dict[str, Any]] = {
        "boltzmann": {"beta": 1}, "stochastic": {"beta": 1}, "myopic": {"gamma": 0.9},
        "mistake": {"eps": "0.1"}, "skip": {"threshold": 1}, "equal": {"threshold": 1},
    }
    for kind in TEACHER_KINDS:
        t = make_teacher(kind, seed=3, **params.get(kind, {}))
        assert isinstance(t, SimulatedTeacher)
        assert t.judge(_seg([1.0]), _seg([5.0])) in {"left", "right"}
    assert make_teacher("mistake", eps="0.1").eps == 0.1


def test_make_teacher_unknown_kind_lists_choices() -> None:
    with pytest.raises(ValueError, match="unknown teacher kind 'oracle'.*perfect, boltzmann"):
        make_teacher("oracle")


def test_make_teacher_bad_parameters() -> None:
    with pytest.raises(ValueError, match="needs eps"):
        make_teacher("mistake")
    with pytest.raises(ValueError, match="takes beta, reward_fn, seed, name.*gamma"):
        make_teacher("boltzmann", beta=1.0, gamma=0.5)
    with pytest.raises(ValueError, match="beta must be > 0"):
        make_teacher("boltzmann", beta=0)
    with pytest.raises(ValueError, match=r"gamma must be in \(0, 1\]"):
        make_teacher("myopic", gamma=1.5)
    with pytest.raises(ValueError, match=r"eps must be in \[0, 1\]"):
        make_teacher("mistake", eps=-0.1)
    with pytest.raises(ValueError, match="skip_threshold must be >= 0"):
        make_teacher("skip", threshold=-1)


def test_teacher_specs() -> None:
    assert teacher_from_spec("perfect").labeller == "teacher:perfect"
    assert teacher_from_spec(" mistake:eps=0.1 ").labeller == "teacher:mistake(eps=0.1)"
    assert teacher_from_spec("myopic:gamma=0.5,seed=3").seed == 3
    with pytest.raises(ValueError, match="name=value"):
        teacher_from_spec("mistake:0.1")
    with pytest.raises(ValueError, match="unknown teacher kind"):
        teacher_from_spec("oracle")
    with pytest.raises(ValueError, match="needs a number"):
        teacher_from_spec("mistake:eps=lots")


def test_a_spec_builds_the_teacher_make_teacher_builds() -> None:
    rng = np.random.default_rng(0)
    rewards = rng.normal(size=(200, 2, 5))
    for kind in TEACHER_KINDS:
        params = PARAMS.get(kind, {})
        spec = kind + "".join(f":{k}={v}" for k, v in params.items()) if params else kind
        a = teacher_from_spec(spec + ("," if params else ":") + "seed=4")
        b = make_teacher(kind, seed=4, **params)
        assert type(a) is type(b) and a.labeller == b.labeller, spec
        assert a.seed == b.seed == 4
        np.testing.assert_array_equal(a.judge_rewards(rewards[:, 0], rewards[:, 1]),
                                      b.judge_rewards(rewards[:, 0], rewards[:, 1]))


def test_what_a_spec_may_write() -> None:
    assert parse_teacher_spec("perfect") == ("perfect", {})
    assert parse_teacher_spec("perfect:") == ("perfect", {})
    assert parse_teacher_spec(" Myopic : gamma = 0.9 , seed = 3 ,") == (
        "myopic", {"gamma": 0.9, "seed": 3})
    kind, params = parse_teacher_spec("mistake:eps=1e-1,name=careless")
    assert (kind, params) == ("mistake", {"eps": 0.1, "name": "careless"})
    assert isinstance(parse_teacher_spec("perfect:seed=7")[1]["seed"], int)
    assert teacher_from_spec("mistake:eps=0.1,name=careless").labeller == "teacher:careless"
    assert teacher_from_spec("boltzmann:beta=inf").beta == float("inf")
    assert teacher_from_spec("stochastic:beta=2").labeller == "teacher:stochastic(beta=2)"


def test_defaults_fill_what_the_spec_leaves_out() -> None:
    assert teacher_from_spec("mistake:eps=0.1", seed=5).seed == 5
    assert teacher_from_spec("mistake:eps=0.1,seed=2", seed=5).seed == 2  # the spec wins

    def uphill(obs: Any, action: Any, next_obs: Any, info: Any) -> float:
        return float(action[0])

    t = teacher_from_spec("perfect", reward_fn=uphill)
    assert t.reward_fn is uphill and t.labeller == "teacher:perfect[uphill]"
    assert isinstance(teacher_from_spec("mistake:eps=0.2"), MistakeTeacher)


@pytest.mark.parametrize(("spec", "says"), [
    ("", r"^teacher spec '': no teacher kind; write one of perfect, boltzmann, .* or "
         r"'mistake:eps=0.1'$"),
    ("  ", r"no teacher kind"),
    (":eps=0.1", r"no teacher kind"),
    ("mistak:eps=0.1", r"unknown teacher kind 'mistak' \(did you mean 'mistake'\?\): choose one of "
                       r"perfect, boltzmann, stochastic, myopic, mistake, skip, equal"),
    ("mistake", r"^teacher spec 'mistake': teacher kind 'mistake' needs eps \(for example "
                r"'mistake:eps=0.1'\)$"),
    ("mistake:eps", r"parameter 'eps' should look like name=value, e.g. 'mistake:eps=0.1'"),
    ("mistake:eps=", r"parameter 'eps=' should look like name=value"),
    ("myopic:=0.9", r"parameter '=0.9' should look like name=value, e.g. 'myopic:gamma=0.9'"),
    ("mistake:epsilon=0.1", r"takes eps, seed, name; got unknown parameter\(s\) epsilon "
                            r"\(did you mean 'eps'\?\)"),
    ("perfect:eps=0.1", r"'perfect' takes seed, name; got unknown parameter\(s\) eps \(for "
                        r"example 'perfect'\)"),
    ("mistake:eps=0.1,eps=0.2", r"eps is given twice"),
    ("mistake:eps=high", r"^teacher spec 'mistake:eps=high': eps needs a number, got 'high'$"),
    ("perfect:seed=1.5", r"seed must be a whole number, got '1.5' \(e.g. 'perfect:seed=3'\)"),
    ("perfect:reward_fn=f", r"a reward_fn cannot be written in a spec; pass the function in "
                            r"Python"),
    ("mistake:eps=2", r"^teacher spec 'mistake:eps=2': teacher mistake probability eps must be in "
                      r"\[0, 1\], got 2.0$"),
    ("myopic:gamma=nan", r"gamma must be in \(0, 1\]"),
])
def test_a_bad_spec_says_what_was_wrong_and_what_to_write(spec: str, says: str) -> None:
    with pytest.raises(ValueError, match=says):
        teacher_from_spec(spec)


def test_every_kind_builds_a_teacher_that_judges() -> None:
    for kind in TEACHER_KINDS:
        t = teacher_from_spec(kind + ":" + ",".join(f"{k}={v}" for k, v in
                                                     PARAMS.get(kind, {}).items()))
        assert isinstance(t, SimulatedTeacher)
        assert t.judge(_seg([1.0]), _seg([5.0])) in {"left", "right"}


def test_the_examples_in_the_docstrings_run() -> None:
    import doctest

    from prefrl_nb.teachers import simulated, spec

    for module in (spec, simulated):
        result = doctest.testmod(module)
        assert result.attempted > 0 and result.failed == 0, module.__name__
