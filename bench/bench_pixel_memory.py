"""Where a pixel session's memory is: per process, and per holder in the session's own.

A short Atari session as ``bench.bench_atari`` runs it (A2C, a perfect teacher answering
a pair every ``--interval`` seconds; with ``--viewer`` the clip process renders), without
the plain SB3 run beside it. Every ``--every`` seconds each process's proportional set size
(Pss: shared library pages split between the processes that map them) is read; the row
keeps each process's peak, their sum at its peak and each process's share of it, and each
process's peak resident set (``bench.memory.PeakMemory``). When training has finished, and
before the session closes, the arrays and tensors of the session's own process are
counted by who holds them (``bench.memory.holders``).

And what each kind of process holds before it does any work (``floors``): a fresh
interpreter with torch, with a first torch optimizer step, with the session's imports and
its game; the fit process once set up (its imports, its ensemble); the clip process once
it has rendered a pair (its imports, its game).

Usage::

    python -m bench.bench_pixel_memory ALE/Pong-v5 --reward-cnn paper --viewer --record

The last line printed is one JSON object with every figure; with ``--record`` it is also
appended to ``docs/results/pixel_memory.jsonl``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results" / "pixel_memory.jsonl"

_PSS = """
from pathlib import Path
def pss():
    for line in Path("/proc/self/smaps_rollup").read_text().splitlines():
        if line.startswith("Pss:"):
            return int(line.split()[1]) / 1024
"""

FLOORS = {
    "interpreter": "pass",
    "torch": "import torch",
    "torch, an optimizer step": (
        "import torch\n"
        "p = torch.nn.Parameter(torch.zeros(3)); opt = torch.optim.Adam([p])\n"
        "(2 * p).sum().backward(); opt.step()"),
    "the session's imports and its game": (
        "import torch, stable_baselines3\n"
        "import prefrl_nb.workbench\n"
        "from prefrl_nb import Config\n"
        "from prefrl_nb.envs.session_env import make_session_env\n"
        "make_session_env(Config(env_id={env_id!r})).reset(seed=0)"),
}
"""Snippets run in fresh interpreters, each measured once it has run."""


def _floor(code: str) -> float:
    out = subprocess.run([sys.executable, "-c", _PSS + code + "\nprint(pss())"],
                         capture_output=True, text=True, check=True)
    return round(float(out.stdout.split()[-1]))


def _settled_pss(pid: int, timeout: float = 60.0) -> float:
    """A child's Pss once it stops growing (it has finished setting up)."""
    from bench.memory import _pss_mib

    last, deadline = -1.0, time.monotonic() + timeout
    while time.monotonic() < deadline:
        time.sleep(1.0)
        now = _pss_mib(pid)
        if abs(now - last) < 1.0:
            return round(now)
        last = now
    return round(last)


def floors(env_id: str, cnn: str) -> dict[str, float]:
    """Pss, MiB, of each kind of process before it does a session's work."""
    from bench.bench_atari import recorded_pair
    from prefrl_nb import Config
    from prefrl_nb.envs.make import make_env
    from prefrl_nb.reward.settings import ensemble_kwargs
    from prefrl_nb.session.child import end_spares
    from prefrl_nb.session.clip_process import ClipProcess
    from prefrl_nb.session.fit_process import FitProcess

    out = {name: _floor(code.format(env_id=env_id)) for name, code in FLOORS.items()}
    cfg = Config(env_id=env_id, reward_cnn=cnn)
    env = make_env(cfg)
    kwargs = ensemble_kwargs(cfg, env.observation_space, env.action_space, False)
    env.close()
    db = Path(tempfile.mkdtemp()) / "floor.sqlite"
    fit = FitProcess(str(db), kwargs, False)
    out["the fit process, set up"] = _settled_pss(fit._child.pid)
    fit.close()
    left, right = recorded_pair(env_id)
    clips = ClipProcess(env_id, width=160, height=210)
    clips.render_pair(left, right, fps=17)
    out["the clip process, a pair rendered"] = _settled_pss(clips._child.pid)
    clips.close()
    end_spares()  # the session's children are fresh ones
    return out


