"""Does a SAC session learn a behaviour from a ``reward_fn`` teacher? The measurement
behind the bar of ``tests/test_sac_session.py``'s learning test, over seeds.

The behaviour: spin Pendulum-v1 counter-clockwise, a task the env's own reward (swing up
and balance) does not ask for. The teacher is a :class:`~prefrl_nb.teachers.PerfectTeacher`
whose ``reward_fn`` is the pendulum's angular velocity after each step, so every label
goes through the path a person's answer takes (queries, ``db.answer``, fits, r̂ scoring
the replay buffer). Pendulum's torque (at most 2) cannot lift it over the top from rest:
spinning takes pumping, a learned behaviour. The score is the mean angular velocity
(rad/s, at most 8) of the session's final policy, deterministic, over ``EVAL_EPISODES``
episodes of 200 steps from fixed starts; uniformly random actions (the untrained floor)
are scored on the same starts.

Usage::

    python -m bench.sac_learns --seeds 0 1 2 3 4
    # notebooks/09_off_policy.ipynb's sessions: SAC with the fit in its child process, and
    # PPO with the same labels and steps (its bars)
    python -m bench.sac_learns --seeds 0 1 2 3 4 --session notebook notebook-ppo

Each seed's session and its random-actions score are a row of
``docs/results/sac_learns.jsonl`` (crashes too); the last line printed is one JSON object:
the sessions' mean ± sd and lowest, the random floor's, and their seconds.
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

EVAL_EPISODES = 5
"""Episodes of 200 steps the spin is measured over (reset seeds 1000, 1001, ...)."""


def spin(obs: Any, action: Any, next_obs: Any, info: Any) -> float:
    """The teacher's per-step reward: Pendulum's angular velocity after the step."""
    return float(next_obs[2])


_NOTEBOOK = {"child_processes": True, "render_clips": None, "total_timesteps": 8000,
             "label_budget": 60}
SESSIONS: dict[str, dict[str, Any]] = {
    "test": {},
    # notebooks/09_off_policy.ipynb's: as a person runs it (the fit in a child process,
    # clips rendered for a viewer), 8,000 steps and 60 labels.
    "notebook": _NOTEBOOK,
    # The same labels and steps for PPO, in rollouts of 1,024 steps.
    "notebook-ppo": {**_NOTEBOOK, "algorithm": "ppo", "algorithm_kwargs": {"n_steps": 1024}},
    # PEBBLE's parts as switches on the test's session: exploring first (the agent trains
    # on state novelty for its first 1,000 steps of 3,000; the first labels are asked on
    # the explorer's clips), and SURF's temporal crop (each pair compared on crops of at
    # least half the segment), the value the PPO grid measured.
    "explore": {"experimental": {"explore_steps": 1000}},
    "crop": {"experimental": {"reward_temporal_crop": 0.5}},
    # QPA's hybrid experience replay: half of each batch from the newest 1,000 steps (five
    # episodes), the rest uniform.
    "recent": {"replay_buffer_kwargs": {"recent_fraction": 0.5, "recent_steps": 1000}},
}
"""The sessions measured (``--session``): overrides of :func:`spin_config`
(``experimental``: the fields of :class:`~prefrl_nb.config.experimental.Experimental`;
``replay_buffer_kwargs``: added to the agent's ``algorithm_kwargs``)."""


def spin_config(seed: int, **overrides: Any) -> Any:
    """The learning test's session: SAC on Pendulum, lockstep, 3,000 steps, 40 labels."""
    from prefrl_nb import Config
    from prefrl_nb.config.experimental import Experimental

    if isinstance(overrides.get("experimental"), dict):
        overrides = {**overrides, "experimental": Experimental(**overrides["experimental"])}
    fields: dict[str, Any] = dict(
        env_id="Pendulum-v1", algorithm="sac", total_timesteps=3000, label_budget=40,
        segment_length=25, lockstep=True, lockstep_rounds=3, render_clips=False,
        true_reward=False, eval_every=10**9, n_members=2, reward_hidden_sizes=(32, 32),
        child_processes=False, seed=seed,
        algorithm_kwargs={"policy_kwargs": {"net_arch": [64, 64]}, "learning_starts": 200,
                          "batch_size": 128, "train_freq": 1, "gradient_steps": 1})
    if "replay_buffer_kwargs" in overrides:
        overrides = dict(overrides)
        fields["algorithm_kwargs"] = {**fields["algorithm_kwargs"],
                                      "replay_buffer_kwargs": overrides.pop("replay_buffer_kwargs")}
    fields.update(overrides)
    return Config(**fields)


def mean_spin(policy: Any, episodes: int = EVAL_EPISODES) -> float:
    """Mean angular velocity over ``episodes`` episodes of ``policy(obs) -> action``."""
    import gymnasium as gym

    env = gym.make("Pendulum-v1")
    total, steps = 0.0, 0
    for episode in range(episodes):
        obs, _ = env.reset(seed=1000 + episode)
        done = False
        while not done:
            obs, _, terminated, truncated, _ = env.step(policy(obs))
            total += float(obs[2])
            steps += 1
            done = terminated or truncated
    env.close()
    return total / steps


def session_spin(seed: int, folder: Path, **overrides: Any) -> dict[str, Any]:
    """Run the session of :func:`spin_config` with the spin teacher; its final policy's
    :func:`mean_spin`, labels used and seconds."""
    import torch

    from prefrl_nb import Workbench
    from prefrl_nb.teachers import PerfectTeacher

    torch.set_num_threads(1)
    t0 = time.monotonic()
    with Workbench(spin_config(seed, **overrides), folder / f"spin-{seed}.sqlite") as wb:
        wb.start()
        wb.teach(PerfectTeacher(reward_fn=spin, seed=seed, name="spin"))
        if not wb.wait(finished=True, timeout=600):
            raise TimeoutError(f"the spin session of seed {seed} did not finish: "
                               f"{wb.status()}")
        status = wb.status()
        if status.error:
            raise RuntimeError(status.error)
        model = wb.agent()
        labels = wb.num_labels()
    seconds = time.monotonic() - t0
    score = mean_spin(lambda obs: model.predict(obs, deterministic=True)[0])
    return {"spin": round(score, 3), "labels": labels, "seconds": round(seconds, 1)}


def random_spin(seed: int) -> float:
    """:func:`mean_spin` of uniformly random torques (seeded)."""
    import gymnasium as gym

    space = gym.make("Pendulum-v1").action_space
    space.seed(seed)
    return mean_spin(lambda obs: space.sample())


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--session", nargs="+", choices=sorted(SESSIONS), default=["test"],
                        help="which sessions (the learning test's by default)")
    parser.add_argument("--no-record", action="store_true", help="print, append no row")
    args = parser.parse_args(argv)

    from bench.results import machine, record

    sessions: dict[str, list[float]] = {name: [] for name in args.session}
    randoms: list[float] = []
    seconds: dict[str, list[float]] = {name: [] for name in args.session}
    for seed, name in ((seed, name) for seed in args.seeds for name in args.session):
        load = machine()["load_1min"]
        overrides = SESSIONS[name]
        row: dict[str, Any] = {"bench": "sac_learns", "seed": seed,
                               "config": spin_config(seed, **overrides).to_dict(),
                               "eval_episodes": EVAL_EPISODES, "load_1min_before": load}
        if name != "test":
            row["session"] = name
        try:
            with tempfile.TemporaryDirectory() as tmp:
                row.update(session_spin(seed, Path(tmp), **overrides))
        except Exception as err:  # a crash is a result too: its row says so
            row["error"] = f"{type(err).__name__}: {err}"
        row["random_spin"] = round(random_spin(seed), 3)
        print("seed", json.dumps({k: v for k, v in row.items() if k != "config"}), flush=True)
        if not args.no_record:
            record("sac_learns", row)
        if "spin" in row:
            sessions[name].append(row["spin"])
            seconds[name].append(row["seconds"])
        if name == args.session[0]:
            randoms.append(row["random_spin"])

    def stats(values: list[float]) -> dict[str, Any]:
        return {"mean": round(statistics.mean(values), 3) if values else None,
                "sd": round(statistics.stdev(values), 3) if len(values) > 1 else None,
                "min": min(values, default=None), "max": max(values, default=None),
                "n": len(values)}

    summary: dict[str, Any] = {"bench": "sac_learns", "seeds": args.seeds,
                               "random_spin": stats(randoms)}
    for name in args.session:
        key = "session" if name == "test" else name.replace("-", "_")
        summary[f"{key}_spin"] = stats(sessions[name])
        summary[f"{key}_seconds"] = stats(seconds[name])
        summary[f"{key}_crashed"] = len(args.seeds) - len(sessions[name])
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
