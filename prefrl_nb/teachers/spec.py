"""Teachers by name: :func:`make_teacher`, and the one spec grammar that the command line,
the labelling panel and ``PREFRL_AUTO_TEACHER`` share (:func:`teacher_from_spec`).

A spec is a kind, then optionally a colon and comma-separated ``name=value`` parameters::

    perfect
    mistake:eps=0.1
    myopic:gamma=0.9,seed=3
    stochastic:beta=1,name=noisy

The kind is one of :data:`TEACHER_KINDS` (any case). Each kind but ``perfect`` needs its
own parameter (``boltzmann``/``stochastic``: ``beta``; ``myopic``: ``gamma``; ``mistake``:
``eps``; ``skip``/``equal``: ``threshold``), a number (``inf`` too); every kind also takes
``seed``, a whole number, and ``name``, the labeller id's part after ``teacher:``. Spaces
around the parts are ignored. A ``reward_fn`` cannot be written in text: pass it in Python.

>>> teacher_from_spec("mistake:eps=0.1").labeller
'teacher:mistake(eps=0.1)'
>>> teacher_from_spec("myopic:gamma=0.9", seed=3).seed
3
"""

from __future__ import annotations

import difflib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from prefrl_nb.teachers.simulated import (
    BoltzmannTeacher,
    EqualTeacher,
    MistakeTeacher,
    MyopicTeacher,
    PerfectTeacher,
    SimulatedTeacher,
    SkipTeacher,
    StochasticTeacher,
)


@dataclass(frozen=True)
class _Kind:
    """A kind of teacher: its class and the one parameter it needs."""

    teacher: type[SimulatedTeacher]
    parameter: str | None = None
    """The class's own parameter (``None``: it has none)."""
    example: float = 0.0
    """A value of ``parameter`` for the examples in error messages."""


_KINDS: dict[str, _Kind] = {
    "perfect": _Kind(PerfectTeacher),
    "boltzmann": _Kind(BoltzmannTeacher, "beta", 1.0),
    "stochastic": _Kind(StochasticTeacher, "beta", 1.0),
    "myopic": _Kind(MyopicTeacher, "gamma", 0.9),
    "mistake": _Kind(MistakeTeacher, "eps", 0.1),
    "skip": _Kind(SkipTeacher, "threshold", 1.0),
    "equal": _Kind(EqualTeacher, "threshold", 1.0),
}
TEACHER_KINDS: tuple[str, ...] = tuple(_KINDS)
"""The kinds :func:`make_teacher` and :func:`teacher_from_spec` know."""

_COMMON = ("reward_fn", "seed", "name")
"""Parameters every kind takes."""
_IN_TEXT = ("seed", "name")
"""The common parameters a spec can write."""


def _call_example(key: str) -> str:
    k = _KINDS[key]
    return f"make_teacher({key!r}" + (f", {k.parameter}={k.example:g})" if k.parameter else ")")


def _spec_example(key: str) -> str:
    k = _KINDS[key]
    return repr(key + (f":{k.parameter}={k.example:g}" if k.parameter else ""))


