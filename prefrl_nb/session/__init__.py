"""The session layer: the paper's three processes, who owns what, and how they take turns.

- :mod:`~prefrl_nb.session.state`: the one owner of what the workers report (phase,
  error, counters, the series behind ``status()`` and ``history()``);
- :mod:`~prefrl_nb.session.schedule`: when queries are asked (pure functions);
- :mod:`~prefrl_nb.session.acting`: act and learn on r̂ (the agent);
- :mod:`~prefrl_nb.session.asking`: choose, render and queue pairs;
- :mod:`~prefrl_nb.session.pairs`: pairs between being asked and being answered;
- :mod:`~prefrl_nb.session.fitting`: fit r̂ to the labels and publish it;
- :mod:`~prefrl_nb.session.turns`: concurrently (for a person) or in lockstep
  (reproducible);
- :mod:`~prefrl_nb.session.labellers`: a synthetic teacher answering as a person does;
- :mod:`~prefrl_nb.session.views`: the ``Status`` and ``History`` the workbench returns;
- :mod:`~prefrl_nb.session.checkpoints`, :mod:`~prefrl_nb.session.runner_lock`,
  :mod:`~prefrl_nb.session.workers`, :mod:`~prefrl_nb.session.blocking`: saved models, one
  runner per session, the threads' owner, and waiting without freezing the panel;
- :mod:`~prefrl_nb.session.child`, :mod:`~prefrl_nb.session.fit_process`,
  :mod:`~prefrl_nb.session.clip_process`, :mod:`~prefrl_nb.session.pipe`,
  :mod:`~prefrl_nb.session.allocator`: the fit and clip processes, the messages over their
  pipes, and one malloc arena for a pixel session's threads.

:class:`prefrl_nb.workbench.Workbench` wires them together; nothing here imports the UI.
"""