def session_run(args: argparse.Namespace, seed: int) -> dict[str, Any]:
    import gc

    from stable_baselines3.common.base_class import BaseAlgorithm

    from bench.memory import PeakMemory, holders
    from bench.session_wait import start_taught, wait_for_phase, wait_until_finished
    from prefrl_nb import Config, Workbench

    cfg = Config(env_id=args.env_id, algorithm="a2c", total_timesteps=args.timesteps,
                 label_budget=args.labels, initial_label_fraction=0.25, labels_done_at=1.0,
                 seed=seed, lockstep=False, eval_every=10**9,
                 **({} if args.reward_cnn is None else {"reward_cnn": args.reward_cnn}))
    db = Path(tempfile.mkdtemp()) / "memory.sqlite"
    memory = PeakMemory(every=args.every)
    t0 = time.monotonic()
    with Workbench(cfg, db) as wb:
        start_taught(wb, viewer=args.viewer, interval=args.interval)
        wait_for_phase(wb, {"training"}, timeout=900.0)
        status = wait_until_finished(wb, stall_timeout=300.0, poll=0.5)
        # Who holds the session process's arrays now (reached through the workbench's
        # own attributes: a benchmark's look inside, not an API).
        agents = [o for o in gc.get_objects() if isinstance(o, BaseAlgorithm)]
        held = holders({
            "recent steps (the rollout buffer)": wb._actor.buffer if wb._actor else None,
            "decoded segments (the database's cache)": wb.db._cache,
            "the reward model (its net and normalization window)": wb._fitter._ensemble,
            "queries ready (their segments and clips)": wb._pairs,
            "the agent (policy, optimizer, SB3's buffer, the envs)": agents,
        })
        out = {"timesteps": status.timesteps, "labels": wb.num_labels(),
               "fits": len(wb.history().fits), "cnn": wb.reward_model_kwargs()["cnn"],
               "seconds": round(time.monotonic() - t0), "holders_mib": held}
    out.update(memory.stop())
    out["peak_rss_mib_total"] = (out["peak_rss_mib"] + out["fit_process_peak_rss_mib"]
                                 + out["clip_process_peak_rss_mib"])
    out["pss_peaks_summed_mib"] = sum(out["pss_peak_mib"].values())
    return out


class _Sampler:
    """Each watched process's peak Pss since the last :meth:`take`, read every ``every`` s."""

    def __init__(self, pids: dict[str, int | str], every: float = 0.02) -> None:
        import threading

        self.pids = pids
        self.peaks = dict.fromkeys(pids, 0.0)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, args=(every,), daemon=True)
        self._thread.start()

    def _watch(self, every: float) -> None:
        from bench.memory import _pss_mib

        while not self._stop.wait(every):
            for name, pid in self.pids.items():
                self.peaks[name] = max(self.peaks[name], _pss_mib(pid))

    def take(self) -> dict[str, int]:
        out = {k: round(v) for k, v in self.peaks.items()}
        self.peaks = dict.fromkeys(self.pids, 0.0)
        return out

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()


def fits_run(args: argparse.Namespace, cnn: str) -> dict[str, Any]:
    """The session's fits alone, as its fit thread makes them beside the agent: a first
    fit in full and ``--fits`` − 1 refits, each sent to a fit process with the model and
    ``IMAGE_NORMALIZATION_STEPS`` recent steps, taken back, normalized on those steps and
    saved. ``--labels`` pairs of random play, all labelled before the first. Each process's
    peak Pss per fit, read every 0.02 s (a steadier measure than a whole session's, whose
    threads' transients meet at other moments each run), and the fit process's CPU seconds
    (what a change to memory may cost it)."""
    import threading

    import torch

    from bench.bench_pixel_fit import play_segments
    from bench.memory import cpu_seconds
    from prefrl_nb import Config
    from prefrl_nb.data.segments import Comparison
    from prefrl_nb.data.store import PreferenceDB
    from prefrl_nb.envs.make import make_env
    from prefrl_nb.reward.ensemble import RewardEnsemble
    from prefrl_nb.reward.settings import ensemble_kwargs
    from prefrl_nb.session.child import end_spares
    from prefrl_nb.session.fit_process import FitProcess
    from prefrl_nb.session.fitting import IMAGE_NORMALIZATION_STEPS
    from prefrl_nb.teachers import PerfectTeacher

    cfg = Config(env_id=args.env_id, reward_cnn=cnn, seed=0)
    env = make_env(cfg)
    kwargs = ensemble_kwargs(cfg, env.observation_space, env.action_space, False)
    env.close()
    folder = Path(tempfile.mkdtemp())
    teacher, recent = PerfectTeacher(), []
    with PreferenceDB(str(folder / "fits.sqlite"), cache_bytes=0) as db:
        for batch in play_segments(args.env_id, 2 * args.labels, 0):
            recent += batch
            for left, right in zip(batch[0::2], batch[1::2], strict=True):
                ids = db.add_segments([left, right])
                db.add_comparisons([Comparison(ids[0], ids[1], teacher.judge(left, right),
                                               teacher.labeller, time.time())])
    steps = IMAGE_NORMALIZATION_STEPS
    norm = (np.concatenate([s.obs for s in recent])[-steps:],
            np.concatenate([s.actions for s in recent])[-steps:])
    del recent
    ensemble = RewardEnsemble(**kwargs)
    rng = np.random.default_rng(0)
    end_spares()
    process = FitProcess(str(folder / "fits.sqlite"), kwargs, False)
    time.sleep(1.0)
    sampler = _Sampler({"session": "self", "prefrl-fit": process._child.pid})
    before = _settled_pss(process._child.pid)
    sampler.take()
    fits: list[dict[str, Any]] = []
    for i in range(args.fits):
        t0, cpu0 = time.monotonic(), cpu_seconds(process._child.pid)
        result = process.fit(ensemble.state_dict(), rng.bit_generator.state, norm,
                             threading.Event(), None if i == 0 else 1)
        assert result is not None
        ensemble.load_state_dict(result.state)
        rng.bit_generator.state = result.rng_state
        ensemble.update_normalization(*norm)
        torch.save(ensemble.state_dict(), folder / "reward.pt")
        epochs = result.report.epochs
        del result
        fits.append({"epochs": epochs, "seconds": round(time.monotonic() - t0, 1),
                     "fit_process_cpu_s": round(cpu_seconds(process._child.pid) - cpu0, 1),
                     "pss_peak_mib": sampler.take()})
        print(f"fit {i}: {fits[-1]}", flush=True)
    sampler.stop()
    process.close()
    end_spares()
    return {"fit_process_set_up_mib": before, "fits": fits,
            "fit_process_cpu_s": round(sum(f["fit_process_cpu_s"] for f in fits), 1),
            "pss_peak_mib": {k: max(f["pss_peak_mib"][k] for f in fits)
                             for k in ("session", "prefrl-fit")}}


