"""Study recorder node: ``trial/event`` in, study store rows out (app/recording/trial_events.py);
also the questionnaire answers the dashboard sends on ``control/session``.

The work is the pure :func:`recorder_step` (one event into the store, no transport) and
:func:`questionnaire_step` (one questionnaire into the store), which tests and lock-step code
call directly; :class:`RecorderNode` runs them on the node runtime (app/runtime/node.py). Every
event is committed as it arrives (WAL, ``synchronous = FULL``), so a killed recorder loses at
most the trial in flight, which the next recorder's start marks ``incomplete``. A bad event
(malformed payload, unknown kind, a trial it never saw start, a field the contract refuses)
is counted by reason and dropped; it never stops the node.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections import Counter
from pathlib import Path

from app.dashboard.controls import answers_from_params
from app.recording.trial_events import (
    TIMELINE_KINDS,
    TrialEventError,
    parse_trial_start,
    result_from_end_detail,
    stamp,
    stored_event,
)
from app.runtime.messages import Decoder, SessionControl, TrialEvent, topics
from app.runtime.node import Event, Node, run_node
from app.runtime.transport import TransportConfig
from app.version import software_version
from study.store import KEY_FIELDS, StudyDataError, StudyStore, validate_answers

_log = logging.getLogger(__name__)

NODE_NAME = "recorder"

@dataclasses.dataclass(frozen=True)
class Recorded:
    """What one event did: ``action`` is ``began``, ``appended``, ``finished``, ``answered``
    (a questionnaire) or ``dropped`` (then ``reason`` is ``unknown_kind``, ``invalid`` (the
    contract or the store refused a field), ``unknown_trial`` (it never began),
    ``not_in_flight`` (it already ended or was marked incomplete) or ``duplicate_start``, and
    ``message`` says why); ``session_id``: the session a trial began in or answers went to;
    ``abandoned``: trials of the session a new start found still in flight, now ``incomplete``."""

    action: str
    trial_id: int | None = None
    session_id: int | None = None
    reason: str = ""
    message: str = ""
    abandoned: tuple[int, ...] = ()


def _dropped(reason: str, message: str) -> Recorded:
    return Recorded("dropped", reason=reason, message=message)


def _begin(store: StudyStore, kind: str, detail: dict, version: str) -> Recorded:
    start = parse_trial_start(detail)
    uid = detail["trial_uid"]
    if store.trial_by_uid(uid) is not None:
        return _dropped("duplicate_start", f"trial_start: trial {uid!r} has already begun")
    participant_id = store.ensure_participant(start["participant"]) if "participant" in start else None
    session = store.session_by_uid(start["session_uid"])
    if session is None:
        session_id = store.start_session(start["policy"], version, checkpoint=start["checkpoint"] or None,
                                         seed=start["seed"], mode=start.get("mode"), participant_id=participant_id,
                                         session_uid=start["session_uid"])
    elif session["policy"] != start["policy"]:
        raise TrialEventError(f"trial_start: session {start['session_uid']!r} runs policy {session['policy']!r}, "
                              f"not {start['policy']!r}")
    else:
        session_id = session["id"]
    # trials of a session run one after another: one still in flight lost its publisher
    abandoned = tuple(store.mark_incomplete(session_id))
    key = {**{f: start[f] for f in KEY_FIELDS}, "seed": start["trial_seed"]}
    trial_id = store.begin_trial(session_id, key, [stored_event(kind, detail)], trial_uid=uid,
                                 participant_id=participant_id)
    return Recorded("began", trial_id, session_id=session_id, abandoned=abandoned)


def recorder_step(store: StudyStore, event: TrialEvent, *, version: str | None = None) -> Recorded:
    """Write one trial event through ``store``: a ``trial_start`` opens the session (by its
    ``session_uid``, with this software ``version``) if new and begins the trial, a timeline
    event is appended, a ``trial_end`` completes the trial with its result. Bad input comes
    back as ``Recorded("dropped", ...)``; only store failures (disk, locks) raise."""
    kind, detail = event.kind, dict(event.detail)
    if kind not in ("trial_start", "trial_end", *TIMELINE_KINDS):
        return _dropped("unknown_kind", f"unknown trial event kind {kind!r}")
    try:
        uid, _ = stamp(detail)
        if kind == "trial_start":
            return _begin(store, kind, detail, version or software_version())
        trial = store.trial_by_uid(uid)
        if trial is None:
            return _dropped("unknown_trial", f"{kind}: no trial {uid!r} has begun")
        if trial["status"] != "in_flight":
            return _dropped("not_in_flight", f"{kind}: trial {uid!r} is {trial['status']}")
        if kind == "trial_end":
            record = {**{f: trial[f] for f in KEY_FIELDS}, **result_from_end_detail(detail)}
            store.finish_trial(trial["id"], record, [stored_event(kind, detail)])
            return Recorded("finished", trial["id"])
        store.append_event(trial["id"], stored_event(kind, detail))
        return Recorded("appended", trial["id"])
    except (TrialEventError, StudyDataError) as e:
        return _dropped("invalid", str(e))


def questionnaire_step(store: StudyStore, control: SessionControl, *, session_id: int | None) -> Recorded:
    """Store the answers of a ``questionnaire`` command (app/dashboard/controls.py) for its
    participant (by code, added if new) and ``session_id`` (None: no session known). Nothing
    is written unless every answer is valid; bad params come back as ``dropped`` (``invalid``)."""
    if control.command != "questionnaire":
        raise ValueError(f"questionnaire_step takes the 'questionnaire' command, got {control.command!r}")
    try:
        participant, scale, answers = answers_from_params(control.params)
        validate_answers(answers, scale)  # before the participant row: all or nothing
        participant_id = store.ensure_participant(participant)
        store.add_answers(participant_id, answers, scale=scale, session_id=session_id)
    except ValueError as e:  # from answers_from_params, and the store's StudyDataError
        return _dropped("invalid", f"questionnaire: {e}")
    return Recorded("answered", session_id=session_id)


class RecorderNode(Node):
    """Records every event of ``handover/<namespace>/trial/event`` into the study store at ``db``,
    and every ``questionnaire`` command on ``control/session`` with the session of the last
    trial this recorder saw begin (None before the first: the participant's answers are kept
    all the same).

    The worker thread owns the store (SQLite connections stay in their thread): it opens the
    store and calls :meth:`StudyStore.recover` before the subscriptions open, and closes it
    after the last event. Both topics go onto one event queue, so answers and trials are
    stored in arrival order. The queue is unbounded and drained on close: messages are few,
    and none may be dropped.
    """

    name = NODE_NAME
    drain_on_close = True
    join_timeout_s = None

    def __init__(self, session, namespace: str, db: str | Path, *, log_interval_s: float = 5.0):
        super().__init__(session, namespace, queue_size=None)
        self.actions: Counter = Counter()
        self.dropped: Counter = Counter()
        self.recovered: list[int] = []
        self._db = str(db)
        self._store: StudyStore | None = None
        self._version: str | None = None  # read once, on the worker, off the constructor's path
        self._session_id: int | None = None  # of the last trial begun: where questionnaire answers go
        self._log_interval_s = log_interval_s
        self._last_log: dict[str, float] = {}
        self._lock = threading.Lock()
        self.trial_events = self.subscribe(topics.TRIAL_EVENT, log_interval_s=log_interval_s)
        # start/next/abort are not the study's record
        self.controls = self.subscribe(topics.CONTROL_SESSION, accept=lambda msg: msg.command == "questionnaire",
                                       log_interval_s=log_interval_s)
        self.start()

    @property
    def decoder(self) -> Decoder:
        return self.trial_events.decoder

    @property
    def control_decoder(self) -> Decoder:
        return self.controls.decoder

    def setup(self) -> None:
        self._store = StudyStore(self._db)
        try:
            self.recovered = self._store.recover()
        except BaseException:
            self._store.close()
            raise
        if self.recovered:
            _log.warning("trials %s were left in flight by a previous recorder: marked incomplete", self.recovered)

    def teardown(self) -> None:
        if self._store is not None:
            self._store.close()

    def step(self, event: Event) -> None:
        if self._version is None:
            self._version = software_version()
        done = self._record(self._store, event.message, self._version, self._session_id)
        if done is not None and done.action == "began":
            self._session_id = done.session_id

    def _record(self, store: StudyStore, msg: TrialEvent | SessionControl, version: str,
                session_id: int | None) -> Recorded | None:
        what = msg.kind if isinstance(msg, TrialEvent) else msg.command
        try:
            if isinstance(msg, TrialEvent):
                done = recorder_step(store, msg, version=version)
            else:
                done = questionnaire_step(store, msg, session_id=session_id)
        except Exception:  # a store failure must not kill the recorder; the message is lost
            with self._lock:
                self.errors += 1
            _log.exception("recording %s failed", what)
            return None
        with self._lock:
            self.actions[done.action] += 1
            if done.action == "dropped":
                self.dropped[done.reason] += 1
        if done.abandoned:
            _log.warning("trials %s never ended: marked incomplete", list(done.abandoned))
        if done.action == "dropped":
            now = time.monotonic()
            if now - self._last_log.get(done.reason, -float("inf")) >= self._log_interval_s:
                self._last_log[done.reason] = now
                _log.warning("dropped %s (%s): %s; %d so far", what, done.reason, done.message,
                             self.dropped[done.reason])
        return done

    def stats(self) -> dict:
        """Counters so far (plain types, picklable)."""
        with self._lock:
            return {"recorded": dict(self.actions), "dropped": dict(self.dropped),
                    "decoder": dict(self.decoder.counters), "control_decoder": dict(self.control_decoder.counters),
                    "errors": self.errors, "recovered": list(self.recovered)}


def run_recorder_node(db: str | Path, transport: TransportConfig = TransportConfig(), **run) -> dict:
    """Blocking entry point of a recorder process (:func:`app.runtime.node.run_node`: liveliness
    token ``node/recorder`` and heartbeat once subscribed; ``run``: ``duration_s``,
    ``stop_event``, ``ready_event``, ...); returns the final :meth:`RecorderNode.stats`."""
    return run_node(NODE_NAME, lambda session, namespace: RecorderNode(session, namespace, db), transport, **run)
