"""Peak memory of this process and of its children (the reward fit, the clips).

Two measures. Each process's own peak resident set (VmHWM) counts the pages of shared
libraries it touched, so summing them over processes counts libtorch or MuJoCo's GL
stack once per process that loaded them. The proportional set size (Pss) splits each
shared page between the processes that map it; the peak of its sum over the session's
processes, sampled at one moment, is what the session really holds.
"""

from __future__ import annotations

import resource
import threading
from pathlib import Path

from prefrl_nb.session.child import running


def _status_mib(path: str, field: str) -> float:
    """A ``field: N kB`` line of a /proc file, in MiB; 0 if the process is gone."""
    try:
        for line in Path(path).read_text().splitlines():
            if line.startswith(field):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def _peak_mib(pid: int) -> float:
    """VmHWM (peak resident set) of a live process, MiB; 0 if it is gone."""
    return _status_mib(f"/proc/{pid}/status", "VmHWM:")


def _pss_mib(pid: int | str) -> float:
    """Proportional set size of a live process, MiB; 0 if it is gone."""
    return _status_mib(f"/proc/{pid}/smaps_rollup", "Pss:")


class PeakMemory:
    """Watches the ``prefrl-fit`` and ``prefrl-clips`` children while they live
    (``RUSAGE_CHILDREN`` only counts children after they were waited for).

    With ``pss=False`` only the peaks are read (``peak_total_pss_mib`` is then 0): the
    kernel reads a process's peak from a counter, but walks every mapping of the process
    for its Pss, ~10 ms of a core each time for a session holding torch, and the process
    cannot map memory meanwhile. A benchmark of the session's speed should not add that.
    """

    def __init__(self, every: float = 1.0, *, pss: bool = True) -> None:
        self.child_mib = {"prefrl-fit": 0.0, "prefrl-clips": 0.0}
        self.total_pss_mib = 0.0
        self._pss = pss
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, args=(every,), daemon=True,
                                        name="bench-memory")
        self._thread.start()

    def _watch(self, every: float) -> None:
        while not self._stop.wait(every):
            pss = _pss_mib("self") if self._pss else 0.0
            for name, pid in running():
                if name in self.child_mib:
                    self.child_mib[name] = max(self.child_mib[name], _peak_mib(pid))
                    pss += _pss_mib(pid) if self._pss else 0.0
            self.total_pss_mib = max(self.total_pss_mib, pss)

    def stop(self) -> dict[str, int]:
        self._stop.set()
        self._thread.join()
        own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        return {"peak_rss_mib": round(own),
                "fit_process_peak_rss_mib": round(self.child_mib["prefrl-fit"]),
                "clip_process_peak_rss_mib": round(self.child_mib["prefrl-clips"]),
                "peak_total_pss_mib": round(self.total_pss_mib)}
