"""Synthetic teachers: labellers that answer from a reward instead of a person's eyes.

``PerfectTeacher``, ``BoltzmannTeacher``, ``MyopicTeacher``, ``MistakeTeacher``,
``SkipTeacher`` and ``EqualTeacher`` (B-Pref's simulated teachers, in ``simulated``), and
``make_teacher`` / ``teacher_from_spec`` (``spec``: by name, or from ``"mistake:eps=0.1"``).
"""

from prefrl_nb._lazy import namespace

__getattr__, __dir__ = namespace(__name__, ("simulated", "spec"))
