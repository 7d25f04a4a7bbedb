"""The control messages the dashboard publishes, as pure builders (and the reader of the
questionnaire one, for the recorder).

- ``control/session``: :class:`SessionControl` with ``command`` one of
  :data:`SESSION_COMMANDS`. ``start`` / ``next`` / ``abort`` carry the session form
  (:func:`session_params`: participant, condition, object, setting; empty fields left out).
  ``questionnaire`` carries the participant's Likert answers (:func:`questionnaire_params`):
  ``participant``, ``scale`` (number of points) and one ``answer.<statement id>`` integer in
  1..scale per answered statement; :func:`answers_from_params` reads them back.
- ``control/estop``: :class:`EStop`, ``engaged=True`` from the E-stop button,
  ``engaged=False`` from Reset.
"""

from __future__ import annotations

import numbers
from collections.abc import Mapping

from app.runtime.messages import EStop, Header, SessionControl

SESSION_COMMANDS = ("start", "next", "abort", "questionnaire")
SESSION_FIELDS = ("participant", "condition", "object", "setting")
ANSWER_PREFIX = "answer."


def session_params(**fields: str) -> dict[str, str]:
    """The session form as SessionControl params; fields must be :data:`SESSION_FIELDS`."""
    unknown = sorted(set(fields) - set(SESSION_FIELDS))
    if unknown:
        raise ValueError(f"unknown session fields {unknown}; expected some of {list(SESSION_FIELDS)}")
    return {k: v.strip() for k, v in fields.items() if v.strip()}


def questionnaire_params(participant: str, scale: int, answers: Mapping[str, int]) -> dict[str, str | int]:
    """SessionControl params of a filled-in questionnaire (unanswered statements left out)."""
    if not participant.strip():
        raise ValueError("questionnaire answers need the participant code")
    if not answers:
        raise ValueError("no statement answered")
    for statement, value in answers.items():
        if isinstance(value, bool) or not isinstance(value, numbers.Integral) or not 1 <= value <= scale:
            raise ValueError(f"statement {statement!r}: answer must be an integer in 1..{scale}, got {value!r}")
    return {"participant": participant.strip(), "scale": int(scale),
            **{f"{ANSWER_PREFIX}{s}": int(v) for s, v in answers.items()}}


def answers_from_params(params: Mapping) -> tuple[str, int, dict[str, int]]:
    """(participant, scale, {statement id: value}) of a ``questionnaire`` command's params."""
    participant, scale = params.get("participant"), params.get("scale")
    if not isinstance(participant, str) or not participant:
        raise ValueError(f"questionnaire params: 'participant' must be a non-empty string, got {participant!r}")
    if isinstance(scale, bool) or not isinstance(scale, int) or scale < 2:
        raise ValueError(f"questionnaire params: 'scale' must be an integer >= 2, got {scale!r}")
    answers = {k[len(ANSWER_PREFIX):]: v for k, v in params.items() if k.startswith(ANSWER_PREFIX)}
    return participant, scale, answers


def session_message(command: str, params: Mapping, *, source: str, seq: int, now_s: float) -> SessionControl:
    if command not in SESSION_COMMANDS:
        raise ValueError(f"session command {command!r} is not one of {list(SESSION_COMMANDS)}")
    return SessionControl(header=Header(source=source, seq=seq, capture_time_s=now_s), command=command,
                          params=dict(params))


def estop_message(engaged: bool, reason: str, *, source: str, seq: int, now_s: float) -> EStop:
    return EStop(header=Header(source=source, seq=seq, capture_time_s=now_s), engaged=engaged, reason=reason)
