"""The dashboard node in a real headless Chromium (Debian's chromium and chromium-driver,
driven by selenium with the system chromedriver: nothing is downloaded).

A test peer on Zenoh plays the rest of the pipeline: it streams synthetic clouds, tracks,
robot states, actions and safety status, and one finished and one running trial's
events; when an e-stop arrives it reports the latch, as the safety node does. The browser
opens the page, finds the scene canvas and the panels, types the participant, clicks
Start and E-stop, and the test sees both control messages arrive on Zenoh.
"""

from __future__ import annotations

import base64
import queue
import shutil
import socket
import threading
import time
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

from app.bench.browsers import headless_chromium
from app.bench.dashboard import SyntheticSession
from app.dashboard.draw import POINT_COLORS
from app.nodes.dashboard_node import DashboardNode, DashboardNodeConfig
from app.runtime.messages import Codec, Decoder, EStop, Header, SafetyStatus, SessionControl, topics
from app.runtime.transport import TransportConfig, open_session
from core.camera import Label

CHROMIUM, CHROMEDRIVER = shutil.which("chromium"), shutil.which("chromedriver")
pytestmark = pytest.mark.skipif(
    CHROMIUM is None or CHROMEDRIVER is None,
    reason="needs Debian's chromium and chromium-driver packages (make test installs them)")

ARTIFACTS = Path(__file__).resolve().parent / "artifacts"
NAMESPACE = "dashboard_browser_test"
TIMEOUT_S = 90.0  # generous: software WebGL on a slow shared machine


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class PipelinePeer:
    """The test's Zenoh peer: publishes the synthetic session, collects control messages."""

    def __init__(self, session):
        self.codec = Codec()
        self.controls: queue.Queue = queue.Queue()
        self.estop_latched = False
        self.published = 0
        self._stop = threading.Event()
        self._pubs = {t: session.declare_publisher(topics.key(NAMESPACE, t))
                      for t in (topics.CAMERA_CLOUD, topics.PERCEPTION_TRACK, topics.ROBOT_STATE, topics.POLICY_ACTION,
                                topics.SAFETY_STATUS, topics.TRIAL_EVENT)}
        self._subs = [session.declare_subscriber(topics.key(NAMESPACE, t), self._collect(Decoder(cls)))
                      for t, cls in ((topics.CONTROL_SESSION, SessionControl), (topics.CONTROL_ESTOP, EStop))]
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _collect(self, decoder):
        def on_sample(sample):
            msg = decoder.decode(sample.payload)
            if msg is not None:
                if isinstance(msg, EStop):
                    self.estop_latched = msg.engaged
                self.controls.put(msg)
        return on_sample

    def _put(self, topic, msg):
        self._pubs[topic].put(self.codec.encode(msg))

    def _run(self):
        synthetic = SyntheticSession()
        finished = synthetic.trial_events("trial-1", "mug", "left", "success", time_to_handover_s=4.5)
        running = synthetic.trial_events("trial-2", "scissors", "right_to_left", "success")[:3]
        seq = 0
        while not self._stop.is_set():
            if seq % 10 == 0:  # resend the trial stream now and then: the page may join late
                for topic, msg in finished + running:
                    self._put(topic, msg)
            for topic, msg in synthetic.frame(seq, 0.1 * (seq % 40)):
                if topic == topics.SAFETY_STATUS and self.estop_latched:  # what the safety node reports
                    msg = SafetyStatus(header=Header(source="safety", seq=seq, capture_time_s=time.time()),
                                       protective_stop=True, estop_latched=True, reasons=("estop",))
                self._put(topic, msg)
            seq += 1
            self.published = seq
            self._stop.wait(0.1)

    def wait_for(self, predicate, what: str):
        deadline = time.monotonic() + TIMEOUT_S
        while time.monotonic() < deadline:
            try:
                msg = self.controls.get(timeout=0.5)
            except queue.Empty:
                continue
            if predicate(msg):
                return msg
        raise AssertionError(f"no {what} arrived on Zenoh within {TIMEOUT_S:.0f} s")

    def close(self):
        self._stop.set()
        self._thread.join(timeout=5)
        for s in self._subs:
            s.undeclare()


@pytest.fixture
def dashboard():
    zenoh_port = free_port()
    node_session = open_session(TransportConfig(listen=(f"tcp/127.0.0.1:{zenoh_port}",), namespace=NAMESPACE))
    peer_session = open_session(TransportConfig(connect=(f"tcp/127.0.0.1:{zenoh_port}",), namespace=NAMESPACE))
    node = DashboardNode(node_session, NAMESPACE, DashboardNodeConfig(port=0))
    peer = PipelinePeer(peer_session)
    try:
        yield node, peer
    finally:
        peer.close()
        node.close()
        peer_session.close()
        node_session.close()


