"""Shared test setup: one torch thread (the machine is shared) and headless MuJoCo."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

torch.set_num_threads(1)
