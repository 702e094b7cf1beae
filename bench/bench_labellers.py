"""Many labellers on one PostgreSQL session: answers per second, answer → next pair latency,
lost or duplicated answers, and the runner's steps/s beside them.

Run from the repository root::

    MUJOCO_GL=egl .venv/bin/python -m bench.bench_labellers [--labellers 1 5 20 50]
        [--paces person fast] [--seconds 60] [--pin] [--warmup]
    MUJOCO_GL=egl .venv/bin/python -m bench.bench_labellers --soak-minutes 60 --labellers 20

A throwaway PostgreSQL cluster is started (as the tests start theirs). For each count of
labellers and each pace, a runner (``Workbench(cfg, url)`` on Pendulum-v1 with PPO, as a
lecturer's kernel runs it: it fits r̂ in its fit process on every answer as they come
and trains the agent) gets a session of its own, its pool filled before it starts with
enough pairs of random-action Pendulum segments for every labeller at its pace (so the
figures are the store's and the runner's, not the label schedule's), and that many
labeller processes join it with ``prefrl_nb.join``, each answering what it is handed out
from the stored segments' true rewards (the better true return; no clips are rendered,
and a labeller process imports neither torch nor a simulator: the checks are in its
output). At a person's pace a labeller answers 3 s after it was shown a pair; as fast as
it can, at once.

Per labeller process: every acknowledged answer (``answer()`` returned its comparison),
and the latency from calling ``answer()`` to holding the next pair (the commit, plus the
wait for a pair when its prefetched ones ran out). At the end every acknowledged answer is
looked up in the database (same comparison id, pair, labeller and label): one missing is
a lost answer; a pair answered more often than handed out (no overlap: once), or an answer
in the database that nobody acknowledged, is a duplicate. The runner's steps/s are its
agent's timesteps over the labelling window, and its steps per CPU second of the runner's
own process (what the labellers cost it, whatever else the machine runs); the first
1-labeller session at the same pace, run in the same invocation, is the baseline of both
ratios (a second one at the end shows how far the machine drifted meanwhile).

With ``--soak-minutes``, one session of ``--labellers`` labellers at a person's pace runs
that long; the memory (RSS and PSS) of every process (runner, its child processes,
labellers, the server's backends) is sampled every ``--sample-seconds`` and recorded.

Rows go to ``docs/results/labellers.jsonl`` (crashes too). The machine has two cores; the
labeller processes, the runner, its fit process and the server share them: figures are
those of that machine under its load, recorded with each row. With ``--pin``, the runner's
process (its agent and its threads) keeps the first core to itself, and its fit process,
the labellers and the server share the others, as in a class where each labeller has a
machine of their own: the runner's steps/s then show in wall time what the labellers cost
the agent through the runner's process, and the fit's pace what they cost the rest.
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
import traceback
from pathlib import Path
from typing import Any

from bench.results import REPO, record

PERSON_S = 3.0
"""A person's pace: one answer 3 s after a pair is shown."""
ENV = "Pendulum-v1"


# --------------------------------------------------------------------------- a labeller
def labeller_main(url: str, name: str, pace: float, seconds: float, out: str) -> None:
    """One labeller process: join, answer for ``seconds``, write what it did to ``out``."""
    import prefrl_nb
    from prefrl_nb.data.errors import AlreadyAnsweredError

    lab = prefrl_nb.join(url, labeller=name)
    acks: list[tuple[int, int, str]] = []
    latencies: list[float] = []
    conflicts = starved = 0
    errors: list[str] = []
    t_end = time.monotonic() + seconds
    first = time.monotonic()
    q = lab.next_query(timeout=30.0)
    first_pair_s = time.monotonic() - first
    try:
        while q is not None and time.monotonic() < t_end:
            if pace > 0:
                time.sleep(pace)  # watching the clips
            left, right = q.left.true_return, q.right.true_return
            assert left is not None and right is not None
            label = "left" if left > right else "right" if right > left else "equal"
            t0 = time.perf_counter()
            try:
                c = lab.answer(q.id, label)
                assert c.id is not None
                acks.append((c.id, q.id, label))
            except AlreadyAnsweredError:
                conflicts += 1
            q = lab.next_query(timeout=0.0)
            if q is None:  # its prefetched pairs ran out: wait for one
                starved += 1
                q = lab.next_query(timeout=max(0.1, t_end - time.monotonic()))
            latencies.append(time.perf_counter() - t0)
    except Exception:  # noqa: BLE001 - reported in the row
        errors.append(traceback.format_exc())
    finally:
        lab.close()
    status = Path("/proc/self/status").read_text()
    # VmHWM, not ru_maxrss: the latter keeps the forking runner's peak across exec.
    peak = int(status.split("VmHWM:")[1].split()[0]) / 1024
    Path(out).write_text(json.dumps({
        "labeller": name, "acks": acks, "latencies": latencies, "conflicts": conflicts,
        "starved": starved, "errors": errors, "first_pair_s": first_pair_s,
        "torch_imported": "torch" in sys.modules, "mujoco_imported": "mujoco" in sys.modules,
        "packages": sorted({m.split(".")[0] for m in sys.modules if not m.startswith("_")}
                           & {"torch", "mujoco", "scipy", "pandas", "pyarrow", "matplotlib",
                              "stable_baselines3", "IPython", "ipywidgets", "av", "cv2"}),
        "peak_rss_mib": round(peak, 1),
    }))


