"""The members as one batched net: equal to each member alone; the absorbing state's reward."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from prefrl_nb.reward.ensemble import RewardEnsemble
from tests.reward_for_tests import ACT, FLAGGED, IMG, VEC, failing_segments, true_labels


def test_batched_mlp_equals_each_member_run_alone() -> None:
    ens = RewardEnsemble(VEC, ACT, n_members=4, hidden_sizes=(8, 5), seed=3)
    params = ens.state_dict()["params"]
    rng = np.random.default_rng(0)
    obs, act = rng.normal(size=(6, 7, 4)), rng.uniform(-1, 1, size=(6, 7, 2))
    x = torch.cat([torch.as_tensor(obs), torch.as_tensor(act)], -1).float()  # (P, k, 6)
    raw = ens.raw_rewards(obs, act)
    assert raw.shape == (4, 6, 7)
    for m in range(4):
        h = x
        for layer in ("fcs.0", "fcs.1"):
            h = F.leaky_relu(h @ params[f"{layer}.weight"][m] + params[f"{layer}.bias"][m], 0.01)
        ref = (h @ params["out.weight"][m] + params["out.bias"][m]).squeeze(-1)
        assert torch.allclose(raw[m], ref, atol=1e-6)
    # The training path (each member its own steps) agrees with the shared-input path.
    net = ens._snapshot.net
    enc_o, enc_a, _ = ens._layout.encode(obs, act)
    own = net(enc_o.expand(4, -1, -1), enc_a.expand(4, -1, -1), shared=False)
    assert torch.allclose(own, raw.reshape(4, -1), atol=1e-6)


def test_cnn_shapes_and_reference_equivalence() -> None:
    ens = RewardEnsemble(IMG, gym.spaces.Discrete(3), hidden_sizes=(8,), seed=0)
    rng = np.random.default_rng(0)
    obs = rng.integers(0, 256, size=(2, 3, 16, 16, 2), dtype=np.uint8)
    act = rng.integers(0, 3, size=(2, 3))
    raw = ens.raw_rewards(obs, act)
    assert raw.shape == (3, 2, 3)
    assert ens.predict(obs[0], act[0]).shape == (3,)
    # Member m alone: plain convs with its 16 filters, on channels-first frames.
    p = ens.state_dict()["params"]
    x = torch.as_tensor(obs.reshape(6, 16, 16, 2)).permute(0, 3, 1, 2).float() / 255
    a = F.one_hot(torch.as_tensor(act.reshape(6)), 3).float()
    for m in range(3):
        h = x
        for i, (_, stride) in enumerate(((7, 3), (5, 2), (3, 1), (3, 1))):
            w, b = p[f"convs.{i}.weight"], p[f"convs.{i}.bias"]
            sl = slice(16 * m, 16 * (m + 1))
            h = F.leaky_relu(F.conv2d(h, w[sl], b[sl], stride, w.shape[-1] // 2), 0.01)
        h = torch.cat([h.flatten(1), a], 1)
        h = F.leaky_relu(h @ p["fcs.0.weight"][m] + p["fcs.0.bias"][m], 0.01)
        ref = (h @ p["out.weight"][m] + p["out.bias"][m]).squeeze(-1)
        assert torch.allclose(raw[m].reshape(6), ref, atol=1e-5)
    # Channels-first frames and Atari-sized frames (unpadded, as in the paper) work too.
    chw = RewardEnsemble(gym.spaces.Box(0, 255, (2, 16, 16), np.uint8), gym.spaces.Discrete(3))
    assert chw.raw_rewards(obs[0].transpose(0, 3, 1, 2), act[0]).shape == (3, 3)
    atari = RewardEnsemble(gym.spaces.Box(0, 255, (84, 84, 4), np.uint8), gym.spaces.Discrete(6))
    assert atari._snapshot.net.convs[0].padding == 0
    frames = np.zeros((2, 84, 84, 4), dtype=np.uint8)
    assert atari.predict(frames, np.array([0, 5])).shape == (2,)


def test_flagged_steps_share_one_learned_reward_per_member() -> None:
    rng = np.random.default_rng(0)
    ens = RewardEnsemble(FLAGGED, gym.spaces.Discrete(2), absorbing_flag=True, seed=0)
    left, right = failing_segments(120, 10, rng), failing_segments(120, 10, rng)
    ens.fit(left, right, true_labels(left, right), epochs=60)
    probe = np.concatenate([rng.normal(size=(50, 2)) * 3, np.ones((50, 1))], axis=1)
    per_member = ens.member_predict(probe, rng.integers(0, 2, size=50))
    # Whatever the frozen observation or the action: one value per member.
    np.testing.assert_allclose(per_member, per_member[:, :1].repeat(50, axis=1), atol=1e-6)
    live = np.concatenate([rng.normal(size=(200, 2)), np.zeros((200, 1))], axis=1)
    r_push_left = ens.predict(live, np.zeros(200, dtype=int)).mean()
    r_push_right = ens.predict(live, np.ones(200, dtype=int)).mean()
    r_abs = ens.predict(probe[:1], np.zeros(1, dtype=int))[0]
    # The labels only say "alive beats absorbed": the live reward must not depend on the
    # action, although action 0 is the one that co-occurs with the absorbing state.
    gap = min(r_push_left, r_push_right) - r_abs
    assert gap > 1.0, (r_push_left, r_push_right, r_abs)
    assert abs(r_push_left - r_push_right) < 0.2 * gap, (r_push_left, r_push_right, r_abs)


def test_absorbing_flag_needs_vector_observations_and_round_trips() -> None:
    with pytest.raises(ValueError, match="absorbing_flag needs vector observations"):
        RewardEnsemble(gym.spaces.Discrete(4), ACT, absorbing_flag=True)
    rng = np.random.default_rng(1)
    ens = RewardEnsemble(FLAGGED, gym.spaces.Discrete(2), absorbing_flag=True, seed=3)
    left, right = failing_segments(20, 6, rng), failing_segments(20, 6, rng)
    ens.fit(left, right, true_labels(left, right), epochs=5)
    other = RewardEnsemble(FLAGGED, gym.spaces.Discrete(2), absorbing_flag=True, seed=4)
    other.load_state_dict(ens.state_dict())
    obs = np.concatenate([rng.normal(size=(8, 2)), rng.integers(0, 2, (8, 1))], axis=1)
    act = rng.integers(0, 2, size=8)
    assert np.array_equal(other.predict(obs, act), ens.predict(obs, act))
    with pytest.raises(ValueError, match="absorbing_flag"):
        RewardEnsemble(FLAGGED, gym.spaces.Discrete(2)).load_state_dict(ens.state_dict())


@pytest.mark.parametrize("cnn", ["paper", "small"])
def test_the_first_conv_keeps_its_frames_as_bytes_for_the_same_gradients(cnn: str) -> None:
    from prefrl_nb.reward.encoding import InputLayout
    from prefrl_nb.reward.nets import CNNS, EnsembleNet

    space = gym.spaces.Box(0, 255, (4, 36, 36), np.uint8)
    layout = InputLayout(space, gym.spaces.Discrete(3), image_pool=CNNS[cnn].pool)
    net = EnsembleNet(3, layout, (8,), 0.0, torch.Generator().manual_seed(0), cnn=cnn)
    net.requires_grad_(True)
    c, h, w = layout.image or (0, 0, 0)
    obs = torch.randint(0, 256, (3, 10, c, h, w), dtype=torch.uint8)  # each member's steps
    act = torch.rand(3, 10, 3)
    saved: list[tuple[torch.dtype, int]] = []
    with torch.autograd.graph.saved_tensors_hooks(
            lambda t: saved.append((t.dtype, t.numel())) or t, lambda t: t):
        net(obs, act, shared=False).sum().backward()
    frames = obs.numel()
    assert (torch.uint8, frames) in saved and (torch.float32, frames) not in saved
    grads = [p.grad.clone() for p in net.parameters()]  # type: ignore[union-attr]
    # The same net as plain autograd runs it: the frames as floats into F.conv2d.
    net.zero_grad(set_to_none=True)
    x = (obs.transpose(0, 1).reshape(10, 3 * c, h, w).float() * (1.0 / 255.0)).contiguous(
        memory_format=torch.channels_last)
    first = net.convs[0]
    hid = F.leaky_relu(F.conv2d(x, first.weight, first.bias, first.stride, first.padding,
                                groups=3), 0.01)
    for conv in net.convs[1:]:
        hid = F.leaky_relu(conv(hid, shared=False), 0.01)
    hid = torch.cat([hid.reshape(10, 3, -1).transpose(0, 1), act], -1)
    for fc in net.fcs:
        hid = F.leaky_relu(fc(hid), 0.01)
    net.out(hid).sum().backward()
    for got, want in zip(grads, [p.grad for p in net.parameters()], strict=True):
        assert want is not None and torch.equal(got, want)


def test_image_rewards_do_not_depend_on_the_chunk_they_are_scored_in() -> None:
    from prefrl_nb.reward.nets import chunk_steps, forward_in_chunks

    ens = RewardEnsemble(gym.spaces.Box(0, 255, (4, 36, 36), np.uint8), gym.spaces.Discrete(3),
                         n_members=2, hidden_sizes=(8,), seed=0)
    net = ens._snapshot.net
    obs = torch.randint(0, 256, (3 * chunk_steps(True) + 20, 4, 36, 36), dtype=torch.uint8)
    act = torch.rand(len(obs), 3)
    whole = forward_in_chunks(net, obs, act, torch.device("cpu"), len(obs))
    chunked = forward_in_chunks(net, obs, act, torch.device("cpu"), chunk_steps(True))
    torch.testing.assert_close(chunked, whole, rtol=0, atol=1e-6)
