"""The dashboard's session form offers the session's own objects and settings."""

from __future__ import annotations

import viser

from app.dashboard.view import DashboardView, ViewConfig
from core.suite import HOUSEHOLD_OBJECTS, SETTINGS


class _Controls:
    def __init__(self):
        self.sent = []

    def estop(self, engaged: bool, reason: str) -> None:
        self.sent.append(("estop", engaged))

    def session(self, command: str, params: dict) -> None:
        self.sent.append((command, params))


def test_the_session_form_offers_the_sessions_objects_and_settings():
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        paper = DashboardView(server, _Controls())
        assert (tuple(paper.object.options), tuple(paper.setting.options)) == (HOUSEHOLD_OBJECTS, SETTINGS)
        controls = _Controls()
        variety = DashboardView(server, controls, ViewConfig(objects=("proc-cup-3", "mug"), settings=("gen-wander-4",)))
        assert tuple(variety.object.options) == ("proc-cup-3", "mug")
        assert tuple(variety.setting.options) == ("gen-wander-4",)
        variety.object.value = "mug"
        form = variety.session_form()
        assert (form["object"], form["setting"]) == ("mug", "gen-wander-4")
    finally:
        server.stop()
