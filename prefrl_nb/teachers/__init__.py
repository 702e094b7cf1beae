"""Synthetic teachers: labellers that answer from a reward instead of a person's eyes.

``PerfectTeacher``, ``BoltzmannTeacher``, ``MyopicTeacher``, ``MistakeTeacher``,
``SkipTeacher`` and ``EqualTeacher`` (B-Pref's simulated teachers), and ``make_teacher``.
"""

from prefrl_nb._lazy import namespace

__getattr__, __dir__ = namespace(__name__, ("simulated",))
