"""What a session is made of: ``Config``, the settings a person chooses, and ``Experimental``,
the options still being measured.

Each field says what it does; what it was measured to do, and where it pays, is in
``docs/method.md`` (summary tables generated in ``docs/benchmarks.md``, every row in
``docs/results/README.md``). Each rule about a value is checked once, where the value is
defined: in ``Experimental`` for its own fields, in ``Config.__post_init__`` for the rest and
for rules that join the two.

The modules: ``settings`` (:class:`Config`), ``experimental`` (:class:`Experimental`),
``migration`` (configs saved by older versions, read in today's structure) and ``checks``
(the predicates the rules are written with).
"""

from prefrl_nb.config.experimental import EXPERIMENTAL_FIELDS, Experimental, NormalizeOn
from prefrl_nb.config.migration import flat, migrated
from prefrl_nb.config.settings import (
    ALGORITHMS,
    AUTO_TEACHER_ENV,
    OFF_POLICY,
    Algorithm,
    Config,
    QuerySelection,
    RewardCnn,
    Termination,
)

__all__ = [
    "ALGORITHMS", "AUTO_TEACHER_ENV", "EXPERIMENTAL_FIELDS", "OFF_POLICY", "Algorithm", "Config",
    "Experimental", "NormalizeOn", "QuerySelection", "RewardCnn", "Termination", "flat",
    "migrated",
]