@pytest.fixture
def browser():
    with headless_chromium(page_timeout_s=TIMEOUT_S) as driver:
        yield driver


def wait_until(condition, what: str):
    deadline = time.monotonic() + TIMEOUT_S
    while time.monotonic() < deadline:
        if condition():
            return
        time.sleep(0.2)
    raise AssertionError(f"timed out after {TIMEOUT_S:.0f} s waiting for {what}")


@pytest.mark.slow
def test_dashboard_in_headless_chromium(dashboard, browser):
    from selenium.webdriver.common.by import By

    node, peer = dashboard
    wait_until(lambda: node.stats()["received"].get(topics.CAMERA_CLOUD, 0) > 0, "the node to hear the peer")
    browser.get(node.url)

    def page_text() -> str:
        return browser.find_element(By.TAG_NAME, "body").text

    wait_until(lambda: browser.find_elements(By.TAG_NAME, "canvas"), "the scene canvas")
    panels = ("Handover dashboard", "E-STOP", "Session", "Handover", "Grasp score", "Safety", "Latency", "Trials",
              "Questionnaire")
    wait_until(lambda: all(p in page_text() for p in panels), f"the panels {panels}")
    # The trial table and the handover state come from the trial events on Zenoh.
    wait_until(lambda: "scissors" in page_text() and "100% of 1 finished" in page_text(), "the trial table")
    assert "grasping" in page_text() or "retreating" in page_text()

    # The grasp plot draws the actions' score and their gate's threshold (viser's uPlot shows
    # nothing if it ever held no data: app/dashboard_view.OFF_RANGE).
    wait_until(lambda: "the gate closes at 0.80" in page_text(), "the grasp panel's text")
    # The peer resends trial_start every second, and each one clears the plot's series: a capture
    # just after it holds one sample, which uPlot draws as a point for the score and not at all for
    # the threshold (its points are hidden). So look again until a capture holds both lines.
    ARTIFACTS.mkdir(exist_ok=True)
    plot_shot = ARTIFACTS / "dashboard_grasp_plot.png"
    line_rgbs = {"score": (0x1C, 0x7E, 0xD6), "threshold": (0xE0, 0x31, 0x31)}

    def plot_draws_both_lines() -> bool:
        # the canvas's own pixels, not a screenshot of its place on the page (a toast may cover it)
        png = browser.execute_script("return document.querySelector('.uplot canvas').toDataURL('image/png')")
        plot_shot.write_bytes(base64.b64decode(png.split(",", 1)[1]))
        pixels = iio.imread(plot_shot)[..., :3].astype(int)
        return all(np.all(np.abs(pixels - np.array(rgb)) < 40, axis=-1).sum() > 20 for rgb in line_rgbs.values())

    wait_until(plot_draws_both_lines, f"the grasp plot to draw its score and threshold lines ({plot_shot})")

    participant = browser.find_element(
        By.XPATH, "//label[text()='Participant']/ancestor::div[contains(@class, 'mantine-Flex-root')][1]//input")
    participant.send_keys("P07")
    wait_until(lambda: node.view.participant.value == "P07", "the typed participant to reach the server")
    browser.find_element(By.XPATH, "//button[normalize-space(.)='Start']").click()
    start = peer.wait_for(lambda m: isinstance(m, SessionControl) and m.command == "start", "SessionControl start")
    assert start.params["participant"] == "P07" and start.params["object"] == node.view.object.value
    assert start.header.source == "dashboard"

    browser.find_element(By.XPATH, "//button[normalize-space(.)='E-STOP']").click()
    estop = peer.wait_for(lambda m: isinstance(m, EStop), "EStop")
    assert estop.engaged is True
    wait_until(lambda: "LATCHED" in page_text(), "the page to show the e-stop latch reported by safety")

    # The scene shows the camera's object points (their colour is on the canvas).
    ARTIFACTS.mkdir(exist_ok=True)
    shot = ARTIFACTS / "dashboard_chromium.png"
    time.sleep(1.0)  # a few more frames for the points to settle
    browser.save_screenshot(str(shot))
    image = iio.imread(shot)[..., :3].astype(int)
    object_rgb = np.array(POINT_COLORS[Label.OBJECT])
    near_object_colour = np.all(np.abs(image - object_rgb) < 40, axis=-1).sum()
    assert near_object_colour > 20, f"no object-coloured points on the canvas ({shot})"
    stats = node.stats()
    assert stats["controls_sent"] == {"start": 1, "estop": 1} and stats["render_errors"] == 0
