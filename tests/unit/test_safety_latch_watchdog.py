import math

import pytest

from safety.estop import RESET_COMMAND, EStopLatch
from safety.watchdog import InputSpec, Watchdog, WatchdogConfig


def test_latch_only_resets_explicitly():
    e = EStopLatch()
    assert not e.is_engaged
    e.engage("button", t=1.0)
    e.engage("second")
    assert e.is_engaged and e.reason == "button" and e.engaged_at == 1.0 and e.engage_count == 2
    for wrong in ("", "reset", None, "ESTOP_RESET"):
        assert not e.reset(wrong)
        assert e.is_engaged
    assert e.reset(RESET_COMMAND)
    assert not e.is_engaged and e.reason is None
    assert not e.reset(RESET_COMMAND)  # nothing to reset
    e.engage("again")
    assert e.reason == "again"


def test_latch_with_a_state_file_outlives_its_process(tmp_path):
    state = tmp_path / "latch.json"
    first = EStopLatch(state_file=state)
    assert not first.is_engaged and not state.exists()  # nothing stored until something happens
    first.engage("dashboard", t=5.0)
    restarted = EStopLatch(state_file=state)  # the node after a crash, on the same file
    assert restarted.is_engaged and restarted.reason == "dashboard" and restarted.engaged_at == 5.0
    assert not restarted.reset("reset") and EStopLatch(state_file=state).is_engaged
    assert restarted.reset(RESET_COMMAND)
    assert not EStopLatch(state_file=state).is_engaged
    assert not list(tmp_path.glob(".*tmp"))  # written atomically


def feed_all(w, t):
    for name in ("perception", "command", "heartbeat"):
        w.feed(name, t)


def test_not_ok_until_everything_was_fed_and_waiting_for_it_is_no_stop():
    w = Watchdog()
    s = w.check(0.0)
    assert s.state == "halt" and set(s.reasons) == {"perception_missing", "command_missing", "heartbeat_missing"}
    w.feed("perception", 0.0)
    w.feed("command", 0.0)
    assert w.check(0.05).reasons == ("heartbeat_missing",)
    feed_all(w, 0.0)
    assert w.check(0.05).ok
    strict = Watchdog(WatchdogConfig(inputs={"perception": InputSpec(0.15, "protective_stop", on_missing="protective_stop")}))
    assert strict.check(0.0).state == "protective_stop"


def test_command_stale_halts_and_resumes():
    w = Watchdog()
    feed_all(w, 0.0)
    w.feed("perception", 0.1); w.feed("heartbeat", 0.1)
    s = w.check(0.12)  # command 0.12 s old > 0.10
    assert s.state == "halt" and s.reasons == ("command_stale",)
    w.feed("command", 0.12)
    assert w.check(0.13).ok


def test_perception_stale_is_a_protective_stop_and_resumes_when_fresh():
    w = Watchdog()
    feed_all(w, 0.0)
    w.feed("command", 0.16); w.feed("heartbeat", 0.16)
    assert w.check(0.15).ok  # exactly at the deadline is still fresh
    s = w.check(0.16)
    assert s.state == "protective_stop" and s.reasons == ("perception_stale",)
    w.feed("perception", 0.16)
    assert w.check(0.17).ok


def test_worst_action_wins_and_lost_liveliness():
    w = Watchdog()
    feed_all(w, 0.0)
    s = w.check(1.0)
    assert s.state == "protective_stop" and set(s.reasons) == {
        "perception_stale", "command_stale", "heartbeat_stale"}
    feed_all(w, 1.0)
    w.lose("heartbeat")
    s = w.check(1.01)
    assert s.state == "protective_stop" and s.reasons == ("heartbeat_lost",)
    w.feed("heartbeat", 1.02)
    assert w.check(1.03).ok


def test_bad_times_and_config():
    w = Watchdog()
    feed_all(w, 10.0)
    assert not w.feed("command", math.nan)
    w.feed("command", 5.0)  # time never goes back
    assert w.check(10.05).ok
    assert w.check(9.0).reasons[0].endswith("clock_skew")  # inputs from 1 s in the future
    assert not w.check(math.nan).ok
    with pytest.raises(KeyError):
        w.feed("nope", 1.0)
    w2 = Watchdog(WatchdogConfig(inputs={"heartbeat": InputSpec(1.0, "halt")}))
    w2.feed("heartbeat", 0.0)
    assert w2.check(0.9).ok and w2.check(1.1).state == "halt"
    with pytest.raises(ValueError):
        InputSpec(0.0)
    with pytest.raises(ValueError):
        InputSpec(1.0, "panic")
