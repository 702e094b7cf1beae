"""Where a session's agent spends its time: a breakdown per 2,048-step rollout.

Runs one asynchronous session (a perfect teacher answering one pair every ``--interval``
seconds, no viewer, as :mod:`bench.bench_throughput`) and then plain SB3 PPO on the true
reward in the same process, with timers wrapped around the pieces of the agent's loop.
Only the agent's own thread is counted, in CPU time (so that the pieces add up to the
thread's CPU time, and time it spent unable to run is one figure of its own, ``lost``).
Per rollout of the training phase:

- ``env``: the task's own ``step`` (MuJoCo) and resets;
- ``policy``: the policy's forward passes while collecting;
- ``train``: PPO's gradient epochs;
- ``scoring``: r̂ of the whole rollout (one batched call);
- ``bookkeeping``: what the session adds to every step (the simulator state and ``info``
  of :class:`prefrl_nb.envs.SessionEnv`, the reward wrapper, the segment buffer);
- ``callback``: the session's SB3 callback, apart from waits and evaluations;
- ``evaluation``: the deterministic evaluations of the live curve;
- ``waits``: the agent held (paused, lockstep turns, labeller behind);
- ``sb3``: the rest of SB3's loop (its buffers, VecEnv copies);
- ``lost``: wall time the thread did not run although it wanted to (the rollout's wall
  time minus the thread's CPU time, minus waits): the interpreter lock held by the
  session's other threads, or the core taken by another process.

Usage::

    python -m bench.bench_profile Hopper-v5 --timesteps 30000

The last line printed is one JSON object with every figure.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import tempfile
import threading
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

AGENT_THREAD = "prefrl-rl"
"""Name of the session's agent thread (see :mod:`prefrl_nb.session.workers`)."""


class Timers:
    """Exclusive seconds per name (time in a call minus time in the timed calls it made),
    counted in one thread only: the thread's CPU time, apart from ``waits`` (wall-clock
    time, during which the thread wanted nothing). Inside an evaluation nothing else is counted:
    the evaluation's own env steps and policy passes are its cost."""

    def __init__(self) -> None:
        self.seconds: defaultdict[str, float] = defaultdict(float)
        self.thread: str = AGENT_THREAD
        self._stack: list[list[Any]] = []  # [name, start, seconds of timed children]
        self._patched: list[tuple[Any, str, Any]] = []

    def wrap(self, owner: Any, attr: str, name: str) -> None:
        """Time every call of ``owner.attr`` (a class's method or a module's function)."""
        original = getattr(owner, attr)
        timers = self

        @functools.wraps(original)
        def timed(*args: Any, **kwargs: Any) -> Any:
            stack = timers._stack
            if (threading.current_thread().name != timers.thread
                    or (stack and stack[-1][0] == "evaluation")):
                return original(*args, **kwargs)
            clock = time.perf_counter if name == "waits" else time.thread_time
            frame: list[Any] = [name, clock(), 0.0]
            stack.append(frame)
            try:
                return original(*args, **kwargs)
            finally:
                stack.pop()
                inclusive = clock() - frame[1]
                timers.seconds[name] += inclusive - frame[2]
                if stack:
                    stack[-1][2] += inclusive

        setattr(owner, attr, timed)
        self._patched.append((owner, attr, original))

    def watch_gc(self) -> None:
        """Count the garbage collector's passes in the timed thread as ``gc``."""
        import gc

        started: list[float] = []

        def callback(phase: str, info: dict[str, Any]) -> None:
            if threading.current_thread().name != self.thread:
                return
            if phase == "start":
                started.append(time.thread_time())
            elif started:
                spent = time.thread_time() - started.pop()
                self.seconds["gc"] += spent
                self.seconds[f"gc{info['generation']}"] += spent
                if self._stack:  # not the piece that happened to allocate
                    self._stack[-1][2] += spent

        gc.callbacks.append(callback)
        self._gc_callback = callback

    def restore(self) -> None:
        for owner, attr, original in reversed(self._patched):
            setattr(owner, attr, original)
        self._patched.clear()
        callback = getattr(self, "_gc_callback", None)
        if callback is not None:
            import gc

            gc.callbacks.remove(callback)

    @contextmanager
    def counting(self, thread: str) -> Iterator[None]:
        self.thread = thread
        self.seconds.clear()
        try:
            yield
        finally:
            self.thread = AGENT_THREAD


