"""The study recorder: the trial-event stream into the store, bad events dropped, the
dashboard's questionnaire answers kept with participant and session, and over real Zenoh in
separate processes a recorder SIGKILLed mid-trial that loses no finished trial."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from app.dashboard.controls import questionnaire_params, session_message
from app.nodes.recorder_node import RecorderNode, questionnaire_step, recorder_step
from app.recording.trial_events import TrialEventError, trial_end_detail, trial_start_detail, trial_stream
from app.runtime.messages import Codec, Decoder, Header, SessionControl, TrialEvent, topics
from app.runtime.transport import TransportConfig, open_session
from study.store import StudyStore, to_trial_json

ROOT = Path(__file__).resolve().parents[2]
VERSION = "0.1.0+gtest"


def result(i: int = 0, **over) -> dict:
    """A Trials JSON record shaped like TrialResult.to_json() (the i-th of a run)."""
    t = {"object": "pen", "setting": "left_to_right", "repeat": i, "seed": 4242 + i, "outcome": "success",
         "failures": [], "time_to_handover_s": 3.1 + 0.01 * i, "grasp_attempts": 2, "min_hand_distance_m": 0.071,
         "max_ee_speed_mps": 0.83, "protective_stops": 0, "sim_time_s": 4.2, "grip": "axis0+",
         "close_reasons": ["score", None]}  # the second attempt's reason unknown (a live trial)
    t.update(over)
    return t


# the shape of TrialRunner.timeline(): trial_start and trial_end frame it
TIMELINE = [{"t_s": 0.0, "kind": "trial_start"}, {"t_s": 0.0, "kind": "robot_motion_start"},
            {"t_s": 0.4, "kind": "human_motion_start"}, {"t_s": 1.2, "kind": "grasp_close", "detail": {"attempt": 1}},
            {"t_s": 1.8, "kind": "grasp_open", "detail": {"attempt": 1}},
            {"t_s": 2.4, "kind": "grasp_close", "detail": {"attempt": 2}}, {"t_s": 2.45, "kind": "first_contact"},
            {"t_s": 2.6, "kind": "human_motion_stop"}, {"t_s": 2.9, "kind": "release"},
            {"t_s": 3.1, "kind": "success", "detail": {"outcome": "success"}},
            {"t_s": 4.2, "kind": "robot_motion_stop"}, {"t_s": 4.2, "kind": "trial_end"}]


def start(i: int = 0, session_uid: str = "S1", **over) -> dict:
    r = result(i)
    fields = dict(trial_uid=f"{session_uid}-T{i}", session_uid=session_uid, object=r["object"], setting=r["setting"],
                  repeat=r["repeat"], seed=7, trial_seed=r["seed"], policy="expert", checkpoint="")
    fields.update(over)
    return trial_start_detail(**fields)


def messages(stream, source: str = "sim") -> list[TrialEvent]:
    """The stream as it travels: encoded and decoded again."""
    codec, decoder = Codec(), Decoder(TrialEvent)
    out = []
    for seq, (kind, detail) in enumerate(stream):
        msg = TrialEvent(header=Header(source=source, seq=seq, capture_time_s=detail["t_s"]), kind=kind, detail=detail)
        out.append(decoder.decode(codec.encode(msg)))
    assert all(m is not None for m in out)
    return out


def event(kind: str, **detail) -> TrialEvent:
    return TrialEvent(header=Header(source="test", seq=0, capture_time_s=0.0), kind=kind, detail=detail)


def questionnaire(participant: str, answers: dict, scale: int = 7) -> SessionControl:
    """What the dashboard's Submit sends, as it travels."""
    msg = session_message("questionnaire", questionnaire_params(participant, scale, answers), source="dashboard",
                          seq=0, now_s=0.0)
    return Decoder(SessionControl).decode(Codec().encode(msg))


def stored_answers(store: StudyStore) -> list[tuple]:
    codes = {p["id"]: p["code"] for p in store.participants()}
    return [(codes[a["participant_id"]], a["session_id"], a["statement_id"], a["value"], a["scale"])
            for a in store.answers()]


def comparable(store: StudyStore, trial: dict) -> tuple[dict, list]:
    row = {k: v for k, v in trial.items() if k not in ("id", "session_id", "trial_uid", "recorded_at")}
    return row, [(e["t_s"], e["kind"], e["detail"]) for e in store.events(trial["id"])]


@pytest.fixture
def store(tmp_path):
    with StudyStore(tmp_path / "study.db") as s:
        yield s