def main() -> None:
    import torch

    torch.set_num_threads(1)
    p = argparse.ArgumentParser()
    p.add_argument("env_id", nargs="?", default="ALE/Pong-v5")
    p.add_argument("--reward-cnn", choices=["paper", "small"], default=None,
                   help="Config.reward_cnn (default: Config's)")
    p.add_argument("--timesteps", type=int, default=3_000)
    p.add_argument("--labels", type=int, default=20)
    p.add_argument("--interval", type=float, default=1.0, help="seconds between answers")
    p.add_argument("--viewer", action="store_true", help="a viewer is open: clips rendered")
    p.add_argument("--every", type=float, default=0.25, help="seconds between Pss reads")
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--no-floors", action="store_true", help="skip the per-process floors")
    p.add_argument("--fits", type=int, default=0,
                   help="no session: this many fits alone, as the session makes them")
    p.add_argument("--note", default="", help="what this run measures (kept in the row)")
    p.add_argument("--record", action="store_true", help="append to pixel_memory.jsonl")
    args = p.parse_args()

    from bench.results import append_row, commit, machine, versions

    load = machine()
    cnn = args.reward_cnn
    if cnn is None:
        from prefrl_nb import Config

        cnn = Config(env_id=args.env_id).reward_cnn
    base = {} if args.no_floors else {"floors_mib": floors(args.env_id, cnn)}
    if args.fits:
        summary = {"bench": "pixel_memory", "mode": "fits", "env": args.env_id,
                   "reward_cnn": cnn, "labels": args.labels, "note": args.note, **base,
                   **fits_run(args, cnn), "machine": load,
                   "load_1min_end": round(os.getloadavg()[0], 2), "versions": versions(),
                   **commit(), "date": time.strftime("%Y-%m-%d")}
        if args.record:
            append_row(RESULTS, summary)
        print(json.dumps(summary))
        return
    runs = []
    for rep in range(args.repeats):
        runs.append(session_run(args, rep))
        r = runs[-1]
        print(f"repeat {rep}: peak of the summed Pss {r['peak_total_pss_mib']} MiB "
              f"({r['pss_at_peak_mib']}), summed peak RSS {r['peak_rss_mib_total']} MiB",
              flush=True)
    summary = {
        "bench": "pixel_memory", "env": args.env_id, "reward_cnn": cnn,
        "timesteps": args.timesteps, "labels": args.labels, "viewer": args.viewer,
        "interval": args.interval, "every": args.every, "repeats": args.repeats,
        "note": args.note,
        "peak_total_pss_mib": max(r["peak_total_pss_mib"] for r in runs),
        "peak_total_pss_mib_mean": round(statistics.mean(r["peak_total_pss_mib"]
                                                         for r in runs)),
        "peak_rss_mib_total": max(r["peak_rss_mib_total"] for r in runs),
        "pss_peak_mib": {k: max(r["pss_peak_mib"].get(k, 0) for r in runs)
                         for k in runs[0]["pss_peak_mib"]},
        "peak_rss_mib": {k: max(r[k] for r in runs) for k in
                         ("peak_rss_mib", "fit_process_peak_rss_mib",
                          "clip_process_peak_rss_mib")},
        **base, "runs": runs,
        "machine": load, "load_1min_end": round(os.getloadavg()[0], 2),
        "versions": versions(), **commit(), "date": time.strftime("%Y-%m-%d"),
    }
    if args.record:
        append_row(RESULTS, summary)
    print(json.dumps(summary, default=lambda x: x.item() if isinstance(x, np.generic) else x))


if __name__ == "__main__":
    main()
