"""policy.checkpoint and golden outputs of a tiny fixed network (tests/golden/)."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from policy.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from policy.fused_actor import FusedActor
from policy.networks import Actor, Critic
from policy.pointnet import SAConfig, TrunkConfig

GOLDEN = Path(__file__).parent / "golden" / "policy_tiny.npz"
TINY = TrunkConfig(
    sa1=SAConfig(8, 0.03, 8, (8, 8, 16)),
    sa2=SAConfig(8, 0.06, 8, (16, 16, 32)),
    sa3=SAConfig(None, 0.0, 0, (32, 32, 32)),
    fc=(32, 16),
    norm="batch",  # eval-mode BatchNorm under test too; independent of the default sizes
)
HIDDEN = (16, 16)


def _tiny_networks(seed: int):
    torch.manual_seed(seed)
    return Actor(trunk=TINY, hidden=HIDDEN).eval(), Critic(trunk=TINY, hidden=HIDDEN).eval()


def _config() -> dict:
    return {"trunk": dataclasses.asdict(TINY), "hidden": list(HIDDEN), "point_channels": 1}


def _inputs():
    g = torch.Generator().manual_seed(7)
    pts = (torch.rand(3, 128, 3, generator=g) - 0.5) * 0.1 + torch.tensor([0.0, 0.0, 0.2])
    feats = (torch.rand(3, 128, 1, generator=g) < 0.05).float()
    action = (torch.rand(3, 6, generator=g) * 2 - 1) * 0.05
    return pts, feats, action, torch.tensor([20.0, 7.0, 1.0])


def _outputs(actor, critic, inputs) -> dict:
    pts, feats, action, remaining = inputs
    with torch.no_grad():
        a, g = actor(pts, feats, remaining)
        c = critic(pts, feats, action, remaining)
    return {"action": a, "goal": g, "q1": c.q1, "q2": c.q2, "critic_goal": c.goal}


def _write_golden() -> None:
    actor, critic = _tiny_networks(seed=0)
    inputs = _inputs()
    weights = {f"actor.{k}": v for k, v in actor.state_dict().items()}
    weights |= {f"critic.{k}": v for k, v in critic.state_dict().items()}
    np.savez_compressed(GOLDEN, **{k: v.numpy() for k, v in weights.items()},
                        **{f"out.{k}": v.numpy() for k, v in _outputs(actor, critic, inputs).items()})


@pytest.mark.skipif(not os.environ.get("HANDOVER_WRITE_GOLDEN"), reason="set HANDOVER_WRITE_GOLDEN=1 to rewrite")
def test_write_golden():
    _write_golden()


def test_tiny_network_reproduces_golden_outputs():
    # weights come from the file too, so only the computation is under test (not torch's init)
    data = np.load(GOLDEN)
    actor, critic = _tiny_networks(seed=123)
    for prefix, net in (("actor.", actor), ("critic.", critic)):
        net.load_state_dict({k[len(prefix):]: torch.from_numpy(data[k]) for k in data.files if k.startswith(prefix)})
    got = _outputs(actor, critic, _inputs())
    for name, value in got.items():
        np.testing.assert_allclose(value.numpy(), data[f"out.{name}"], rtol=1e-4, atol=1e-5, err_msg=name)
    assert np.abs(data["out.action"]).max() > 0 and not np.allclose(data["out.q1"], data["out.q2"])


def test_checkpoint_reloads_to_identical_actions(tmp_path):
    actor, critic = _tiny_networks(seed=0)
    path = save_checkpoint(tmp_path / "ck" / "policy.pt", {"actor": actor, "critic": critic}, _config(),
                           {"seed": 0, "iteration": 12})
    fresh_actor, fresh_critic = _tiny_networks(seed=1)
    inputs = _inputs()
    before = _outputs(fresh_actor, fresh_critic, inputs)
    ck = load_checkpoint(path, {"actor": fresh_actor, "critic": fresh_critic}, expected_config=_config())
    assert ck.meta == {"seed": 0, "iteration": 12} and ck.config == json.loads(json.dumps(_config()))
    want, got = _outputs(actor, critic, inputs), _outputs(fresh_actor, fresh_critic, inputs)
    assert not torch.equal(before["action"], want["action"])  # the load did change something
    for name in want:
        torch.testing.assert_close(got[name], want[name], rtol=0, atol=0)


def test_checkpoint_refuses_other_config_names_networks_and_garbage(tmp_path):
    actor, critic = _tiny_networks(seed=0)
    path = save_checkpoint(tmp_path / "policy.pt", {"actor": actor, "critic": critic}, _config(), {})
    other = _config()
    other["trunk"]["sa1"]["nsample"] = 16
    with pytest.raises(CheckpointError, match=r"trunk\.sa1\.nsample: 8 in the file, expected 16"):
        load_checkpoint(path, expected_config=other)
    with pytest.raises(CheckpointError, match="asked for \\['actor'\\]"):
        load_checkpoint(path, {"actor": actor})
    wrong_shape = Actor(trunk=dataclasses.replace(TINY, fc=(32, 8)), hidden=HIDDEN)
    with pytest.raises(CheckpointError, match="'actor' does not fit"):
        load_checkpoint(path, {"actor": wrong_shape, "critic": critic})
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="junk.pt"):
        load_checkpoint(tmp_path / "junk.pt")
    with pytest.raises(CheckpointError, match="JSON-like"):
        save_checkpoint(tmp_path / "bad.pt", {"actor": actor}, {"trunk": TINY}, {})


def test_the_fused_actor_reproduces_the_golden_outputs():
    data = np.load(GOLDEN)
    torch.manual_seed(123)
    actor = Actor(trunk=TINY, hidden=HIDDEN)
    actor.load_state_dict({k[len("actor."):]: torch.from_numpy(data[k]) for k in data.files if k.startswith("actor.")})
    pts, feats, _, remaining = _inputs()
    action, goal = FusedActor(actor.eval())(pts, feats, remaining)
    np.testing.assert_allclose(action.numpy(), data["out.action"], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(goal.numpy(), data["out.goal"], rtol=1e-4, atol=1e-5)