# --------------------------------------------------------------------------- a session
def _config(seconds: float) -> Any:
    from prefrl_nb.config import Config

    # The pool is filled before the start (prefill), so that pairs never run out for the
    # labellers: the point is the store and the runner, not the label schedule.
    return Config(env_id=ENV, total_timesteps=10_000_000, label_budget=1_000_000,
                  initial_label_fraction=0.0001, wait_for_initial_labels=False,
                  render_clips=False, lease_seconds=60.0, checkpoint_every=1e9, seed=0)


def _spawn(url: str, n: int, pace: float, seconds: float, folder: Path,
           tag: str, cpus: set[int] | None = None) -> list[tuple[subprocess.Popen[bytes], Path]]:
    procs = []
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    for i in range(n):
        out = folder / f"{tag}-{i}.json"
        p = subprocess.Popen(
            [sys.executable, "-m", "bench.bench_labellers", "--as-labeller", url,
             f"teacher:l{i:02d}", str(pace), str(seconds), str(out)], env=env)
        if cpus is not None:
            os.sched_setaffinity(p.pid, cpus)
        procs.append((p, out))
        # At a person's pace, labellers join spread over one pace, as a class does.
        time.sleep(pace / n if pace else 0.02)
    return procs


def _memory(procs: list[tuple[subprocess.Popen[bytes], Path]], server_pid: int | None
            ) -> dict[str, float]:
    """MiB of RSS of every process: the runner, its children, labellers, the server's."""
    import psutil

    out: dict[str, float] = {}
    me = psutil.Process()
    labeller_pids = {p.pid: i for i, (p, _) in enumerate(procs)}
    for proc in [me, *me.children(recursive=True)]:
        try:
            rss = proc.memory_info().rss / 2**20
        except psutil.Error:
            continue
        if proc.pid == me.pid:
            out["runner"] = round(rss, 1)
        elif proc.pid in labeller_pids:
            out[f"labeller {labeller_pids[proc.pid]:02d}"] = round(rss, 1)
        else:
            out[f"runner child {proc.pid}"] = round(rss, 1)
    if server_pid is not None:
        try:
            server = psutil.Process(server_pid)
            backends = server.children()
            out["server"] = round(server.memory_info().rss / 2**20, 1)
            out["server backends, summed"] = round(
                sum(b.memory_info().rss for b in backends) / 2**20, 1)
            out["server backends"] = len(backends)
        except psutil.Error:
            pass
    return out


def _cpu(labellers: list[tuple[subprocess.Popen[bytes], Path]]) -> tuple[float, float]:
    """CPU seconds so far of the runner's own process, and of its children (the fit and
    clip processes) other than the labellers."""
    import psutil

    me = psutil.Process()
    skip = {p.pid for p, _ in labellers}
    own = me.cpu_times()
    children = 0.0
    for child in me.children(recursive=True):
        if child.pid in skip:
            continue
        try:
            t = child.cpu_times()
        except psutil.Error:
            continue
        children += t.user + t.system
    return own.user + own.system, children


def _thread_cpu() -> dict[int, tuple[str, float]]:
    """CPU seconds so far of each thread of the runner's own process: thread id → (name,
    seconds). Python threads are named by their ``threading`` name, the others (torch's,
    the C libraries') by the kernel's."""
    import threading

    tick = os.sysconf("SC_CLK_TCK")
    names = {t.native_id: t.name for t in threading.enumerate() if t.native_id is not None}
    out: dict[int, tuple[str, float]] = {}
    for task in Path("/proc/self/task").iterdir():
        try:
            stat = (task / "stat").read_text()
        except OSError:
            continue
        tid = int(task.name)
        comm = stat[stat.index("(") + 1:stat.rindex(")")]
        fields = stat[stat.rindex(")") + 2:].split()
        out[tid] = (names.get(tid, comm), (int(fields[11]) + int(fields[12])) / tick)
    return out