@pytest.mark.parametrize("record", [
    result(),
    result(outcome="drop", failures=["drop", "timeout"], time_to_handover_s=None, grasp_attempts=3),
    # the shape of sim_handover.trial.batch.error_trial: nulls, no sim_time_s, an 'error' message
    {k: v for k, v in result(outcome="error", time_to_handover_s=None, grasp_attempts=0, min_hand_distance_m=None,
                             max_ee_speed_mps=None, error="Traceback: boom").items() if k != "sim_time_s"},
])
def test_stream_records_the_same_rows_as_record_trial(store, record):
    timeline = TIMELINE if record["outcome"] == "success" else [e for e in TIMELINE if e["kind"] != "success"]
    stream = trial_stream(start(), record, timeline)
    assert [k for k, _ in stream][0] == "trial_start" and stream[-1][0] == "trial_end"
    done = [recorder_step(store, m, version=VERSION) for m in messages(stream)]
    assert [d.action for d in done] == ["began"] + ["appended"] * (len(stream) - 2) + ["finished"]
    one_shot = store.record_trial(store.start_session("expert", VERSION), record, timeline)
    streamed, reference = store.trial(done[0].trial_id), store.trial(one_shot)
    assert comparable(store, streamed) == comparable(store, reference)
    assert streamed["status"] == "complete" and streamed["trial_uid"] == "S1-T0"
    assert to_trial_json(streamed) == {**record, "sim_time_s": record.get("sim_time_s")}
    session = store.session(streamed["session_id"])
    assert (session["session_uid"], session["policy"], session["software_version"], session["seed"],
            session["checkpoint"]) == ("S1", "expert", VERSION, 7, None)


def test_trials_of_a_session_share_one_session_row_and_participant(store):
    for i in range(2):
        for m in messages(trial_stream(start(i, participant="P03", mode="live"), result(i), TIMELINE)):
            recorder_step(store, m, version=VERSION)
    for m in messages(trial_stream(start(0, session_uid="S2"), result(0), TIMELINE)):
        recorder_step(store, m, version=VERSION)
    sessions = store.sessions()
    assert [(s["session_uid"], s["mode"]) for s in sessions] == [("S1", "live"), ("S2", None)]
    trials = store.trials()
    assert [(t["session_id"], t["repeat"]) for t in trials] == [(sessions[0]["id"], 0), (sessions[0]["id"], 1),
                                                                 (sessions[1]["id"], 0)]
    (p,) = store.participants()
    assert p["code"] == "P03" and [t["participant_id"] for t in trials] == [p["id"], p["id"], None]


def test_bad_events_are_dropped_with_a_reason(store):
    def step(msg):
        return recorder_step(store, msg, version=VERSION)

    assert step(event("teleport", trial_uid="x", t_s=0.0)).reason == "unknown_kind"
    assert step(event("release", t_s=1.0)).reason == "invalid"                   # no trial_uid
    assert step(event("release", trial_uid="x", t_s=-1.0)).reason == "invalid"
    assert step(event("release", trial_uid="never-began", t_s=1.0)).reason == "unknown_trial"
    bad_start = {k: v for k, v in start().items() if k != "session_uid"}
    got = step(event("trial_start", **bad_start))
    assert got.reason == "invalid" and "'session_uid'" in got.message
    assert store.trials(status=None) == []
    began = step(event("trial_start", **start()))
    assert began.action == "began"
    assert step(event("trial_start", **start())).reason == "duplicate_start"
    assert step(event("trial_start", **start(5, policy="servo"))).reason == "invalid"  # one policy per session
    end = trial_end_detail(result(), trial_uid="S1-T0", t_s=4.2)
    got = step(event("trial_end", **{**end, "failures": 3}))
    assert got.reason == "invalid" and "'failures'" in got.message
    got = step(event("trial_end", **{**end, "outcome": "won"}))
    assert got.reason == "invalid" and "'outcome'" in got.message
    got = step(event("trial_end", **{k: v for k, v in end.items() if k != "grasp_attempts"}))
    assert got.reason == "invalid" and "'grasp_attempts'" in got.message
    assert store.trial(began.trial_id)["status"] == "in_flight"   # refused results leave it in flight
    assert step(event("trial_end", **end)).action == "finished"
    assert step(event("release", trial_uid="S1-T0", t_s=5.0)).reason == "not_in_flight"
    assert [e["kind"] for e in store.events(began.trial_id)] == ["trial_start", "trial_end"]


def test_a_new_start_marks_the_trial_left_in_flight_incomplete(store):
    first = recorder_step(store, event("trial_start", **start(0)), version=VERSION)
    recorder_step(store, event("robot_motion_start", trial_uid="S1-T0", t_s=0.0), version=VERSION)
    second = recorder_step(store, event("trial_start", **start(1)), version=VERSION)
    assert second.abandoned == (first.trial_id,)
    assert store.trial(first.trial_id)["status"] == "incomplete" and len(store.events(first.trial_id)) == 2
    assert store.trial(second.trial_id)["status"] == "in_flight"


