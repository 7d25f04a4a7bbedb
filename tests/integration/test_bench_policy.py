"""`handover bench policy`'s figures: a real (tiny) run, the checkpoint's own input size."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch

from app.bench.policy import POINTS, bench_policy
from core.config import load_config
from policy.features import FeatureConfig
from policy.gaddpg import build_actor, save_policy
from policy.training.config import TrainConfig

TINY = Path(__file__).resolve().parents[2] / "configs" / "train" / "smoke.toml"


@pytest.mark.slow
def test_the_checkpoint_is_timed_at_its_own_input_size_with_the_hand(tmp_path):
    tiny = load_config(TrainConfig, TINY).policy
    threads = torch.get_num_threads()
    config = dataclasses.replace(tiny, features=FeatureConfig(n_object_points=64, hand_points=16))
    path = tmp_path / "policy.pt"
    save_policy(path, build_actor(config).eval(), config)

    doc = bench_policy(trunk=tiny.network.trunk, calls=4, updates=3, batch=4, checkpoint=path)

    assert doc["policy_actor_inference_ms"]["points"] == POINTS
    assert doc["policy_actor_inference_ms"]["n"] == 4
    timed = doc["policy_actor_inference_checkpoint_ms"]
    assert (timed["points"], timed["hand_points"], timed["n"]) == (80, 16, 4)
    assert 0 < timed["min"] <= timed["median"] <= timed["max"]
    bc, td3 = doc["policy_bc_update_ms"], doc["td3_update"]  # the trainer's updates, at the checkpoint's input size
    assert (bc["n"], bc["points"], bc["batch"]) == (3, 80, 4) and bc["computed_groups_median_ms"] > 0
    assert (td3["n"], td3["points"], td3["batch"], td3["unit"]) == (3, 80, 4, "ms")  # a policy-delay cycle each
    assert td3["critic_fusion"] == "points"
    assert min(td3["critic_only_median_ms"], td3["with_actor_median_ms"], td3["features_fusion_median_ms"]) > 0
    assert torch.get_num_threads() == threads  # the bench's 2 threads were only its own


@pytest.mark.slow
def test_without_a_checkpoint_only_the_fixed_size_figures_are_reported():
    tiny = load_config(TrainConfig, TINY).policy
    doc = bench_policy(trunk=tiny.network.trunk, calls=2, updates=1, batch=2)
    assert set(doc) == {"policy_actor_inference_ms", "td3_update", "policy_bc_update_ms"}