def _did_you_mean(word: str, choices: tuple[str, ...] | list[str]) -> str:
    close = difflib.get_close_matches(word, choices, n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _lookup(kind: str) -> str:
    """The kind's key in the table; ``ValueError`` naming the kinds if there is none."""
    key = kind.strip().lower()
    if key not in _KINDS:
        raise ValueError(
            f"unknown teacher kind {kind.strip()!r}{_did_you_mean(key, TEACHER_KINDS)}: "
            f"choose one of {', '.join(TEACHER_KINDS)}"
        )
    return key


def _parameter_problem(key: str, given: Mapping[str, Any], common: tuple[str, ...],
                       example: str) -> str | None:
    """What is wrong with the parameters ``given`` for kind ``key``, or ``None``."""
    own = _KINDS[key].parameter
    allowed = ((own,) if own else ()) + common
    unknown = sorted(set(given) - set(allowed))
    if unknown:
        hint = _did_you_mean(unknown[0], list(allowed)) if len(unknown) == 1 else ""
        return (f"teacher kind {key!r} takes {', '.join(allowed)}; got unknown parameter(s) "
                f"{', '.join(unknown)}{hint} (for example {example})")
    if own and own not in given:
        return f"teacher kind {key!r} needs {own} (for example {example})"
    return None


def make_teacher(kind: str, **params: Any) -> SimulatedTeacher:
    """Build a teacher by name.

    Args:
        kind: one of :data:`TEACHER_KINDS`.
        **params: the kind's parameter (``beta``, ``gamma``, ``eps`` or ``threshold``)
            and optionally ``reward_fn``, ``seed``, ``name``.

    Raises:
        ValueError: unknown kind, a missing or unknown parameter, or a value out of range.

    >>> make_teacher("mistake", eps=0.1).labeller
    'teacher:mistake(eps=0.1)'
    """
    key = _lookup(kind)
    problem = _parameter_problem(key, params, _COMMON, _call_example(key))
    if problem:
        raise ValueError(problem)
    if key == "stochastic" and "name" not in params:
        params["name"] = f"stochastic(beta={float(params['beta']):g})"
    return _KINDS[key].teacher(**params)


def parse_teacher_spec(spec: str) -> tuple[str, dict[str, Any]]:
    """The kind and the parameters a spec writes, checked against the kind.

    Returns:
        (kind, parameters): the kind lower-case, as in :data:`TEACHER_KINDS`; ``seed`` an
        int, ``name`` a string, the kind's own parameter a float.

    Raises:
        ValueError: the spec is malformed, names an unknown kind, or gives a parameter the
            kind does not take (or not one it needs); the message quotes the spec and says
            what to write instead.
    """

    def fail(problem: str) -> ValueError:
        return ValueError(f"teacher spec {spec!r}: {problem}")

    kind, _, rest = str(spec).partition(":")
    if not kind.strip():
        raise fail(f"no teacher kind; write one of {', '.join(TEACHER_KINDS)}, e.g. 'perfect' "
                   "or 'mistake:eps=0.1'")
    try:
        key = _lookup(kind)
    except ValueError as err:
        raise fail(f"{err}; e.g. 'perfect' or 'mistake:eps=0.1'") from None
    example = _spec_example(key)
    params: dict[str, Any] = {}
    for item in (p.strip() for p in rest.split(",")):
        if not item:
            continue  # "perfect:" or a trailing comma
        name, eq, value = (s.strip() for s in item.partition("="))
        if not eq or not name or not value:
            raise fail(f"parameter {item!r} should look like name=value, e.g. {example}")
        if name in params:
            raise fail(f"{name} is given twice")
        if name == "reward_fn":
            raise fail("a reward_fn cannot be written in a spec; pass the function in Python, "
                       "e.g. teacher_from_spec('perfect', reward_fn=my_reward)")
        params[name] = _value(name, value, fail)
    problem = _parameter_problem(key, params, _IN_TEXT, example)
    if problem:
        raise fail(problem)
    return key, params


def _value(name: str, text: str, fail: Callable[[str], ValueError]) -> Any:
    if name == "name":
        return text
    if name == "seed":
        try:
            return int(text)
        except ValueError:
            raise fail(f"seed must be a whole number, got {text!r} (e.g. 'perfect:seed=3')"
                       ) from None
    try:
        return float(text)
    except ValueError:
        raise fail(f"{name} needs a number, got {text!r}") from None


def teacher_from_spec(spec: str, **defaults: Any) -> SimulatedTeacher:
    """A teacher from a spec such as ``"perfect"``, ``"mistake:eps=0.1"`` or
    ``"myopic:gamma=0.9,seed=3"`` (the grammar is in this module's docstring).

    Args:
        spec: The spec.
        **defaults: Parameters for what the spec does not write, e.g. ``seed=config.seed``
            or ``reward_fn=...``; the spec's own values win.

    Raises:
        ValueError: a spec :func:`parse_teacher_spec` refuses, or a value out of range
            (``mistake:eps=2``); the message quotes the spec.
    """
    key, params = parse_teacher_spec(spec)
    try:
        return make_teacher(key, **{**defaults, **params})
    except ValueError as err:
        raise ValueError(f"teacher spec {spec!r}: {err}") from None