def install(timers: Timers) -> None:
    """Wrap the pieces of the agent's loop, for a session and for plain PPO alike."""
    import gymnasium as gym
    from stable_baselines3 import PPO
    from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
    from stable_baselines3.common.policies import ActorCriticPolicy
    from stable_baselines3.common.vec_env import DummyVecEnv

    from prefrl_nb import evaluation
    from prefrl_nb.envs.session_env import SessionEnv
    from prefrl_nb.rl.learned_reward import LearnedRewardVecEnv
    from prefrl_nb.rl.rollouts import RolloutBuffer
    from prefrl_nb.session import acting

    for owner, attr, name in [
        (OnPolicyAlgorithm, "collect_rollouts", "sb3"),
        (PPO, "train", "train"),
        (ActorCriticPolicy, "forward", "policy"),
        (DummyVecEnv, "step_wait", "sb3"),
        (DummyVecEnv, "reset", "sb3"),
        # The task itself: the outermost wrapper gymnasium's make puts on it.
        (gym.wrappers.TimeLimit, "step", "env"),
        (gym.wrappers.TimeLimit, "reset", "env"),
        (SessionEnv, "step", "bookkeeping"),
        (LearnedRewardVecEnv, "step_wait", "bookkeeping"),
        (RolloutBuffer, "add", "bookkeeping"),
        (LearnedRewardVecEnv, "score_rollout", "scoring"),
        (acting.SessionCallback, "_on_step", "callback"),
        (acting.SessionCallback, "_on_rollout_start", "callback"),
        (acting.SessionCallback, "_on_rollout_end", "callback"),
        (evaluation, "evaluate_model", "evaluation"),
        (threading.Event, "wait", "waits"),
    ]:
        timers.wrap(owner, attr, name)


PIECES = ("env", "policy", "train", "scoring", "bookkeeping", "callback", "evaluation",
          "waits", "sb3", "gc", "gc0", "gc1", "gc2")


def breakdown(seconds: dict[str, float], wall: float, cpu: float,
              rollouts: int) -> dict[str, float]:
    """Seconds per rollout of each piece (see the module's docstring)."""
    parts = {k: seconds.get(k, 0.0) for k in PIECES}
    parts["lost"] = max(0.0, wall - cpu - parts["waits"])
    parts["wall"] = wall
    parts["cpu"] = cpu
    return {k: v / max(rollouts, 1) for k, v in parts.items()}


def run_session(args: argparse.Namespace, timers: Timers) -> dict[str, Any]:
    from bench.session_wait import wait_for_phase, wait_until_finished
    from prefrl_nb import Config, Workbench
    from prefrl_nb.session import acting
    from prefrl_nb.teachers import PerfectTeacher

    cfg = Config(env_id=args.env_id, total_timesteps=args.timesteps, label_budget=args.labels,
                 initial_label_fraction=0.05, labels_done_at=1.0, seed=args.seed,
                 lockstep=False)
    clock: dict[str, float] = {}
    start = acting.SessionCallback._on_training_start

    def on_training_start(self: Any) -> None:
        start(self)
        if args.pin:
            from prefrl_nb import child

            os.sched_setaffinity(0, {0})  # this thread only (Linux)
            for _, pid in child.running():
                os.sched_setaffinity(pid, {1})
            for t in threading.enumerate():
                if t is not threading.current_thread() and t.native_id is not None:
                    os.sched_setaffinity(t.native_id, {1})
        timers.seconds.clear()  # count the training phase only
        clock["wall"], clock["cpu"] = time.perf_counter(), time.thread_time()
        clock["n0"] = self.num_timesteps

    original_end = acting.SessionCallback._on_training_end

    def on_training_end(self: Any) -> None:
        clock["wall_total"] = time.perf_counter() - clock["session_start"]
        clock["wall"] = time.perf_counter() - clock["wall"]
        clock["cpu"] = time.thread_time() - clock["cpu"]
        clock["steps"] = self.num_timesteps - clock["n0"]
        original_end(self)

    from prefrl_nb.session.fitting import RewardFitter

    fit_now = RewardFitter.fit_now

    def first_fits_only(self: Any, *a: Any, **k: Any) -> bool:
        if self.fitted_labels > 0 and "n0" in clock:
            self.fitted_labels = self.db.num_comparisons(trainable_only=True)
            return True
        return fit_now(self, *a, **k)

    if args.no_refits:
        RewardFitter.fit_now = first_fits_only  # type: ignore[method-assign]
    acting.SessionCallback._on_training_start = on_training_start  # type: ignore[method-assign]
    acting.SessionCallback._on_training_end = on_training_end  # type: ignore[method-assign]
    try:
        db = Path(tempfile.mkdtemp()) / "profile.sqlite"
        with Workbench(cfg, db) as wb:
            clock["session_start"] = time.perf_counter()
            wb.start()
            wb.teach(PerfectTeacher(), interval=args.interval)
            wait_for_phase(wb, {"training"}, timeout=600)
            wait_until_finished(wb, stall_timeout=300, poll=0.5)
            reports = [report for _, report in wb.history().fits]
    finally:
        acting.SessionCallback._on_training_start = start  # type: ignore[method-assign]
        RewardFitter.fit_now = fit_now  # type: ignore[method-assign]
        acting.SessionCallback._on_training_end = original_end  # type: ignore[method-assign]
    rollouts = round(clock["steps"] / 2048)
    out = breakdown(dict(timers.seconds), clock["wall"], clock["cpu"], rollouts)
    fit_seconds = sum(r.seconds for r in reports)
    return {"per_rollout_s": out, "rollouts": rollouts, "fps": clock["steps"] / clock["wall"],
            "fits": len(reports), "fit_seconds": fit_seconds,
            "fits_per_minute": 60 * len(reports) / clock["wall_total"],
            "fit_share_of_wall": fit_seconds / clock["wall_total"],
            "fit_epochs": [r.epochs for r in reports]}