def test_questionnaire_answers_are_stored_with_participant_and_session(store):
    began = recorder_step(store, event("trial_start", **start(participant="P03")), version=VERSION)
    (participant,) = store.participants()
    done = questionnaire_step(store, questionnaire("P03", {"fluency": 6, "trust": 2}), session_id=began.session_id)
    assert (done.action, done.session_id) == ("answered", began.session_id)
    sid = began.session_id
    assert stored_answers(store) == [("P03", sid, "fluency", 6, 7), ("P03", sid, "trust", 2, 7)]
    assert store.answers(participant_id=participant["id"], session_id=began.session_id) == store.answers()
    # a participant the store has not met yet is added; no session known keeps the answers all the same
    questionnaire_step(store, questionnaire("P09", {"fluency": 1}, scale=5), session_id=None)
    assert stored_answers(store)[-1] == ("P09", None, "fluency", 1, 5)


def test_a_bad_questionnaire_is_dropped_whole(store):
    good = questionnaire("P04", {"fluency": 3})
    too_high = SessionControl(header=good.header, command="questionnaire",
                              params={**good.params, "answer.trust": 8})
    got = questionnaire_step(store, too_high, session_id=None)
    assert got.reason == "invalid" and "'trust'" in got.message and "1..7" in got.message
    no_code = SessionControl(header=good.header, command="questionnaire", params={**good.params, "participant": ""})
    assert "'participant'" in questionnaire_step(store, no_code, session_id=None).message
    assert store.answers() == [] and store.participants() == []  # nothing half-written
    with pytest.raises(ValueError, match="'questionnaire' command"):
        questionnaire_step(store, SessionControl(header=good.header, command="start"), session_id=None)


def test_stream_contract_errors_name_the_field():
    with pytest.raises(TrialEventError, match="'repeat' must be an integer"):
        start(repeat="0")
    with pytest.raises(TrialEventError, match=r"unknown fields \['operator'\]"):
        start(operator="Ann")
    with pytest.raises(TrialEventError, match="lacks Trials JSON fields"):
        trial_end_detail({"outcome": "success"}, trial_uid="u", t_s=1.0)
    with pytest.raises(TrialEventError, match="detail values must be"):
        trial_stream(start(), result(), [{"t_s": 1.0, "kind": "release", "detail": {"where": [1, 2]}}])
    with pytest.raises(TrialEventError, match="kind 'teleport'"):
        trial_stream(start(), result(), [{"t_s": 1.0, "kind": "teleport"}])


# --- over Zenoh ---------------------------------------------------------------------------

def _free_port() -> int:
    from app.runtime.transport import free_loopback_port

    return free_loopback_port()


def test_node_records_a_trial_its_questionnaire_and_counts_bad_payloads(tmp_path):
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    ns = "rectest"
    node_session = open_session(TransportConfig(listen=(endpoint,), namespace=ns))
    try:
        node = RecorderNode(node_session, ns, tmp_path / "study.db")
        pub_session = open_session(TransportConfig(listen=(), connect=(endpoint,), namespace=ns))
        try:
            key = topics.key(ns, topics.TRIAL_EVENT)
            deadline = time.monotonic() + 20
            while node.stats()["decoder"]["malformed"] == 0 and time.monotonic() < deadline:
                pub_session.put(key, b"\x00not msgpack")   # until the subscription has reached us
                time.sleep(0.05)
            codec = Codec()
            sent = [event("teleport", trial_uid="x", t_s=0.0)] + messages(trial_stream(start(), result(), TIMELINE))
            for m in sent:
                pub_session.put(key, codec.encode(m))
            while node.stats()["recorded"].get("finished", 0) == 0 and time.monotonic() < deadline:
                time.sleep(0.05)
            # after the trial, as the dashboard sends them: a session command (not the study's record) and answers
            control_key = topics.key(ns, topics.CONTROL_SESSION)
            next_trial = session_message("next", {}, source="dashboard", seq=0, now_s=0.0)
            pub_session.put(control_key, codec.encode(next_trial))
            pub_session.put(control_key, codec.encode(questionnaire("P05", {"fluency": 5, "trust": 4})))
            while node.stats()["recorded"].get("answered", 0) == 0 and time.monotonic() < deadline:
                time.sleep(0.05)
        finally:
            pub_session.close()
        node.close()
    finally:
        node_session.close()
    stats = node.stats()
    assert stats["recorded"] == {"began": 1, "appended": len(TIMELINE) - 2, "finished": 1, "answered": 1, "dropped": 1}
    assert stats["dropped"] == {"unknown_kind": 1} and stats["decoder"]["malformed"] >= 1 and stats["errors"] == 0
    with StudyStore(tmp_path / "study.db") as s:
        (t,) = s.trials()
        assert to_trial_json(t) == result()
        assert stored_answers(s) == [("P05", t["session_id"], "fluency", 5, 7), ("P05", t["session_id"], "trust", 4, 7)]


