"""Re-take the README's dashboard screenshots from a real live session.

    .venv/bin/python docs/dashboard_screenshots.py [--out docs/] [--policy expert]

Starts ``handover run`` on a free port (its default policy unless ``--policy`` names one, its
study store in a temporary folder), opens the dashboard in Debian's headless Chromium and saves the page the first
time the handover state reads ``approaching`` (``dashboard_approach.png``) and ``grasping``
(``dashboard_grasp.png``) just before the shot and still does, or for the grasp has moved on
to ``retreating`` (the object still in the gripper), just after it: a shot in software WebGL
takes longer than a grasp lasts on a loaded machine. A grasp shot is kept only once that
attempt goes on to ``retreating``: a grasp that reopens (back to ``approaching``) may have
reopened during the shot. Trials run one after another, so a state missed is caught in a
later trial.
"""

from __future__ import annotations

import argparse
import re
import signal
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from app.bench_browsers import headless_chromium, open_dashboard  # noqa: E402
from app.bench_pipeline import free_loopback_port  # noqa: E402

#: state seen before the shot -> (file, states accepted just after it, state the attempt must
#: then reach before it starts over, or None)
SHOTS = {"approaching": ("dashboard_approach.png", {"approaching"}, None),
         "grasping": ("dashboard_grasp.png", {"grasping", "retreating"}, "retreating")}
STARTING_OVER = {"approaching", "waiting"}
CONFIRM_TIMEOUT_S = 30.0
STATE = re.compile(r"State\s+(\w+)")
WINDOW = "1280,900"
ZOOM_IN_PX = 400  # mouse-wheel pixels over the scene: the default view leaves the robot small


def wait_for_page(url: str, session: subprocess.Popen, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if session.poll() is not None:
            raise RuntimeError(f"handover run exited with {session.returncode} before serving {url}")
        try:
            with urllib.request.urlopen(url, timeout=2):
                return
        except OSError:
            time.sleep(1.0)
    raise RuntimeError(f"no dashboard at {url} within {timeout_s:.0f} s")


def dismiss_notifications(driver) -> None:
    """Close viser's toasts (the software-WebGL warning): they would cover the scene."""
    from selenium.webdriver.common.by import By

    for button in driver.find_elements(By.CSS_SELECTOR, ".mantine-Notification-root button"):
        button.click()


def handover_state(driver) -> str | None:
    found = STATE.search(driver.execute_script("return document.body.innerText"))
    return found.group(1) if found else None


def goes_on_to(driver, state: str, timeout_s: float) -> bool:
    """Whether the handover reaches ``state`` before it starts an attempt over."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        now = handover_state(driver)
        if now == state:
            return True
        if now in STARTING_OVER:
            return False
        time.sleep(0.05)
    return False


def zoom_in(driver) -> None:
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.actions.wheel_input import ScrollOrigin
    from selenium.webdriver.common.by import By

    canvas = driver.find_element(By.TAG_NAME, "canvas")
    ActionChains(driver).scroll_from_origin(ScrollOrigin.from_element(canvas), 0, -ZOOM_IN_PX).perform()


def take(out: Path, timeout_s: float, policy: str | None = None) -> list[Path]:
    port = free_loopback_port()
    url = f"http://127.0.0.1:{port}"
    with tempfile.TemporaryDirectory() as tmp:
        argv = [sys.executable, "-m", "app.cli", "run", "--port", str(port), "--db", str(Path(tmp) / "study.db")]
        session = subprocess.Popen(argv + (["--policy", policy] if policy else []), cwd=ROOT, stdout=subprocess.DEVNULL)
        try:
            wait_for_page(url, session, timeout_s)
            with headless_chromium(WINDOW) as driver:
                open_dashboard(driver, url)
                zoom_in(driver)
                written, deadline = [], time.monotonic() + timeout_s
                while len(written) < len(SHOTS) and time.monotonic() < deadline:
                    state = handover_state(driver)
                    name, still, confirm = SHOTS.get(state, (None, (), None))
                    if name is None or out / name in written:
                        time.sleep(0.05)
                        continue
                    path, draft = out / name, out / f".draft_{name}"
                    dismiss_notifications(driver)
                    driver.save_screenshot(str(draft))
                    if handover_state(driver) in still and (  # else it moved on mid-shot: try again
                            confirm is None or goes_on_to(driver, confirm, CONFIRM_TIMEOUT_S)):
                        draft.replace(path)
                        written.append(path)
                        print(f"{state}: {path}", flush=True)
                    draft.unlink(missing_ok=True)
                if len(written) < len(SHOTS):
                    raise RuntimeError(f"saw only {[p.name for p in written]} within {timeout_s:.0f} s")
                return written
        finally:
            session.send_signal(signal.SIGINT)  # handover run stops every node on Ctrl-C
            session.wait(timeout=60)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "docs", help="folder for the PNGs")
    parser.add_argument("--timeout-s", type=float, default=300.0, help="give up after this long")
    parser.add_argument("--policy", default=None, help="policy of the session (default: handover run's)")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    take(args.out, args.timeout_s, args.policy)


if __name__ == "__main__":
    main()