def run_plain(args: argparse.Namespace, timers: Timers) -> dict[str, Any]:
    from stable_baselines3.common.vec_env import DummyVecEnv

    from prefrl_nb import Config
    from prefrl_nb.envs.make import make_env
    from prefrl_nb.rl.agent import build_agent

    cfg = Config(env_id=args.env_id, total_timesteps=args.timesteps, seed=args.seed)
    venv = DummyVecEnv([lambda: make_env(cfg)])
    model = build_agent(cfg, venv)
    with timers.counting(threading.current_thread().name):
        wall, cpu = time.perf_counter(), time.thread_time()
        model.learn(args.timesteps)
        wall, cpu = time.perf_counter() - wall, time.thread_time() - cpu
        rollouts = round(model.num_timesteps / 2048)
        out = breakdown(dict(timers.seconds), wall, cpu, rollouts)
    venv.close()
    return {"per_rollout_s": out, "rollouts": rollouts, "fps": model.num_timesteps / wall}


def table(session: dict[str, float], plain: dict[str, float]) -> str:
    rows = ["| piece | session (ms) | plain PPO (ms) |", "|---|---|---|"]
    for key in session:
        p = plain.get(key)
        rows.append(f"| {key} | {1000 * session[key]:.0f} | "
                    f"{'' if p is None else f'{1000 * p:.0f}'} |")
    return "\n".join(rows)


def main(argv: list[str] | None = None, report: Callable[[str], None] = print) -> dict[str, Any]:
    import torch

    torch.set_num_threads(1)
    p = argparse.ArgumentParser()
    from bench.session_wait import add_session_arguments

    add_session_arguments(p)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--record", action="store_true",
                   help="append the summary to docs/results/profile.jsonl")
    p.add_argument("--slow-polls", action="store_true",
                   help="experiment: other threads poll at most 4 times a second")
    p.add_argument("--no-refits", action="store_true",
                   help="fit only until the agent starts (to see what refits cost it)")
    p.add_argument("--pin", action="store_true",
                   help="pin the agent's thread to core 0 and the child processes to core 1")
    args = p.parse_args(argv)
    if args.slow_polls:
        from prefrl_nb import child

        child._POLL_S = 0.25
        event_wait, sleep = threading.Event.wait, time.sleep

        def slow_wait(self: Any, timeout: float | None = None) -> bool:
            if timeout is not None and threading.current_thread().name != AGENT_THREAD:
                timeout = max(timeout, 0.25)
            return event_wait(self, timeout)

        def slow_sleep(seconds: float) -> None:
            sleep(max(seconds, 0.25) if threading.current_thread().name != AGENT_THREAD
                  else seconds)

        threading.Event.wait = slow_wait  # type: ignore[method-assign]
        time.sleep = slow_sleep  # type: ignore[assignment]
    timers = Timers()
    install(timers)
    timers.watch_gc()
    try:
        session = run_session(args, timers)
        plain = run_plain(args, timers)
    finally:
        timers.restore()
    report(table(session["per_rollout_s"], plain["per_rollout_s"]))
    summary = {"env": args.env_id, "timesteps": args.timesteps, "cores": os.cpu_count(),
               "session": session, "plain": plain,
               "fps_ratio": session["fps"] / plain["fps"]}
    if args.record:
        from bench.results import record

        record("profile", {**summary, "slow_polls": args.slow_polls,
                           "no_refits": args.no_refits, "pin": args.pin})
    report(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