PUBLISHER = textwrap.dedent("""
    import json, sys, time
    import zenoh
    from app.runtime.messages import Codec, Header, TrialEvent, topics
    from app.recording.trial_events import trial_stream
    from app.runtime.transport import TransportConfig, open_session
    endpoint, ns, plan = sys.argv[1], sys.argv[2], json.loads(sys.argv[3])
    session = open_session(TransportConfig(listen=(), connect=(endpoint,), namespace=ns))
    deadline = time.monotonic() + 30
    while not any(r.ok is not None for r in session.liveliness().get(topics.node_key(ns, "recorder"), timeout=1.0)):
        assert time.monotonic() < deadline, "no recorder came up"
        time.sleep(0.1)
    # trial events must not be dropped under load: block rather than drop
    pub = session.declare_publisher(topics.key(ns, topics.TRIAL_EVENT),
                                    congestion_control=zenoh.CongestionControl.BLOCK)
    codec, seq = Codec(), 0
    for trial in plan:
        stream = trial_stream(trial["start"], trial["result"], trial["timeline"])
        if trial.get("cut_after") is not None:
            stream = stream[:trial["cut_after"]]
        for kind, detail in stream:
            pub.put(codec.encode(TrialEvent(header=Header(source="sim", seq=seq, capture_time_s=time.time()),
                                            kind=kind, detail=detail)))
            seq += 1
    print("sent", flush=True)
    sys.stdin.readline()   # stay connected until the test is done
    session.close()
""")


@pytest.mark.slow
def test_recorder_killed_mid_trial_loses_no_finished_trial(tmp_path):
    db, ns, port = tmp_path / "study.db", "killtest", _free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    plan = [{"start": start(i), "result": result(i), "timeline": TIMELINE} for i in range(3)]
    plan.append({"start": start(3), "result": result(3), "timeline": TIMELINE, "cut_after": 4})
    recorder_cmd = [sys.executable, "-m", "app.cli.main", "node", "recorder", "--db", str(db), "--namespace", ns]
    recorder = subprocess.Popen(recorder_cmd + ["--listen", endpoint], cwd=ROOT, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
    publisher = subprocess.Popen([sys.executable, "-c", PUBLISHER, endpoint, ns, json.dumps(plan)], cwd=ROOT,
                                 stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                 env=dict(os.environ, PYTHONPATH=str(ROOT)))
    try:
        assert publisher.stdout.readline().strip() == "sent", publisher.stderr.read()
        # this process reads the store while the recorder writes it (WAL): wait for the 4th trial's events
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            with StudyStore(db) as s:
                flying = s.trials(status="in_flight")
                if len(s.trials()) == 3 and flying and len(s.events(flying[0]["id"])) == 4:
                    break
            time.sleep(0.05)
        recorder.send_signal(signal.SIGKILL)
        recorder.wait(timeout=10)
        assert recorder.returncode == -signal.SIGKILL
    finally:
        for proc in (recorder, publisher):
            if proc.poll() is None:
                proc.kill()
            proc.communicate(timeout=10)
    with StudyStore(db) as s:                     # reopened: 3 complete trials, the 4th still in flight
        assert s.integrity_check() == "ok"
        trials = s.trials()
        assert [to_trial_json(t) for t in trials] == [p["result"] for p in plan[:3]]
        for t in trials:
            assert [(e["t_s"], e["kind"], e["detail"]) for e in s.events(t["id"])] == \
                [(e["t_s"], e["kind"], e.get("detail", {})) for e in TIMELINE]
        (left,) = s.trials(status="in_flight")
        assert left["trial_uid"] == "S1-T3" and len(s.events(left["id"])) == 4
    # the next recorder to start marks it incomplete; the finished ones stay as they are
    done = subprocess.run(recorder_cmd + ["--duration-s", "0.5"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert f"marked incomplete at start [{left['id']}]" in done.stdout
    with StudyStore(db) as s:
        assert [t["id"] for t in s.trials(status="incomplete")] == [left["id"]]
        assert [to_trial_json(t) for t in s.trials()] == [p["result"] for p in plan[:3]]


def test_node_cli_needs_db_for_the_recorder_only(capsys):
    from app.cli.main import main

    for argv in (["node", "recorder"], ["node", "perception", "--db", "study.db"]):
        with pytest.raises(SystemExit) as refused:
            main(argv)
        assert refused.value.code == 2 and "--db" in capsys.readouterr().err
