"""Whole trials: determinism, seeding, every library object handed over by the expert, the
batch runner and its Trials JSON, and the ``handover trials`` command line."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import sim_handover.trial.runner as trial_module
from app.policies import make_policy
from core.errors import PolicyError
from core.outcomes import FAILURES, OUTCOMES, summarize
from core.suite import HOUSEHOLD_OBJECTS
from sim_handover.expert import ExpertPlanner
from sim_handover.hand import candidate_grips
from sim_handover.objects import household_object
from sim_handover.trial.batch import (
    TRIALS_SCHEMA,
    BatchJob,
    expand_trials,
    format_table,
    in_workers,
    run_batch,
    trials_document,
)
from sim_handover.trial.runner import TrialConfig, TrialKey, TrialResult, TrialRunner, build_world, grasp_set

REPO = Path(__file__).resolve().parents[2]
MAX_TRIES = 3

TRIAL_FIELDS = {"object", "setting", "repeat", "seed", "outcome", "failures", "time_to_handover_s",
                "grasp_attempts", "min_hand_distance_m", "max_ee_speed_mps", "protective_stops"}
SUMMARY_FIELDS = {"n", "success_rate", "by_setting", "by_object", "failure_rates", "mean_time_to_handover_s",
                  "mean_grasp_attempts"}


def run_trial(key: TrialKey, config: TrialConfig = TrialConfig()) -> TrialResult:
    return TrialRunner(key, ExpertPlanner(), config).run()


# --- determinism and seeding -----------------------------------------------------------------


def test_same_key_same_trial():
    key = TrialKey("remote", "middle", 0, 0)
    a, b = run_trial(key), run_trial(key)
    assert a.outcome == b.outcome
    assert a.failures == b.failures
    assert a.time_to_handover_s == b.time_to_handover_s
    assert a.sim_time_s == b.sim_time_s
    assert a.grasp_attempts == b.grasp_attempts
    assert a.to_json() == b.to_json()  # every metric, bit for bit
    assert a.outcome in OUTCOMES


def test_trial_seed_depends_on_every_part_of_the_key():
    base = TrialKey("remote", "middle", 0, 0)
    seeds = {base.trial_seed}
    for change in (dict(seed=1), dict(repeat=1), dict(object="pen"), dict(setting="left")):
        seeds.add(dataclasses.replace(base, **change).trial_seed)
    assert len(seeds) == 5
    assert base.trial_seed == TrialKey("remote", "middle", 0, 0).trial_seed
    assert 0 <= base.trial_seed < 2**32


def _scene(key: TrialKey):
    world, rng = build_world(key, TrialConfig())
    try:
        return world.grip, world.T_world_obj(), world.motion.tremor_phase, rng.integers(1 << 30)
    finally:
        world.close()


def test_same_seed_same_scene():
    key = TrialKey("medicine_box", "middle", 0, 7)
    g1, T1, ph1, r1 = _scene(key)
    g2, T2, ph2, r2 = _scene(key)
    assert g1 == g2 and ph1 == ph2 and r1 == r2
    np.testing.assert_array_equal(T1, T2)


def test_different_seeds_change_the_scene():
    scenes = [_scene(TrialKey("medicine_box", "middle", 0, s)) for s in range(4)]
    grips = {s[0] for s in scenes}
    poses = [s[1] for s in scenes]
    # the way it is held or its initial pose differs for at least one seed
    differs = len(grips) > 1 or any(not np.allclose(poses[0], T, atol=1e-6) for T in poses[1:])
    assert differs
    # the hold orientation is sampled per seed: rotations differ
    assert any(not np.allclose(poses[0][:3, :3], T[:3, :3], atol=1e-3) for T in poses[1:])
    assert len({s[2] for s in scenes}) == 4  # the tremor phase too


@pytest.mark.slow
def test_grasp_set_cache_round_trip(tmp_path, monkeypatch):
    """Sampled then cached grasps are the same set as those read back from the cache."""
    monkeypatch.setattr(trial_module, "GRASP_CACHE_DIR", tmp_path)
    monkeypatch.setattr(trial_module, "_IN_MEMORY", {})
    model = household_object("pen")
    world, _ = build_world(TrialKey("pen", "middle", 0, 0), TrialConfig())
    grip = world.grip
    world.close()
    fresh = grasp_set(model, grip, TrialConfig().grasps)
    # one file of grasps on the object, one per grip filtered against the hand
    assert len(list(tmp_path.glob("*.npy"))) == 1 + len(candidate_grips(model.extents))
    monkeypatch.setattr(trial_module, "_IN_MEMORY", {})  # read back from disk, not memory
    cached = grasp_set(model, grip, TrialConfig().grasps)
    np.testing.assert_array_equal(fresh, cached)
    assert len(fresh) > 0 and fresh.shape[1:] == (4, 4)
    np.testing.assert_allclose(fresh[:, 3], np.tile([0, 0, 0, 1], (len(fresh), 1)))


@pytest.mark.slow
def test_grasp_set_does_not_depend_on_cache_history(tmp_path, monkeypatch):
    box = household_object("medicine_box")
    twin = dataclasses.replace(box, name="pill_box")  # same geometry, another name
    grip = candidate_grips(box.extents)[0]
    config = TrialConfig().grasps
    monkeypatch.setattr(trial_module, "GRASP_CACHE_DIR", tmp_path / "cold")
    twin_alone = grasp_set(twin, grip, config)
    monkeypatch.setattr(trial_module, "GRASP_CACHE_DIR", tmp_path / "warm")
    grasp_set(box, grip, config)  # the library object was evaluated first on this machine
    twin_after_box = grasp_set(twin, grip, config)
    assert twin_alone.shape == twin_after_box.shape
    np.testing.assert_array_equal(twin_alone, twin_after_box)


# --- the expert hands over every library object ----------------------------------------------


@pytest.mark.parametrize("name", HOUSEHOLD_OBJECTS)
def test_every_library_object_can_be_grasped_by_the_expert(name):
    results = []
    for seed in range(MAX_TRIES):
        result = run_trial(TrialKey(name, "middle", 0, seed))
        results.append(result)
        assert result.outcome in OUTCOMES and result.outcome != "error"
        if result.outcome == "success":
            break
    assert results[-1].outcome == "success", [(r.trial_seed, r.outcome, r.failures) for r in results]
    ok = results[-1]
    assert ok.failures == [] and ok.grasp_attempts >= 1
    assert ok.time_to_handover_s is not None and ok.time_to_handover_s <= TrialConfig().judge.timeout_s


def test_contact_and_release_are_events_as_they_happen():
    """The live dashboard's retreating state needs the release event when the person lets go,
    not at the trial's end."""
    runner = TrialRunner(TrialKey("mug", "middle", 0, 0), ExpertPlanner(), TrialConfig())
    kinds_at = {}
    try:
        while runner.step():
            for kind, happened in (("first_contact", runner.first_contact_time), ("release", runner.world.release_time)):
                if happened is not None and kind not in kinds_at:
                    kinds_at[kind] = [e["kind"] for e in runner.events]
        result = runner.result()
    finally:
        runner.world.close()
    assert result.outcome == "success"
    assert "first_contact" in kinds_at["first_contact"] and "release" in kinds_at["release"]
    timeline = [e["kind"] for e in result.events]
    assert timeline.count("release") == 1 and timeline.count("first_contact") == 1
    assert timeline.index("first_contact") < timeline.index("release") < timeline.index("success")
    # each close says why the policy asked for it, in the event and in the trial's record
    closes = [e for e in result.events if e["kind"] == "grasp_close"]
    assert [e["detail"]["reason"] for e in closes] == result.close_reasons == ["at_grasp"] * result.grasp_attempts
    assert result.to_json()["close_reasons"] == result.close_reasons
    # the expert closes at a grasp (within its close tolerances), the simulator's poses say how near
    assert 0.0 <= result.final_close_grasp_error_m < 0.01
    assert result.to_json()["final_close_grasp_error_m"] == result.final_close_grasp_error_m


