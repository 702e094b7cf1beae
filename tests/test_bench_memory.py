"""bench.memory.holders: who holds a process's arrays and tensors."""

import numpy as np
import torch

from bench.memory import holders


class _Slotted:
    __slots__ = ("frames",)

    def __init__(self, frames: np.ndarray) -> None:
        self.frames = frames


def test_holders_count_each_block_once_for_the_first_root() -> None:
    frames = np.zeros(2**20, dtype=np.uint8)  # 1 MiB
    weights = torch.zeros(2**18)  # 1 MiB of float32
    net = torch.nn.Linear(512, 512)  # 1 MiB and 2 KiB
    out = holders({
        "buffer": [_Slotted(frames), frames[:10]],  # a view of the same block
        "model": {"frames": frames, "weights": weights, "net": net},
    })
    assert out["buffer"] == 1.0
    assert out["model"] == 2.0  # the weights and the net; the frames were the buffer's
    assert out["all arrays and tensors"] >= 3.0


def test_a_tensor_shared_with_numpy_counts_once() -> None:
    t = torch.zeros(2**18)
    out = holders({"both": [t, t.numpy()]})
    assert out["both"] == 1.0
