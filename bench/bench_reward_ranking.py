"""Does a finished session's r̂ order behaviours as the true reward does?

Run from the repository root on a session's database, e.g. one that
``python -m bench.reproduce run`` kept under ``runs/reproduce/``::

    .venv/bin/python -m bench.bench_reward_ranking \
        runs/reproduce/reacher/Reacher-v5-300000-700-s10-prefrl-<date>/session.sqlite

A reward model can be right on the behaviour it was labelled on and wrong between
behaviours. The script scores, with the session's published r̂ and with the true reward,
segments of: the session's final agent (deterministic), PPO with SB3's defaults trained on
the true reward for the session's steps and seed (the reference: what the task rewards;
``--reference model.zip`` uses a saved one instead),
keeping still (zero action; Box actions only) and uniform random actions, all on the same
held-out episode seeds (:func:`prefrl_nb.analysis.rank_behaviours`). A pair of behaviours is
misordered when r̂ scores one above the other although its true return is lower; when the
agent's own behaviour is above a better one, r̂ leads the agent away from it. It also says
how r̂ of the agent's steps moves when one observation entry at a time is set to its value
on the still behaviour's first step (which inputs r̂ leans on). The last line printed is
one JSON object; each run is appended to ``docs/results/reward_ranking.jsonl``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")


def input_leverage(ensemble: Any, agent_segments: list[Any], still_segments: list[Any],
                   ) -> list[float]:
    """Change of mean r̂ per step of the agent's steps when observation entry i is set to
    the still behaviour's first value, for each i (normalized units)."""
    from prefrl_nb.reward.encoding import stack_segments
    from prefrl_nb.reward.features import segment_features

    flag = ensemble.absorbing_flag
    obs, act = stack_segments(segment_features(agent_segments, flag))
    ref = np.asarray(still_segments[0].obs[0], dtype=obs.dtype)
    base = float(ensemble.predict(obs, act).mean())
    out = []
    for i in range(len(ref)):
        moved = obs.copy()
        moved[..., i] = ref[i]
        out.append(round(float(ensemble.predict(moved, act).mean()) - base, 3))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("session", type=Path, help="a finished session's database")
    parser.add_argument("--episodes", type=int, default=20, help="episodes per behaviour")
    parser.add_argument("--seed", type=int, default=1_000, help="first episode seed")
    parser.add_argument("--reference-steps", type=int, default=None,
                        help="steps of the reference PPO (default: the session's)")
    parser.add_argument("--reference", type=Path, default=None,
                        help="a saved SB3 PPO model (.zip) to use as the reference instead "
                             "of training one")
    parser.add_argument("--no-record", action="store_true")
    args = parser.parse_args()

    import gymnasium as gym
    import torch

    from bench.baselines import train_baseline
    from bench.results import record
    from prefrl_nb.analysis import play_segments, rank_behaviours
    from prefrl_nb.workbench import Workbench

    torch.set_num_threads(1)
    if not args.session.exists():
        raise SystemExit(f"no session database at {args.session}: give the path of a "
                         "session.sqlite (bench.reproduce keeps them under runs/reproduce/)")
    wb = Workbench.open(args.session)
    try:
        ensemble = wb.reward_model
        if ensemble is None:
            raise SystemExit(f"{args.session} has no fitted reward model: nothing to rank")
        config, k = wb.config, wb.segment_length
        agent = wb.agent()
        steps = args.reference_steps or config.total_timesteps
        if args.reference is not None:
            from stable_baselines3 import PPO

            if not args.reference.exists():
                raise SystemExit(f"no saved model at {args.reference}: give an SB3 .zip")
            reference = PPO.load(args.reference, device="cpu")
            steps = int(reference.num_timesteps)
        else:
            t0 = time.monotonic()
            print(f"progress: training the reference PPO on the true reward, {steps} steps",
                  flush=True)
            reference = train_baseline(dataclasses.replace(config, total_timesteps=steps)).model
            print(f"progress: reference trained in {time.monotonic() - t0:.0f} s", flush=True)
        policies: dict[str, Any] = {
            "session's agent": lambda o: agent.predict(o, deterministic=True)[0],
            "reference PPO": lambda o: reference.predict(o, deterministic=True)[0],
            "random actions": None,
        }
        if isinstance(wb.action_space, gym.spaces.Box):
            zero = np.zeros(wb.action_space.shape, dtype=wb.action_space.dtype)
            policies["keeping still"] = lambda o: zero
        ranking = rank_behaviours(ensemble, config, policies, episodes=args.episodes,
                                  segment_length=k, seed=args.seed)
        leverage = None
        if "keeping still" in policies and len(wb.observation_space.shape or ()) == 1:
            segs = {name: play_segments(config, policies[name], episodes=5, segment_length=k,
                                        seed=args.seed)
                    for name in ("session's agent", "keeping still")}
            leverage = input_leverage(ensemble, segs["session's agent"], segs["keeping still"])
    finally:
        wb.close()
    print(ranking.table())
    if leverage is not None:
        print("r̂ per step of the agent's steps with one observation entry set as when "
              "keeping still:", leverage)
    summary = {
        "session": str(args.session), "env": config.env_id, "seed": config.seed,
        "steps": config.total_timesteps, "labels": config.label_budget,
        "reference_steps": steps, "episodes": args.episodes, "segment_length": k,
        "reference": None if args.reference is None else str(args.reference),
        "behaviours": [dataclasses.asdict(s) for s in ranking.scores],
        "pooled_correlation": ranking.pooled_correlation,
        "misordered": [list(p) for p in ranking.misordered],
        "input_leverage": leverage,
    }
    if not args.no_record:
        record("reward_ranking", summary)
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