def test_the_person_opens_the_hand_over_the_opening_time_then_withdraws():
    """Released, the hold's force ramps to zero over hand_opening_s while the hand stays where
    it let go; only then is the hold gone and the hand withdrawing."""
    config = TrialConfig()
    runner = TrialRunner(TrialKey("mug", "middle", 0, 0), ExpertPlanner(), config)
    w = runner.world
    forces, hand_moves, at_release = [], [], []
    physics_step = runner.physics_step

    def recording_step():
        going_on = physics_step()
        if w.release_time is not None:
            if not at_release:
                at_release.append(w.T_world_hand()[:3, 3])
            opening = w.time - w.release_time
            forces.append((opening, w.hold_strength_n))
            hand_moves.append((opening, float(np.linalg.norm(w.T_world_hand()[:3, 3] - at_release[0]))))
        return going_on

    runner.physics_step = recording_step
    try:
        while runner.step() and (w.release_time is None or w.time < w.release_time + config.world.hand_opening_s + 0.1):
            pass
    finally:
        w.close()
    opening_s = config.world.hand_opening_s
    ramp = [f for t, f in forces if t < opening_s - 1e-9]
    assert len(ramp) >= 0.9 * opening_s * config.world.physics_hz and all(f is not None for f in ramp)
    # from the full grip at the step the release rule fired, down step by step to almost nothing
    assert ramp[0] == pytest.approx(config.world.grip_force_n) and ramp[-1] < 0.05 * config.world.grip_force_n
    assert all(a > b for a, b in zip(ramp, ramp[1:]))
    assert all(f is None for t, f in forces if t > opening_s + 1e-9)
    assert max(d for t, d in hand_moves if t <= opening_s + 1e-9) < 1e-9
    assert hand_moves[-1][1] > 0.01  # withdrawing at hand_retract_speed_mps


