"""A replay buffer's stored sampling and grouping indices: the ones the networks would compute,
kept through the ring, a save and a load, and an update on them is the update without them."""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from app.bench.policy import synthetic_episode
from core.config import load_config
from policy.pointnet import TrunkConfig, sample_groups
from policy.training.agent import Agent
from policy.training.config import TrainConfig
from policy.training.replay import ReplayBuffer
from policy.training.stored_groups import group_fields


def _smoke() -> TrainConfig:
    """The smoke recipe's configuration (its small network and point counts)."""
    return load_config(TrainConfig, Path(__file__).resolve().parents[2] / "configs" / "train" / "smoke.toml")


def _filled(trunk: TrunkConfig | None, n_points: int, capacity: int = 300) -> ReplayBuffer:
    buffer = ReplayBuffer(capacity, n_points, trunk)
    for seed, n in enumerate((90, 1, 130, 57, 110)):  # 388 steps into 300 slots: the ring wraps mid-episode
        buffer.add_episode(synthetic_episode(n, n_points, seed))
    return buffer


def _assert_groups_of_points(batch: dict[str, np.ndarray], trunk: TrunkConfig) -> None:
    for prefix in ("", "next_"):
        computed = sample_groups(torch.as_tensor(batch[prefix + "points"].astype(np.float32)), trunk)
        for name, groups in zip(("sa1", "sa2"), computed):
            np.testing.assert_array_equal(batch[f"{prefix}{name}_centres"], groups.centres.numpy())
            np.testing.assert_array_equal(batch[f"{prefix}{name}_neighbours"], groups.neighbours.numpy())


def test_a_buffer_keeps_the_indices_the_networks_compute_from_its_points(tmp_path):
    for trunk, n_points in ((_smoke().policy.network.trunk, 128), (TrunkConfig(), 200)):  # SA2 by FPS, and not
        buffer = _filled(trunk, n_points)
        batch = buffer.sample(256, np.random.default_rng(1))
        assert set(group_fields(trunk, n_points)) <= set(batch)
        _assert_groups_of_points(batch, trunk)
        buffer.save(tmp_path / "with.npz")
        again = ReplayBuffer.load(tmp_path / "with.npz", 300, n_points, trunk)
        for k, v in buffer.data.items():
            np.testing.assert_array_equal(again.data[k][: again.size], v[: buffer.size], err_msg=k)


def test_a_buffer_saved_without_indices_gets_them_on_loading(tmp_path):
    trunk, n_points = _smoke().policy.network.trunk, 128
    plain = _filled(None, n_points)
    assert not any(k.startswith("sa") for k in plain.sample(4, np.random.default_rng(0)))
    plain.save(tmp_path / "plain.npz")
    loaded = ReplayBuffer.load(tmp_path / "plain.npz", 300, n_points, trunk)
    grouped = _filled(trunk, n_points)
    for k, v in grouped.data.items():
        np.testing.assert_array_equal(loaded.data[k][: loaded.size], v[: grouped.size], err_msg=k)
    _assert_groups_of_points(loaded.sample(64, np.random.default_rng(2)), trunk)


@pytest.mark.slow
def test_updates_on_stored_indices_are_the_updates_without_them():
    config = _smoke()
    config = dataclasses.replace(config, optim=dataclasses.replace(config.optim, policy_delay=1))
    trunk, n_points = config.policy.network.trunk, config.policy.features.n_points
    buffer = _filled(trunk, n_points)
    group_keys = set(buffer.batch_group_keys)
    torch.manual_seed(0)
    stored = Agent(config.policy, config.optim, torch.device("cpu"))
    computed = copy.deepcopy(stored)
    rng = np.random.default_rng(3)
    for update in range(6):
        batch = buffer.sample(config.optim.batch_size, rng)
        without = {k: v for k, v in batch.items() if k not in group_keys}
        if update % 2:
            torch.manual_seed(update)  # the same target-policy noise for both
            a = stored.td3_update(batch)
            torch.manual_seed(update)
            b = computed.td3_update(without)
        else:
            a, b = stored.bc_update(batch), computed.bc_update(without)
        assert a == b
    stored.refresh_statistics([batch])
    computed.refresh_statistics([without])
    for name in ("actor", "critic", "actor_target", "critic_target", "acting_actor"):
        theirs = getattr(computed, name).state_dict()
        for k, v in getattr(stored, name).state_dict().items():
            assert torch.equal(v, theirs[k]), (name, k)
