"""Re-take the README's dashboard screenshots from a recorded live session.

    .venv/bin/python docs/dashboard_screenshots.py [--out docs/] [--policy expert] [--speed 0.1]

Two steps. First a live session: ``handover run`` (its default policy unless ``--policy``
names one, its study store and an MCAP recording in a temporary folder) runs trials in real
time until its study store holds a successful handover. Then that recording is replayed
(``handover replay --speed``, slowed) into a dashboard node, opened in Debian's headless
Chromium, which saves the page the first time the handover state reads ``approaching``
(``dashboard_approach.png``) and, in the trial that succeeded, ``retreating``
(``dashboard_grasp.png``: the person has let go, the object is in the gripper), the replay paused
(SIGSTOP) during each shot, which is kept if the state still reads so after it. Slowed and
paused, because a shot in software WebGL takes longer than the live grasp lasts, so a shot of
the live session itself misses the grasp.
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

from app.bench.browsers import headless_chromium, open_dashboard  # noqa: E402
from app.runtime.transport import free_loopback_port
from study.store import StudyStore  # noqa: E402

#: state seen before the shot -> (file, states accepted just after it, only in the trial that
#: succeeded): the grasp is shot once the person has let go (``retreating``, the object in the
#: gripper); ``grasping`` is over before a poll of the page in software WebGL comes round
SHOTS = {"approaching": ("dashboard_approach.png", {"approaching"}, False),
         "retreating": ("dashboard_grasp.png", {"retreating", "done"}, True)}
STATE = re.compile(r"State\s+(\w+)")
TRIAL = re.compile(r"Trial\s+(\S+) / (\S+) / r(\d+)")
WINDOW = "1280,900"
ZOOM_IN_PX = 400  # mouse-wheel pixels over the scene: the default view leaves the robot small


def wait_for_page(url: str, server: subprocess.Popen, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if server.poll() is not None:
            raise RuntimeError(f"the dashboard node exited with {server.returncode} before serving {url}")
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


def page_text(driver) -> str:
    return driver.execute_script("return document.body.innerText")


def handover_state(text: str) -> str | None:
    found = STATE.search(text)
    return found.group(1) if found else None


def shown_trial(text: str) -> tuple[str, str, int] | None:
    found = TRIAL.search(text)
    return (found.group(1), found.group(2), int(found.group(3))) if found else None


def zoom_in(driver) -> None:
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.actions.wheel_input import ScrollOrigin
    from selenium.webdriver.common.by import By

    canvas = driver.find_element(By.TAG_NAME, "canvas")
    ActionChains(driver).scroll_from_origin(ScrollOrigin.from_element(canvas), 0, -ZOOM_IN_PX).perform()


def _stop(process: subprocess.Popen) -> None:
    if process.poll() is None:
        process.send_signal(signal.SIGINT)  # handover's commands stop their nodes on Ctrl-C
        process.wait(timeout=60)


def first_success(db: Path) -> tuple[str, str, int] | None:
    """(object, setting, repeat) of the first successful trial in the study store, if any."""
    if not db.exists():
        return None
    with StudyStore(db) as store:
        return next(((t["object"], t["setting"], t["repeat"]) for t in store.trials() if t["outcome"] == "success"),
                    None)


def record(folder: Path, timeout_s: float, policy: str | None) -> tuple[Path, tuple[str, str, int]]:
    """A live session's MCAP recording up to its first successful handover, and that trial."""
    db, mcap = folder / "study.db", folder / "session.mcap"
    argv = [sys.executable, "-m", "app.cli.main", "run", "--port", str(free_loopback_port()), "--db", str(db),
            "--mcap", str(mcap)] + (["--policy", policy] if policy else [])
    session = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + timeout_s
        while (success := first_success(db)) is None:
            if session.poll() is not None:
                raise RuntimeError(f"handover run exited with {session.returncode} before a successful handover")
            if time.monotonic() > deadline:
                raise RuntimeError(f"no successful handover within {timeout_s:.0f} s")
            time.sleep(1.0)
        print(f"recorded {mcap} up to the first successful handover, {success}", flush=True)
    finally:
        _stop(session)
    return mcap, success


def shoot(driver, out: Path, replay: subprocess.Popen, success: tuple[str, str, int]) -> list[Path]:
    written = []
    while len(written) < len(SHOTS) and replay.poll() is None:
        text = page_text(driver)
        state = handover_state(text)
        name, still, successful_only = SHOTS.get(state, (None, (), False))
        if name is None or out / name in written or (successful_only and shown_trial(text) != success):
            time.sleep(0.05)
            continue
        path, draft = out / name, out / f".draft_{name}"
        replay.send_signal(signal.SIGSTOP)  # the scene holds still while software WebGL shoots it
        try:
            dismiss_notifications(driver)
            driver.save_screenshot(str(draft))
            after = handover_state(page_text(driver))
        finally:
            replay.send_signal(signal.SIGCONT)
        if after in still:  # else the dashboard moved on before the pause: try again
            draft.replace(path)
            written.append(path)
            print(f"{state}: {path}", flush=True)
        draft.unlink(missing_ok=True)
    return written


def take(out: Path, timeout_s: float, policy: str | None = None, speed: float = 0.1) -> list[Path]:
    with tempfile.TemporaryDirectory() as tmp:
        mcap, success = record(Path(tmp), timeout_s, policy)
        port, endpoint = free_loopback_port(), f"tcp/127.0.0.1:{free_loopback_port()}"
        url = f"http://127.0.0.1:{port}"
        dashboard = subprocess.Popen([sys.executable, "-m", "app.cli.main", "node", "dashboard", "--port", str(port),
                                      "--listen", endpoint], cwd=ROOT, stdout=subprocess.DEVNULL)
        try:
            wait_for_page(url, dashboard, timeout_s)
            with headless_chromium(WINDOW) as driver:
                open_dashboard(driver, url)
                zoom_in(driver)
                replay = subprocess.Popen([sys.executable, "-m", "app.cli.main", "replay", str(mcap), "--speed", str(speed),
                                           "--connect", endpoint, "--wait-for", "dashboard"], cwd=ROOT,
                                          stdout=subprocess.DEVNULL)
                try:
                    written = shoot(driver, out, replay, success)
                finally:
                    _stop(replay)
                if len(written) < len(SHOTS):
                    raise RuntimeError(f"saw only {[p.name for p in written]} in the replay of {mcap}")
                return written
        finally:
            _stop(dashboard)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "docs", help="folder for the PNGs")
    parser.add_argument("--timeout-s", type=float, default=600.0,
                        help="give up the live session after this long without a successful handover")
    parser.add_argument("--speed", type=float, default=0.1, help="replay rate of the recording")
    parser.add_argument("--policy", default=None, help="policy of the session (default: handover run's)")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    take(args.out, args.timeout_s, args.policy, args.speed)


if __name__ == "__main__":
    main()