def _thread_cpu_spent(before: dict[int, tuple[str, float]],
                      after: dict[int, tuple[str, float]]) -> dict[str, float]:
    """CPU seconds each thread (summed by name) spent between two :func:`_thread_cpu`."""
    spent: dict[str, float] = {}
    for tid, (name, cpu) in after.items():
        d = cpu - before.get(tid, (name, 0.0))[1]
        spent[name] = spent.get(name, 0.0) + d
    return {k: round(v, 2) for k, v in sorted(spent.items(), key=lambda kv: -kv[1])
            if v > 0}


def _preempted(name: str) -> int:
    """Involuntary context switches so far of the runner's thread called ``name``."""
    import threading

    for t in threading.enumerate():
        if t.name == name and t.native_id is not None:
            try:
                status = Path(f"/proc/self/task/{t.native_id}/status").read_text()
            except OSError:
                return 0
            return int(status.split("nonvoluntary_ctxt_switches:")[1].split()[0])
    return 0


def _parents() -> dict[int, int]:
    """Every process's parent, by process id."""
    parents: dict[int, int] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            parents[int(stat.parent.name)] = int(stat.read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
    return parents


def _children(pid: int) -> list[int]:
    return [p for p, parent in _parents().items() if parent == pid]


def _pin_tree(pid: int, cpus: set[int]) -> None:
    """Keep process ``pid`` and every process below it on ``cpus`` (those it starts later
    inherit them)."""
    parents = _parents()
    tree, grew = {pid}, True
    while grew:
        below = {p for p, parent in parents.items() if parent in tree} - tree
        tree |= below
        grew = bool(below)
    for p in tree:
        try:
            os.sched_setaffinity(p, cpus)
        except OSError:  # ended meanwhile
            pass


def _server_pid(folder: Path) -> int | None:
    try:
        return int((folder / "data" / "postmaster.pid").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return None


def prefill(wb: Any, pairs: int, seed: int = 0) -> int:
    """Store ``pairs`` queries between segments of random-action Pendulum episodes in the
    session's pool before it starts, so that labellers never wait for the runner's
    schedule (the runner then asks no more until its schedule passes them). Returns the
    number of segments stored."""
    import numpy as np

    from bench.random_segments import random_action_segments

    k = wb.segment_length
    n_segments = max(40, min(2_000, pairs // 4))
    segments = random_action_segments(ENV, n_segments, k, seed)
    ids = wb.db.add_segments(segments)
    rng = np.random.default_rng(seed)
    seen: set[tuple[int, int]] = set()
    chosen: list[tuple[int, int, float | None]] = []
    while len(chosen) < pairs:
        i, j = (int(x) for x in rng.choice(len(ids), size=2, replace=False))
        if (i, j) not in seen and (j, i) not in seen:
            seen.add((i, j))
            chosen.append((ids[i], ids[j], None))
    for s in range(0, pairs, 5_000):
        wb.db.add_queries(chosen[s:s + 5_000], timestep=0)
    return len(ids)


def run_session(server: Any, n: int, pace: float, seconds: float, folder: Path,
                sample_s: float | None = None,
                others: set[int] | None = None) -> dict[str, Any]:
    """One session with ``n`` labellers at ``pace`` for ``seconds``: its row's figures."""
    import prefrl_nb
    from prefrl_nb.data.store import PreferenceDB

    url = server.url()
    wb = prefrl_nb.Workbench(_config(seconds), url)
    # Enough pairs for every labeller at its pace, and a fifth more.
    per_s = n / pace if pace else 150.0
    n_pairs = int(1.2 * per_s * seconds) + 100
    prefill(wb, n_pairs)
    wb.start()
    started = time.monotonic()
    while wb.status().timesteps == 0 and time.monotonic() - started < 300:
        if wb.status().error:  # RL running first: the window measures its steps
            raise RuntimeError(wb.status().error)
        time.sleep(0.5)
    if others is not None:  # the runner's child processes (its fit) beside the labellers
        for child in _children(os.getpid()):
            _pin_tree(child, others)
    tag = f"{n}-{'fast' if pace == 0 else 'person'}-{int(time.time())}"
    procs = _spawn(url, n, pace, seconds, folder, tag, others)
    # The window: from the last labeller's start to the first one's end.
    t0, steps0 = time.monotonic(), wb.status().timesteps
    cpu0 = _cpu(procs)
    threads0 = _thread_cpu()
    preempted0 = _preempted("prefrl-rl")
    memory: list[dict[str, Any]] = []
    window_end = t0 + max(1.0, seconds - (pace if pace else 1.0) - 5.0)
    next_sample = t0
    while time.monotonic() < window_end:
        if sample_s is not None and time.monotonic() >= next_sample:
            memory.append({"t": round(time.monotonic() - t0, 1),
                           **_memory(procs, _server_pid(server.folder))})
            next_sample += sample_s
        time.sleep(0.5)
        if wb.status().error:
            break
    t1, steps1 = time.monotonic(), wb.status().timesteps
    cpu1 = _cpu(procs)
    threads1 = _thread_cpu()
    preempted1 = _preempted("prefrl-rl")
    for p, _ in procs:
        p.wait(timeout=seconds + 120)
    status = wb.status()
    fits = len(wb.history().fits)
    wb.stop()
    wb.close()
    outs: list[dict[str, Any]] = []
    for p, out in procs:
        outs.append(json.loads(out.read_text()) if out.exists()
                    else {"errors": [f"labeller exited {p.returncode} without output"],
                          "acks": [], "latencies": [], "conflicts": 0, "starved": 0})
    # Every acknowledged answer, looked up in the database.
    with PreferenceDB(url, create=False) as db:
        stored = {c.id: c for c in db.comparisons()}
    acked = [(a, o.get("labeller")) for o in outs for a in o["acks"]]
    lost = sum(1 for (cid, qid, label), who in acked
               if cid not in stored or stored[cid].label != label
               or stored[cid].labeller != who or stored[cid].query_id != qid)
    acked_ids = {cid for (cid, _, _), _ in acked}
    by_query: dict[int, int] = {}
    for c in stored.values():
        if c.query_id is not None and c.labeller.startswith("teacher:l"):
            by_query[c.query_id] = by_query.get(c.query_id, 0) + 1
    duplicated = (sum(k - 1 for k in by_query.values() if k > 1)
                  + sum(1 for cid, c in stored.items()
                        if c.labeller.startswith("teacher:l") and cid not in acked_ids))
    latencies = sorted(x for o in outs for x in o["latencies"])
    span = max(1e-9, seconds)

    def pct(q: float) -> float | None:
        return (round(1000 * latencies[min(len(latencies) - 1, int(q * len(latencies)))], 1)
                if latencies else None)

    row = {
        "labellers": n, "pace": "fast" if pace == 0 else "person", "pace_s": pace,
        "pool_pairs": n_pairs,
        "seconds": seconds, "answers": len(acked),
        "answers_per_s": round(len(acked) / span, 2),
        "latency_p50_ms": pct(0.50), "latency_p95_ms": pct(0.95), "latency_max_ms": pct(1.0),
        "lost": lost, "duplicated": duplicated,
        "conflicts": sum(o["conflicts"] for o in outs),
        "starved": sum(o["starved"] for o in outs),
        "labeller_errors": [e for o in outs for e in o["errors"]][:3],
        "runner_steps_per_s": round((steps1 - steps0) / max(1e-9, t1 - t0), 1),
        "runner_window_s": round(t1 - t0, 1), "runner_error": status.error,
        # Steps per CPU second of the runner's process: what the labellers cost it,
        # whatever else the (shared, loaded) machine runs meanwhile.
        "runner_steps_per_cpu_s": round((steps1 - steps0) / max(1e-9, cpu1[0] - cpu0[0]), 1),
        "runner_children_cpu_s": round(cpu1[1] - cpu0[1], 1),
        # Where the runner's own CPU went over the window, per thread (by name).
        "runner_thread_cpu_s": _thread_cpu_spent(threads0, threads1),
        # Times the agent's thread was taken off its core while it could run: how much
        # the machine's other processes (the labellers, the server's backends) cut in.
        "runner_rl_preempted": preempted1 - preempted0,
        "runner_exited_threads_cpu_s": round(
            cpu1[0] - cpu0[0] - sum(_thread_cpu_spent(threads0, threads1).values()), 2),
        "fits": fits, "labels": status.labels,
        "labeller_torch_imported": any(o.get("torch_imported") for o in outs),
        "labeller_mujoco_imported": any(o.get("mujoco_imported") for o in outs),
        "labeller_peak_rss_mib_max": max((o.get("peak_rss_mib") or 0 for o in outs),
                                         default=None),
        "load_1min_end": round(os.getloadavg()[0], 2),
        "pinned": others is not None,
    }
    if memory:
        row["memory"] = memory
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--labellers", type=int, nargs="+", default=[1, 5, 20, 50])
    parser.add_argument("--paces", nargs="+", choices=("person", "fast"),
                        default=["person", "fast"])
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--soak-minutes", type=float, default=None)
    parser.add_argument("--sample-seconds", type=float, default=60.0)
    parser.add_argument("--warmup", action="store_true",
                        help="first a 1-labeller session at a person's pace, recorded as a "
                             "warm-up and not taken as the baseline (a process's first "
                             "session is its slowest)")
    parser.add_argument("--pin", action="store_true",
                        help="the runner's process on the first core alone; its fit process, "
                             "the labellers and the server on the others")
    parser.add_argument("--as-labeller", nargs=5, metavar=("URL", "NAME", "PACE", "SECONDS",
                                                            "OUT"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.as_labeller:
        url, name, pace, seconds, out = args.as_labeller
        labeller_main(url, name, float(pace), float(seconds), out)
        return
    from prefrl_nb.data.local_server import PostgresNotInstalledError, start_local_server

    try:
        server = start_local_server()
    except PostgresNotInstalledError as err:
        raise SystemExit(str(err)) from None
    others: set[int] | None = None
    if args.pin:
        cores = sorted(os.sched_getaffinity(0))
        if len(cores) < 2:
            raise SystemExit(f"--pin needs two cores or more; this process may use {cores}")
        others = set(cores[1:])
        os.sched_setaffinity(0, {cores[0]})  # the runner's process and what it starts
        server_pid = _server_pid(server.folder)
        if server_pid is None:
            raise SystemExit(f"--pin: no postmaster.pid under {server.folder}")
        _pin_tree(server_pid, others)
    invocation = time.strftime("%Y-%m-%d %H:%M:%S")  # the rows of one run, compared together
    folder = Path(tempfile.mkdtemp(prefix="prefrl-labellers-"))
    os.chdir(folder)  # a server session's checkpoints are kept beside the runner (NAME.ckpt)
    rows: list[dict[str, Any]] = []
    try:
        if args.soak_minutes is not None:
            n = args.labellers[0]
            start = time.time()
            try:
                row = run_session(server, n, PERSON_S, 60 * args.soak_minutes, folder,
                                  sample_s=args.sample_seconds, others=others)
            except Exception:  # noqa: BLE001 - a crash is a row too
                row = {"labellers": n, "pace": "person", "crash": traceback.format_exc()}
            row["soak"] = True
            row["duration_s"] = round(time.time() - start, 1)
            mem = row.get("memory") or []
            if len(mem) >= 3:  # growth: last sample against the one a third of the way in
                third = mem[len(mem) // 3]
                row["rss_growth_mib"] = {k: round(mem[-1][k] - third[k], 1) for k in mem[-1]
                                         if k in third and k != "t"
                                         and isinstance(mem[-1][k], float)}
            record("labellers", row)
            rows.append(row)
        else:
            if args.warmup:  # the process's first session runs slower: not a baseline
                row = run_session(server, 1, PERSON_S, args.seconds, folder, others=others)
                record("labellers", {**row, "warmup": True, "invocation": invocation})
            for pace_name in args.paces:
                pace = PERSON_S if pace_name == "person" else 0.0
                base: float | None = None
                base_cpu: float | None = None
                for n in args.labellers:
                    try:
                        row = run_session(server, n, pace, args.seconds, folder,
                                          others=others)
                    except Exception:  # noqa: BLE001 - a crash is a row too
                        row = {"labellers": n, "pace": pace_name,
                               "crash": traceback.format_exc()}
                    if n == 1 and base is None and "runner_steps_per_s" in row:
                        base = row["runner_steps_per_s"]  # a later 1 shows the drift
                        base_cpu = row["runner_steps_per_cpu_s"]
                    row["runner_cpu_vs_one_labeller"] = (
                        round(row["runner_steps_per_cpu_s"] / base_cpu, 3)
                        if base_cpu and "runner_steps_per_cpu_s" in row else None)
                    row["runner_vs_one_labeller"] = (
                        round(row["runner_steps_per_s"] / base, 3)
                        if base and "runner_steps_per_s" in row else None)
                    row["invocation"] = invocation
                    record("labellers", row)
                    rows.append(row)
                    print(json.dumps({k: v for k, v in row.items() if k != "memory"}),
                          flush=True)
    finally:
        server.close()
    summary = [{k: r.get(k) for k in ("labellers", "pace", "answers_per_s", "latency_p50_ms",
                                       "latency_p95_ms", "lost", "duplicated",
                                       "runner_vs_one_labeller", "duration_s")} for r in rows]
    print(json.dumps({"rows": summary, "median_p95_ms": statistics.median(
        [r["latency_p95_ms"] for r in rows if r.get("latency_p95_ms") is not None] or [0])}))


if __name__ == "__main__":
    main()
