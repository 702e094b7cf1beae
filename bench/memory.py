"""Peak memory of this process and of its children (the reward fit, the clips).

Two measures. Each process's own peak resident set (VmHWM) counts the pages of shared
libraries it touched, so summing them over processes counts libtorch or MuJoCo's GL
stack once per process that loaded them. The proportional set size (Pss) splits each
shared page between the processes that map it; the peak of its sum over the session's
processes, sampled at one moment, is what the session really holds.

:func:`holders` says which of a process's objects hold its arrays and tensors.
"""

from __future__ import annotations

import gc
import os
import resource
import threading
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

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


def cpu_seconds(pid: int | str) -> float:
    """User and system CPU seconds of a live process (``/proc/<pid>/stat``); 0 if gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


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
        self.pss_peak_mib = {"session": 0.0, "prefrl-fit": 0.0, "prefrl-clips": 0.0}
        """Each process's own peak Pss (sampled)."""
        self.pss_at_peak_mib: dict[str, float] = {}
        """Each process's Pss at the sample where their sum peaked."""
        self.cpu_s = {"session": cpu_seconds("self"), "prefrl-fit": 0.0, "prefrl-clips": 0.0}
        """CPU seconds: this process's at the start (until :meth:`stop`), each child's
        at its last sample (what it had used by then)."""
        self._pss = pss
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, args=(every,), daemon=True,
                                        name="bench-memory")
        self._thread.start()

    def _watch(self, every: float) -> None:
        while not self._stop.wait(every):
            each = {"session": _pss_mib("self") if self._pss else 0.0}
            for name, pid in running():
                if name in self.child_mib:
                    self.child_mib[name] = max(self.child_mib[name], _peak_mib(pid))
                    each[name] = _pss_mib(pid) if self._pss else 0.0
                    self.cpu_s[name] = cpu_seconds(pid) or self.cpu_s[name]
            for name, mib in each.items():
                self.pss_peak_mib[name] = max(self.pss_peak_mib.get(name, 0.0), mib)
            pss = sum(each.values())
            if pss > self.total_pss_mib:
                self.total_pss_mib, self.pss_at_peak_mib = pss, each

    def stop(self) -> dict[str, Any]:
        """The peaks, MiB: each process's peak resident set, the peak of the summed Pss,
        and with ``pss`` each process's own peak Pss (``pss_peak_mib``) and its Pss at
        the sample where the sum peaked (``pss_at_peak_mib``); and each process's CPU
        seconds meanwhile (``cpu_s``; a child's until its last sample)."""
        self._stop.set()
        self._thread.join()
        own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        out: dict[str, Any] = {
            "peak_rss_mib": round(own),
            "fit_process_peak_rss_mib": round(self.child_mib["prefrl-fit"]),
            "clip_process_peak_rss_mib": round(self.child_mib["prefrl-clips"]),
            "peak_total_pss_mib": round(self.total_pss_mib),
            "cpu_s": {**{k: round(v, 1) for k, v in self.cpu_s.items()},
                      "session": round(cpu_seconds("self") - self.cpu_s["session"], 1)}}
        if self._pss:
            out["pss_peak_mib"] = {k: round(v) for k, v in self.pss_peak_mib.items()}
            out["pss_at_peak_mib"] = {k: round(v) for k, v in self.pss_at_peak_mib.items()}
        return out


def _buffers(root: Any, seen: set[int]) -> dict[int, int]:
    """The memory blocks of every NumPy array and CPU tensor reachable from ``root``
    through objects the garbage collector knows (attributes, containers, slots), by block
    address: bytes each. Objects whose ``id`` is in ``seen`` are not entered again."""
    import numpy as np
    import torch

    found: dict[int, int] = {}
    stack = [root]
    while stack:
        obj = stack.pop()
        if id(obj) in seen or isinstance(obj, type | str | bytes | int | float):
            continue
        seen.add(id(obj))
        if isinstance(obj, np.ndarray):
            base = obj
            while isinstance(base.base, np.ndarray):
                base = base.base
            if base.base is None:  # owns its memory
                found[base.__array_interface__["data"][0]] = base.nbytes
            elif obj.nbytes:  # memory of another owner (a tensor, a buffer): count the view
                found.setdefault(obj.__array_interface__["data"][0], obj.nbytes)
            continue
        if isinstance(obj, torch.Tensor):
            if obj.device.type == "cpu" and obj.layout == torch.strided:
                storage = obj.untyped_storage()
                found[storage.data_ptr()] = storage.nbytes()
            if obj.grad is not None:
                stack.append(obj.grad)
            continue
        if isinstance(obj, torch.nn.Module | torch.optim.Optimizer):
            stack.extend(vars(obj).values())
            continue
        stack.extend(gc.get_referents(obj))
    return found


def holders(roots: Mapping[str, Any]) -> dict[str, float]:
    """MiB of NumPy arrays and CPU tensors each root reaches (a block reached from two
    roots counts for the first), and ``"all arrays and tensors"``: every one in the
    process's objects. A tensor's or array's memory only; Python objects, libraries and
    the allocator's free memory are not in it."""
    gc.collect()
    with warnings.catch_warnings():  # isinstance() on torch's deprecated aliases warns
        warnings.simplefilter("ignore")
        return _holders(roots)


def _holders(roots: Mapping[str, Any]) -> dict[str, float]:
    counted: dict[int, int] = {}
    out: dict[str, float] = {}
    for name, root in roots.items():
        blocks = _buffers(root, set())
        mine = {k: v for k, v in blocks.items() if k not in counted}
        counted.update(mine)
        out[name] = round(sum(mine.values()) / 2**20, 1)
    every: dict[int, int] = {}
    seen: set[int] = set()
    for obj in gc.get_objects():
        every.update(_buffers(obj, seen))
    out["all arrays and tensors"] = round(sum(every.values()) / 2**20, 1)
    return out
