"""Throughput: env steps/s of a whole session vs plain SB3 PPO on the true reward.

The session runs all of the paper's processes at once (asynchronous schedule): RL on r̂,
reward fitting as labels arrive, and a teacher answering one pair every ``--interval``
seconds. With ``--viewer`` a viewer is open, as a panel is for a person, so the next pairs
are rendered to clips; without it no clip is rendered (a synthetic teacher judges
segments). With ``--panel`` a person's whole panel is open instead (``wb.panel()`` in this
process, as in a notebook's kernel: clips, the status line twice a second, the live plots'
data every 2.5 s), and its teacher answers through the panel's own handler every
``--interval`` seconds, as clicks do; ``--panel both`` alternates that panel with one that
also redraws the four plots with matplotlib in the process, as the panel did before its
plots were drawn in the browser (``mpl`` rows). Session and plain PPO alternate
``--repeats`` times in this one process, and
both count the steps the agent really took (``model.num_timesteps``; PPO rounds up to whole
rollouts). The training phase is timed for the ratio (after the initial labels), and the
whole session too (start to finish). Peak memory is summed over the session's processes.

Usage::

    python -m bench.bench_throughput Hopper-v5 --timesteps 30000 --repeats 3
    python -m bench.bench_throughput Hopper-v5 --viewer --interval 3
    python -m bench.bench_throughput Hopper-v5 --panel both --interval 3 --repeats 6

The last line printed is one JSON object with every figure.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")


START_TIMEOUT = 600.0
"""Seconds a session may take to start training (initial labels and the first fit)."""
STALL_TIMEOUT = 300.0
"""Seconds without a new step or label before a run is given up."""


class MatplotlibRedraws:
    """The panel's plots as it drew them before they moved to the browser: the four plots
    redrawn with matplotlib in this process whenever their data changed, at most every
    2.5 s and no more than a tenth of a core (the delay after a redraw that took c seconds
    of CPU was max(2.5, c / 0.1))."""

    def __init__(self, wb: Any) -> None:
        import threading

        self.wb, self.redraws, self.cpu = wb, 0, 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bench-mpl-plots", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        from prefrl_nb.ui.plots import history_key, render_plots

        key = None
        while not self._stop.is_set():
            history = self.wb.history()
            cost = 0.0
            if history_key(history) != key:
                started = time.thread_time()
                render_plots(history)
                cost = time.thread_time() - started
                key = history_key(history)
                self.redraws += 1
                self.cpu += cost
            self._stop.wait(max(2.5, cost / 0.1))

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10)


def session_run(args: argparse.Namespace, seed: int, *, matplotlib: bool = False,
                child_nice: int | None = None) -> dict[str, Any]:
    from prefrl_nb.session.child import CHILD_NICE_ENV

    before = os.environ.get(CHILD_NICE_ENV)
    if child_nice is not None:
        os.environ[CHILD_NICE_ENV] = str(child_nice)
    try:
        return _session_run(args, seed, matplotlib=matplotlib)
    finally:
        if before is None:
            os.environ.pop(CHILD_NICE_ENV, None)
        else:
            os.environ[CHILD_NICE_ENV] = before


def _session_run(args: argparse.Namespace, seed: int, *, matplotlib: bool) -> dict[str, Any]:
    from bench.cpu import CpuByThread
    from bench.memory import PeakMemory
    from bench.session_wait import wait_for_phase, wait_until_finished
    from prefrl_nb import Config, Workbench
    from prefrl_nb.teachers import PerfectTeacher

    cfg = Config(env_id=args.env_id, total_timesteps=args.timesteps, label_budget=args.labels,
                 initial_label_fraction=0.05, labels_done_at=1.0, seed=seed, lockstep=False,
                 child_processes=not args.threads)
    db = Path(tempfile.mkdtemp()) / "throughput.sqlite"
    # Peak RSS only (the kernel's high-water mark, read from a counter): the summed Pss
    # walks every mapping of each process (bench_session_memory measures it), work that
    # would be charged to the session alone (0.05-0.08 CPU-s per 10,000 steps at one read
    # every 2 s, and the session's process cannot map memory meanwhile).
    memory = PeakMemory(every=2.0, pss=False)
    t_start = time.monotonic()
    with Workbench(cfg, db) as wb:
        # When the agent's count last grew: the training phase's time also holds what comes
        # after its last step (the final evaluation, the last checkpoint), which is not the
        # agent's speed; both are reported.
        last_step = [0.0, 0]
        report = wb._state.report_timesteps

        def timed_report(timesteps: int, fps: float | None = None) -> None:
            if timesteps > last_step[1]:
                last_step[:] = [time.monotonic(), int(timesteps)]
            report(timesteps, fps)

        wb._state.report_timesteps = timed_report
        wb.start()
        panel = redraws = None
        if args.panel != "none":
            panel = wb.panel(auto_teacher="")
            panel.set_teacher(PerfectTeacher(), pace=args.interval)
            if matplotlib:
                redraws = MatplotlibRedraws(wb)
        else:
            if args.viewer:
                wb.add_viewer()
            wb.teach(PerfectTeacher(), interval=args.interval)
        wait_for_phase(wb, {"training"}, timeout=START_TIMEOUT)
        if args.pin:
            from bench.cpu import pin_agent

            cores = pin_agent("prefrl-rl")
        t0, n0, labels0 = time.monotonic(), wb.status().timesteps, wb.num_labels()
        cpu = CpuByThread()
        cpu.begin()
        empty_polls = polls = 0

        def poll(s: Any) -> None:
            nonlocal polls, empty_polls
            polls += 1
            empty_polls += s.queue_depth == 0

        wait_until_finished(wb, stall_timeout=STALL_TIMEOUT, poll=0.5, on_poll=poll)
        seconds = time.monotonic() - t0
        if args.pin:
            from bench.cpu import unpin

            unpin(cores)
        whole = time.monotonic() - t_start
        steps = wb.status().timesteps - n0
        used = cpu.end()
        if redraws is not None:
            redraws.stop()
        if panel is not None:
            panel.close()
        agent_seconds = last_step[0] - t0
        out = {"fps": steps / seconds, "whole_seconds": whole,
               "agent_fps": (last_step[1] - n0) / agent_seconds if agent_seconds > 0 else None,
               "tail_seconds": t0 + seconds - last_step[0],
               # CPU seconds per 10,000 agent steps of the training phase, by thread/process.
               "cpu_per_10k_steps": {k: round(v * 10_000 / steps, 2) for k, v in used.items()},
               "waits_per_10k_steps": {k: round(v * 10_000 / steps)
                                       for k, v in cpu.waits().items()},
               "queued_per_10k_steps": {k: round(v * 10_000 / steps, 3)
                                        for k, v in cpu.queued().items()},
               "labels": wb.num_labels() - labels0, "fits": len(wb.history().fits),
               "queue_empty_share": empty_polls / max(polls, 1)}
        if redraws is not None:
            out["mpl_redraws"] = redraws.redraws
            out["mpl_cpu_per_redraw"] = redraws.cpu / max(redraws.redraws, 1)
    out.update(memory.stop())
    return out


def plain_run(args: argparse.Namespace, seed: int) -> dict[str, Any]:
    from bench.plain import plain_run as run
    from prefrl_nb import Config

    cfg = Config(env_id=args.env_id, total_timesteps=args.timesteps, seed=seed)
    if not args.pin:
        return dict(run(cfg, args.timesteps))
    # The same core the session's agent had, alone.
    cores = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {min(cores)})
    try:
        return dict(run(cfg, args.timesteps))
    finally:
        os.sched_setaffinity(0, cores)


def main() -> None:
    import torch

    from bench.cpu import AGENT, mean_by_key, time_split

    torch.set_num_threads(1)
    p = argparse.ArgumentParser()
    from bench.session_wait import add_session_arguments

    add_session_arguments(p)
    p.add_argument("--viewer", action="store_true", help="a viewer is open: clips rendered")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--panel", choices=["none", "browser", "both"], default="none",
                   help="a person's panel open in this process (its plots drawn in the "
                        "browser); both: alternate it with one that also redraws them with "
                        "matplotlib in the process, as before")
    p.add_argument("--record", action="store_true",
                   help="append the summary to docs/results/throughput.jsonl")
    p.add_argument("--child-nice", type=int, nargs="+", default=None, metavar="N",
                   help="the fit's and the clips' processes this much below the session's "
                        "priority (PREFRL_CHILD_NICE; unset: the same); several values: "
                        "an arm for each in every repeat, the first the row's main one")
    p.add_argument("--threads", action="store_true",
                   help="fit and render in threads, not child processes")
    p.add_argument("--pin", action="store_true",
                   help="the agent's thread alone on core 0 while it trains, the session's "
                        "other threads and processes on the other cores (plain PPO on core 0)")
    args = p.parse_args()
    sessions, plains, mpls = [], [], []
    nice_first, *nice_others = args.child_nice or [None]
    by_nice: dict[int, list[dict[str, Any]]] = {n: [] for n in nice_others}
    for rep in range(args.repeats):
        sessions.append(session_run(args, rep, child_nice=nice_first))
        if args.panel == "both":
            mpls.append(session_run(args, rep, matplotlib=True, child_nice=nice_first))
        for n in nice_others:
            by_nice[n].append(session_run(args, rep, child_nice=n))
        plains.append(plain_run(args, rep))
        mpl = f", with matplotlib plots {mpls[-1]['fps']:.0f}" if mpls else ""
        mpl += "".join(f", children at nice {n}: {runs[-1]['fps']:.0f}"
                       for n, runs in by_nice.items())
        agent = sessions[-1].get("agent_fps")
        agent_text = f" (its agent {agent:.0f} until its last step)" if agent else ""
        print(f"repeat {rep}: session {sessions[-1]['fps']:.0f} steps/s{agent_text}{mpl}, "
              f"plain PPO {plains[-1]['fps']:.0f} steps/s", flush=True)
    ratios = [s["fps"] / q["fps"] for s, q in zip(sessions, plains, strict=True)]
    agent_ratios = [s["agent_fps"] / q["fps"] for s, q in zip(sessions, plains, strict=True)
                    if s.get("agent_fps")]
    whole = [s["whole_seconds"] / q["whole_seconds"] for s, q in zip(sessions, plains,
                                                                      strict=True)]
    summary = {
        "env": args.env_id, "timesteps": args.timesteps,
        "viewer": args.viewer or args.panel != "none",
        "pin": args.pin,
        "interval": args.interval, "repeats": args.repeats, "cores": os.cpu_count(),
        "session_fps": [round(s["fps"]) for s in sessions],
        "plain_fps": [round(q["fps"]) for q in plains],
        "ratio_mean": statistics.mean(ratios), "ratio_min": min(ratios),
        "ratio_sd": statistics.stdev(ratios) if len(ratios) > 1 else 0.0,
        "whole_session_time_ratio_mean": statistics.mean(whole),
        # The agent's own rate: its steps from the training phase's start to its last step
        # (the ratio above also counts the final evaluation and checkpoint, tail_seconds).
        "agent_ratio_mean": statistics.mean(agent_ratios) if agent_ratios else None,
        "agent_ratio_min": min(agent_ratios) if agent_ratios else None,
        "agent_ratios": [round(r, 3) for r in agent_ratios],
        "tail_seconds": [round(s["tail_seconds"], 2) for s in sessions],
        "queue_empty_share": [round(s["queue_empty_share"], 3) for s in sessions],
        "peak_rss_mib_total": max(s["peak_rss_mib"] + s["fit_process_peak_rss_mib"]
                                  + s["clip_process_peak_rss_mib"] for s in sessions),
        "peak_rss_mib_by_process": {
            key: max(round(s[f"{key}peak_rss_mib"]) for s in sessions)
            for key in ("", "fit_process_", "clip_process_")
        },
        "fits": [s["fits"] for s in sessions],
        "cpu_per_10k_steps": mean_by_key([s["cpu_per_10k_steps"] for s in sessions]),
        "plain_cpu_per_10k_steps": statistics.mean(q["cpu_per_10k_steps"] for q in plains),
        # How often each thread blocked: the agent's thread blocks when another takes the
        # interpreter lock from it (bench.cpu); plain PPO's hardly ever does.
        "waits_per_10k_steps": mean_by_key([s["waits_per_10k_steps"] for s in sessions]),
        "plain_waits_per_10k_steps": statistics.mean(q["waits_per_10k_steps"] for q in plains),
        # Where the agent's wall time per 10,000 steps went: on a core, waiting for one
        # (other processes and threads held both), or blocked (the interpreter lock while
        # another thread held it, a lock, I/O): the session's agent thread against plain PPO.
        "agent_seconds_per_10k_steps": {
            "session": mean_by_key([time_split(s["fps"], s["cpu_per_10k_steps"].get(AGENT, 0.0),
                                                s["queued_per_10k_steps"].get(AGENT, 0.0))
                                     for s in sessions]),
            "plain": mean_by_key([time_split(q["fps"], q["cpu_per_10k_steps"],
                                              q["queued_per_10k_steps"]) for q in plains]),
        },
        "labels": [s["labels"] for s in sessions],
        "panel": args.panel,
        "child_nice": nice_first,
    }
    if by_nice:
        # Other arms of the same repeats: the session with its children at another priority.
        def arm(n: int, runs: list[dict[str, Any]]) -> dict[str, Any]:
            r = [s["fps"] / q["fps"] for s, q in zip(runs, plains, strict=True)]
            return {"child_nice": n, "session_fps": [round(s["fps"]) for s in runs],
                    "ratio_mean": statistics.mean(r), "ratio_min": min(r),
                    "cpu_per_10k_steps": mean_by_key([s["cpu_per_10k_steps"] for s in runs])}

        summary["arms"] = [arm(n, runs) for n, runs in by_nice.items()]
    if mpls:
        mpl_ratios = [s["fps"] / q["fps"] for s, q in zip(mpls, plains, strict=True)]
        summary.update({
            "mpl_session_fps": [round(s["fps"]) for s in mpls],
            "ratio_mpl_mean": statistics.mean(mpl_ratios), "ratio_mpl_min": min(mpl_ratios),
            "mpl_redraws": [s["mpl_redraws"] for s in mpls],
            "mpl_cpu_per_redraw": statistics.mean(s["mpl_cpu_per_redraw"] for s in mpls),
            "mpl_cpu_per_10k_steps": mean_by_key([s["cpu_per_10k_steps"] for s in mpls]),
        })
    if args.record:
        from bench.results import record

        record("throughput", summary)
    print("CPU seconds per 10,000 steps of training (mean over repeats): plain PPO "
          f"{summary['plain_cpu_per_10k_steps']:.2f}; session:")
    for name, value in summary["cpu_per_10k_steps"].items():
        print(f"  {name:28s} {value:6.2f}")
    print("Waits (voluntary context switches) per 10,000 steps: plain PPO "
          f"{summary['plain_waits_per_10k_steps']:.0f}; session:")
    for name, value in summary["waits_per_10k_steps"].items():
        print(f"  {name:28s} {value:6.0f}")
    print("The agent's seconds per 10,000 steps (mean over repeats):")
    for who, parts in summary["agent_seconds_per_10k_steps"].items():
        print(f"  {who:8s} " + ", ".join(f"{k} {v:.2f}" for k, v in parts.items()))
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
