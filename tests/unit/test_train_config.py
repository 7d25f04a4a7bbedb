"""The training recipes under configs/train and the records of the committed checkpoints:
the shipped recipe is TrainConfig's defaults, each ablation recipe changes what its row leaves
out, and every checkpoint says which recipe, commit and command made it."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import pytest

from app.eval.ablation import DEFAULT_ROWS, parse_rows
from core.config import differing_fields, load_config, load_toml
from policy.training.config import TrainConfig

ROOT = Path(__file__).resolve().parents[2]
RECIPES = ROOT / "configs" / "train"
SHIPPED = RECIPES / "gaddpg.toml"
CHECKPOINTS = ROOT / "checkpoints"
POLICY_CHECKPOINTS = ("gaddpg", "gaddpg_no_goal_aux", "gaddpg_no_hand", "gaddpg_td3", "gaddpg_variety")


def test_the_shipped_recipe_is_the_defaults():
    assert load_config(TrainConfig, SHIPPED) == TrainConfig()


def test_the_shipped_recipe_spells_out_every_training_field():
    table = load_toml(SHIPPED)
    assert "extends" not in table
    defaults = TrainConfig()
    for section in ("scenes", "schedule", "exploration", "optim", "validation"):
        names = [f.name for f in dataclasses.fields(getattr(defaults, section))]
        assert list(table[section]) == names, section
    scalars = [f.name for f in dataclasses.fields(defaults) if not dataclasses.is_dataclass(getattr(defaults, f.name))]
    assert [k for k in table if not isinstance(table[k], dict)] == scalars


@pytest.mark.parametrize("path", sorted(RECIPES.rglob("*.toml")), ids=lambda p: str(p.relative_to(RECIPES)))
def test_every_training_recipe_loads(path):
    assert load_config(TrainConfig, path).schedule.iterations > 0


@pytest.mark.parametrize("name, differs", [
    ("no_goal_aux", ["optim.goal_aux", "policy.at_goal_m", "policy.final_approach_steps"]),
    ("no_hand", ["policy.features.hand_points"]),
    ("td3", ["schedule.dagger_iterations", "schedule.td3_iterations"]),
])
def test_each_ablation_recipe_changes_only_what_its_row_leaves_out(name, differs):
    recipe = load_config(TrainConfig, RECIPES / "ablations" / f"{name}.toml")
    shipped = json.loads(json.dumps(dataclasses.asdict(TrainConfig())))
    assert differing_fields(shipped, recipe) == differs
    assert recipe.schedule.iterations == TrainConfig().schedule.iterations  # the same budget


def test_the_smoke_recipe_is_small():
    smoke = load_config(TrainConfig, RECIPES / "smoke.toml")
    assert smoke.schedule.iterations <= 5 and smoke.validation.every == 0 and smoke.workers == 1
    assert {smoke.schedule.phase(i) for i in range(smoke.schedule.iterations)} == {"bc", "dagger", "td3"}


def test_only_the_checkpoints_an_ablation_row_uses_are_committed():
    used = {m.group(1) for _, policy in parse_rows(DEFAULT_ROWS)
            if (m := re.match(r"checkpoints/([^/]+)/", policy))}
    committed = {p.name for p in CHECKPOINTS.iterdir() if p.is_dir()}
    assert committed == used | {"gaddpg", "grasp_score"}  # the shipped policy and the gate's evaluator
    assert set(POLICY_CHECKPOINTS) <= committed


def _at(table: dict, dotted: str):
    for key in dotted.split("."):
        table = table[key]
    return table


def _leaves(table: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in table.items():
        if isinstance(value, dict):
            out.update(_leaves(value, f"{prefix}{key}."))
        else:
            out[prefix + key] = value
    return out


@pytest.mark.parametrize("name", POLICY_CHECKPOINTS)
def test_each_checkpoint_records_its_recipe_commit_and_command(name):
    import torch

    from policy.gaddpg import load_policy

    folder = CHECKPOINTS / name
    provenance = json.loads((folder / "provenance.json").read_text())
    recorded = json.loads((folder / "config.json").read_text())
    assert re.fullmatch(r"[0-9a-f]{40}", provenance["commit"])
    assert provenance["seed"] == recorded["seed"]
    assert provenance["command"].startswith(f"handover train --config {provenance['recipe']} ")
    # recipe.toml loads, and holds every value the run recorded but the fields retired since
    recipe = json.loads(json.dumps(dataclasses.asdict(load_config(TrainConfig, folder / "recipe.toml"))))
    retired = provenance.get("retired", {})
    for dotted, value in _leaves(recorded).items():
        if dotted in retired:
            assert value == retired[dotted]
        elif value is not None:
            assert _at(recipe, dotted) == value, dotted
    # and its policy is the one the checkpoint's networks were built for
    _, policy = load_policy(folder / "policy.pt", torch.device("cpu"))
    assert load_config(TrainConfig, folder / "recipe.toml").policy == policy


def test_the_shipped_checkpoint_is_the_shipped_recipe_in_the_world_it_was_trained_in():
    recorded = json.loads((CHECKPOINTS / "gaddpg" / "config.json").read_text())
    assert differing_fields(recorded, TrainConfig()) == [
        "trial.executive.closing_track_m", "trial.judge.end_at_hand_contact", "trial.world.compliant_hold",
        "trial.world.gripper_contact_force_n"]


def test_the_grasp_evaluator_records_its_recipe():
    from policy.training.grasp_score_train import GraspScoreRunConfig

    folder = CHECKPOINTS / "grasp_score"
    provenance = json.loads((folder / "provenance.json").read_text())
    assert re.fullmatch(r"[0-9a-f]{40}", provenance["commit"])
    recipe = load_config(GraspScoreRunConfig, folder / "recipe.toml")
    metrics = json.loads((folder / "metrics.json").read_text())
    assert json.loads(json.dumps(dataclasses.asdict(recipe.train))) == metrics["train_config"]
    assert provenance["seed"] == metrics["seed"]


@pytest.mark.parametrize("recipe", [SHIPPED, RECIPES / "smoke.toml", RECIPES / "ablations" / "no_hand.toml"],
                         ids=lambda p: p.name)
def test_a_config_written_as_toml_loads_back_as_itself(tmp_path, recipe):
    from core.config import as_dict, toml_text

    config = load_config(TrainConfig, recipe)
    path = tmp_path / "recipe.toml"
    path.write_text(toml_text(as_dict(config), "a header\nof two lines"))
    assert path.read_text().startswith("# a header\n# of two lines\n")
    assert load_config(TrainConfig, path) == config
