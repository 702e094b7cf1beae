"""What a clip renderer beside the agent costs it: in a thread vs in a child process.

PPO trains on Hopper-v5 (true reward, one env) alone, then with a pair of clips rendered
and encoded once a second in a thread of the same process, then in a
:class:`prefrl_nb.session.clip_process.ClipProcess`. Prints the env steps/s of each.

Usage::

    python -m bench.bench_render_contention [--timesteps 6000]
"""

from __future__ import annotations

import argparse
import os
import threading
import time
from collections.abc import Callable

os.environ.setdefault("MUJOCO_GL", "egl")


def main() -> None:
    import gymnasium as gym
    import numpy as np
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    from prefrl_nb.envs.session_env import SessionEnv
    from prefrl_nb.media.pair import render_pair
    from prefrl_nb.media.render import ClipRenderer
    from prefrl_nb.rl.rollouts import RolloutBuffer
    from prefrl_nb.session.clip_process import ClipProcess

    torch.set_num_threads(1)
    p = argparse.ArgumentParser()
    p.add_argument("--timesteps", type=int, default=6_000)
    args = p.parse_args()

    venv = DummyVecEnv([lambda: SessionEnv(gym.make("Hopper-v5"))])
    buffer = RolloutBuffer(1, max_steps=5_000, env_id="Hopper-v5", hold_steps=45)
    obs = venv.reset()
    rng = np.random.default_rng(0)
    for _ in range(600):
        action = rng.uniform(-1, 1, (1, 3)).astype(np.float32)
        new, _, dones, infos = venv.step(action)
        buffer.add(np.asarray(obs), action, np.asarray(new), dones, infos)
        obs = new
    left, right = buffer.sample(2, 45, rng)

    def ppo_steps_per_s() -> float:
        model = PPO("MlpPolicy", gym.make("Hopper-v5"), verbose=0, seed=0)
        t0 = time.monotonic()
        model.learn(args.timesteps)
        return args.timesteps / (time.monotonic() - t0)

    def beside(
        render: Callable[[], object], stop: threading.Event,
        done: Callable[[], object] = lambda: None,
    ) -> threading.Thread:
        def loop() -> None:
            while not stop.is_set():
                t0 = time.monotonic()
                render()
                stop.wait(max(0.0, 1.0 - (time.monotonic() - t0)))
            done()  # in this thread: a renderer is closed where it was made

        thread = threading.Thread(target=loop, daemon=True)
        thread.start()
        return thread

    alone = ppo_steps_per_s()

    stop = threading.Event()
    box: dict[str, ClipRenderer] = {}

    def in_thread() -> object:
        if "r" not in box:
            box["r"] = ClipRenderer("Hopper-v5", width=160, height=160)
        return render_pair(box["r"], left, right, 30)

    thread = beside(in_thread, stop, lambda: box["r"].close())
    with_thread = ppo_steps_per_s()
    stop.set()
    thread.join()

    process = ClipProcess("Hopper-v5", width=160, height=160)
    process.render_pair(left, right, 30)  # started and warm before timing
    stop = threading.Event()
    thread = beside(lambda: process.render_pair(left, right, 30), stop)
    with_process = ppo_steps_per_s()
    stop.set()
    thread.join()
    process.close()

    print(f"PPO Hopper-v5: alone {alone:.0f} steps/s; clip pair a second in a thread "
          f"{with_thread:.0f} ({with_thread / alone:.2f}); in a child process "
          f"{with_process:.0f} ({with_process / alone:.2f})")


if __name__ == "__main__":
    main()