def test_user_mesh_object_can_be_grasped_by_the_expert(tmp_path):
    """A user object from a TOML spec and an OBJ mesh (a medicine-box-sized block, in mm)."""
    corners = [(x, y, z) for x in (-52.5, 52.5) for y in (-27.5, 27.5) for z in (-15.0, 15.0)]
    (tmp_path / "block.obj").write_text("".join(f"v {x} {y} {z}\n" for x, y, z in corners))
    spec = tmp_path / "block.toml"
    spec.write_text('name = "block"\nmesh = "block.obj"\nscale = 0.001\nmass_kg = 0.06\nfriction = 0.8\n')
    outcomes = []
    for seed in range(MAX_TRIES):
        result = run_trial(TrialKey(str(spec), "middle", 0, seed))
        outcomes.append(result.outcome)
        if result.outcome == "success":
            break
    assert outcomes[-1] == "success", outcomes


# --- batch -----------------------------------------------------------------------------------


def test_expand_trials():
    keys = expand_trials(["pen", "mug"], ["left", "middle"], 2, 5)
    assert len(keys) == 8
    assert keys[0] == TrialKey("pen", "left", 0, 5)
    assert len(set(keys)) == 8


def test_run_batch_and_trials_document():
    config = TrialConfig()
    keys = [TrialKey("pen", "middle", 0, 0), TrialKey("medicine_box", "left", 0, 0)]
    jobs = [BatchJob(k, ExpertPlanner, config, None, None) for k in keys]
    results = run_batch(jobs, workers=1, progress=False)
    assert len(results) == 2 and all(isinstance(r, TrialResult) for r in results), results
    doc = trials_document(results, policy="expert", checkpoint=None, version="test", seed=0, mode="lockstep",
                          config={"k": 1}, machine="a CPU, 2 cores")
    assert doc["schema"] == TRIALS_SCHEMA == "handover.trials/1"
    assert doc["policy"] == "expert" and doc["mode"] == "lockstep" and doc["seed"] == 0
    assert doc["machine"] == "a CPU, 2 cores"
    json.dumps(doc)  # JSON-ready
    trials = doc["trials"]
    assert len(trials) == 2
    for t, k, r in zip(trials, keys, results):
        assert TRIAL_FIELDS <= set(t), TRIAL_FIELDS - set(t)
        assert (t["object"], t["setting"], t["repeat"], t["seed"]) == (k.object, k.setting, k.repeat, k.trial_seed)
        assert t["outcome"] == r.outcome in OUTCOMES
        assert set(t["failures"]) <= set(FAILURES)
        assert t["protective_stops"] == 0 and t["grasp_attempts"] >= 0
        assert t["min_hand_distance_m"] >= 0 and t["max_ee_speed_mps"] >= 0
        if t["outcome"] == "success":
            assert t["time_to_handover_s"] > 0
        else:
            assert t["time_to_handover_s"] is None
    s = doc["summary"]
    assert SUMMARY_FIELDS <= set(s), SUMMARY_FIELDS - set(s)
    assert s["n"] == 2
    n_success = sum(t["outcome"] == "success" for t in trials)
    assert math.isclose(s["success_rate"], n_success / 2)
    assert set(s["by_setting"]) == {"middle", "left"} and set(s["by_object"]) == {"pen", "medicine_box"}
    assert s["by_object"]["pen"]["n"] == 1
    assert set(s["failure_rates"]) == {"hand_contact", "drop", "timeout"}
    for f, rate in s["failure_rates"].items():
        assert math.isclose(rate, sum(f in t["failures"] for t in trials) / 2)
    times = [t["time_to_handover_s"] for t in trials if t["time_to_handover_s"] is not None]
    if times:
        assert math.isclose(s["mean_time_to_handover_s"], float(np.mean(times)))
    else:
        assert s["mean_time_to_handover_s"] is None
    assert math.isclose(s["mean_grasp_attempts"], float(np.mean([t["grasp_attempts"] for t in trials])))

    table = format_table(doc)
    for name in ("pen", "medicine_box"):
        assert name in table
    assert "success" in table and "middle" in table and "left" in table


def test_the_summary_groups_trials_by_why_their_last_grasp_closed():
    def trial(outcome, reasons, error=None):
        return {"object": "pen", "setting": "middle", "outcome": outcome, "time_to_handover_s": None,
                "failures": [] if outcome == "success" else [outcome], "grasp_attempts": len(reasons),
                "close_reasons": reasons, "final_close_grasp_error_m": error}

    from_before_the_field = trial("success", ["cage"])
    del from_before_the_field["close_reasons"]
    trials = [trial("success", ["cage"]), trial("drop", ["cage", "budget"], 0.05), trial("drop", ["budget"], 0.02),
              trial("timeout", []), trial("success", [None]), from_before_the_field]
    closes = summarize(trials)["by_final_close_reason"]
    assert closes == {"budget": {"n": 2, "success_rate": 0.0, "outcomes": {"drop": 2}, "median_grasp_error_m": 0.035},
                      "cage": {"n": 1, "success_rate": 1.0, "outcomes": {"success": 1}, "median_grasp_error_m": None}}
    assert "last close: budget 2 (0% success, median 3.5 cm from a grasp)  cage 1 (100% success)" in format_table(
        {"trials": trials, "summary": {**summarize(trials), "error_rate": 0.0}})


def test_failing_job_becomes_an_error_trial():
    jobs = [BatchJob(TrialKey("no_such_object", "middle", 0, 0), ExpertPlanner, TrialConfig(), None, None)]
    results = run_batch(jobs, workers=1, progress=False)
    assert isinstance(results[0], dict) and "unknown object" in results[0]["error"]
    doc = trials_document(results, "expert", None, "test", 0, "lockstep", {})
    (t,) = doc["trials"]
    assert t["outcome"] == "error" and t["failures"] == [] and "no_such_object" in t["error"]
    assert doc["summary"]["error_rate"] == 1.0 and doc["summary"]["success_rate"] == 0.0
    assert "no_such_object" in format_table(doc)


def test_make_policy():
    assert isinstance(make_policy("expert"), ExpertPlanner)
    with pytest.raises(PolicyError, match="unknown policy 'nope'"):
        make_policy("nope")


# --- command line ----------------------------------------------------------------------------


def cli(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "app.cli.main", "trials", *map(str, args)], cwd=REPO,
                          capture_output=True, text=True, timeout=timeout)


def test_cli_trials_writes_the_trials_json(tmp_path):
    out = tmp_path / "t.json"
    proc = cli("--policy", "expert", "--objects", "pen", "--settings", "middle", "--out", out, "--no-progress")
    assert proc.returncode == 0, proc.stderr
    assert "pen" in proc.stdout and "success" in proc.stdout
    doc = json.loads(out.read_text())
    assert doc["schema"] == "handover.trials/1"
    assert doc["policy"] == "expert" and doc["mode"] == "lockstep"
    assert doc["config"]["judge"]["timeout_s"] == TrialConfig().judge.timeout_s
    (t,) = doc["trials"]
    assert TRIAL_FIELDS <= set(t)
    assert (t["object"], t["setting"], t["repeat"]) == ("pen", "middle", 0)
    assert t["seed"] == TrialKey("pen", "middle", 0, 0).trial_seed
    assert t["outcome"] == "success", t
    assert SUMMARY_FIELDS <= set(doc["summary"]) and doc["summary"]["n"] == 1


def test_cli_malformed_object_spec_fails_naming_file_and_field(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\nmesh = "x.obj"\nmass_kg = "heavy"\nfriction = 0.8\n')
    proc = cli("--policy", "expert", "--object-spec", bad, "--no-progress", timeout=60)
    assert proc.returncode != 0
    assert str(bad) in proc.stderr and "mass_kg" in proc.stderr and "expected" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_cli_malformed_config_fails_naming_file_and_field(tmp_path):
    bad = tmp_path / "cfg.toml"
    bad.write_text("[world]\nbogus = 1\n")
    proc = cli("--policy", "expert", "--objects", "pen", "--settings", "middle", "--config", bad,
               "--no-progress", timeout=60)
    assert proc.returncode != 0
    assert "cfg.toml" in proc.stderr and "world.bogus" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_cli_unknown_object_fails(tmp_path):
    proc = cli("--policy", "expert", "--objects", "banana", "--no-progress", timeout=60)
    assert proc.returncode != 0
    assert "banana" in proc.stderr


def test_trial_workers_run_the_numeric_libraries_on_one_thread(monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    assert list(in_workers(os.getenv, ["OMP_NUM_THREADS"] * 2, workers=2, progress=False)) == ["1", "1"]
