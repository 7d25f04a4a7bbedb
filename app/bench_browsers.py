"""Does watching slow the loop? ``handover bench pipeline --browsers N`` (issue 6: with two
browsers connected, the end-to-end latency p99 may rise by at most 10%).

Each round runs :func:`app.bench_stages.bench_pipeline_stages` twice on fresh pipelines:
once as it is, once with a dashboard node process (started as ``handover run`` starts it)
subscribed to the same namespace and N headless Chromium browsers (Debian's chromium and
chromium-driver, driven by selenium) showing its page. Rounds alternate the two conditions
(A/B/A/B), so the drift of a shared machine falls on both, and the figures are medians over
rounds. The browsers render WebGL in software (no GPU here): what they cost this machine's
cores is reported beside the latencies (``watch_cpu_cores``), since it is not the dashboard's
throttle but the CPU they take from the pipeline.
"""

from __future__ import annotations

import contextlib
import shutil
import subprocess
import time
from typing import Iterator

import numpy as np
import psutil

from app.bench_pipeline import free_loopback_port
from app.bench_stages import bench_pipeline_stages
from app.heartbeat import HeartbeatMonitor
from app.live_session import node_argv
from app.realtime import wait_alive
from app.supervisor import SupervisorConfig

#: The issue's bound on p99(with browsers) / p99(without).
P99_RATIO_LIMIT = 1.10
#: The browsers stand for researchers' screens, which in a study run on their own machines:
#: on this one they get the lowest CPU priority, so the bench measures what the dashboard
#: node (itself at nice 10, app/nodes/dashboard_node.py) costs the loop, not what two
#: software-WebGL renderers cost two shared cores. ``--browser-nice 0`` measures that too.
BROWSER_NICE = 19
PAGE_TIMEOUT_S = 90.0  # software WebGL on a loaded 2-core machine takes a while to show a page
LATENCY = "pipeline_capture_to_command_ms"


@contextlib.contextmanager
def headless_chromium(window_size: str = "1400,900", page_timeout_s: float = PAGE_TIMEOUT_S) -> Iterator:
    """A selenium driver of Debian's headless Chromium with the system chromedriver (nothing
    downloaded); WebGL through SwiftShader, as there is no GPU."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    chromium, chromedriver = shutil.which("chromium"), shutil.which("chromedriver")
    if chromium is None or chromedriver is None:
        raise RuntimeError("needs Debian's chromium and chromium-driver packages (apt-get install chromium "
                           "chromium-driver; make test installs them)")
    options = webdriver.ChromeOptions()
    options.binary_location = chromium
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", f"--window-size={window_size}",
                "--use-angle=swiftshader", "--enable-unsafe-swiftshader"):
        options.add_argument(arg)
    driver = webdriver.Chrome(service=Service(chromedriver), options=options)
    driver.set_page_load_timeout(page_timeout_s)
    try:
        yield driver
    finally:
        driver.quit()


def open_dashboard(driver, url: str, timeout_s: float = PAGE_TIMEOUT_S) -> None:
    """Load the dashboard and wait until its scene canvas and panels have arrived over the
    websocket (the page is live, not just loaded)."""
    from selenium.webdriver.common.by import By

    driver.get(url)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if driver.find_elements(By.TAG_NAME, "canvas") and "E-STOP" in driver.find_element(By.TAG_NAME, "body").text:
            return
        time.sleep(0.2)
    raise RuntimeError(f"the dashboard at {url} showed no scene and panels within {timeout_s:.0f} s")


def listening_endpoint(session) -> str:
    """The endpoint the pipeline nodes joined ``session`` on (app/realtime.py picks its port):
    the local end of every link, since each node connected to it."""
    ends = {link.src for link in session.info.links()}
    if len(ends) != 1:
        raise RuntimeError(f"expected the pipeline's links to share one local endpoint, got {sorted(ends)}")
    return ends.pop()


def _cpu_s(processes: list[psutil.Process]) -> float:
    total = 0.0
    for p in processes:
        with contextlib.suppress(psutil.NoSuchProcess):
            t = p.cpu_times()
            total += t.user + t.system
    return total


@contextlib.contextmanager
def watched_by_browsers(session, namespace: str, browsers: int, record: dict,
                        browser_nice: int = BROWSER_NICE) -> Iterator[None]:
    """A dashboard node process on the pipeline's namespace and ``browsers`` Chromium pages on
    it, live before this yields; ``record["watch_cpu_cores"]``: the CPU the dashboard and the
    browsers took while it was held, in cores. The browsers' processes run at CPU priority
    ``browser_nice`` (0: as started)."""
    port = free_loopback_port()
    argv = node_argv("dashboard", listening_endpoint(session), namespace, "--host", "127.0.0.1", "--port", str(port))
    dashboard = subprocess.Popen(argv, stdout=subprocess.DEVNULL)
    monitor = HeartbeatMonitor(session, namespace, timeout_s=SupervisorConfig().stale_after_s)
    try:
        wait_alive(monitor, ["dashboard"], PAGE_TIMEOUT_S)
        with contextlib.ExitStack() as stack:
            drivers = [stack.enter_context(headless_chromium()) for _ in range(browsers)]
            for driver in drivers:
                open_dashboard(driver, f"http://127.0.0.1:{port}")
            time.sleep(2.0)  # the scene's first full push reaches every page before timing
            pages = [p for d in drivers for p in psutil.Process(d.service.process.pid).children(recursive=True)]
            for page in pages:
                page.nice(browser_nice)
            watchers = [psutil.Process(dashboard.pid)] + pages
            cpu0, wall0 = _cpu_s(watchers), time.perf_counter()
            yield
            record["watch_cpu_cores"] = (_cpu_s(watchers) - cpu0) / (time.perf_counter() - wall0)
    finally:
        monitor.close()
        dashboard.terminate()
        try:
            dashboard.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            dashboard.kill()
            dashboard.wait()


def _median_of(runs: list[dict], field: str) -> float:
    return float(np.median([r[LATENCY][field] for r in runs]))


def _condition(runs: list[dict], label: str, **extra) -> dict:
    """Bench JSON entry of one condition: medians over rounds of each round's figures."""
    return {"median": _median_of(runs, "median"), "p95": _median_of(runs, "p95"), "p99": _median_of(runs, "p99"),
            "n": sum(r[LATENCY]["n"] for r in runs), "unit": "ms", "rounds": len(runs), "condition": label,
            "frames_lost": float(np.median([r["pipeline_frames_lost"]["median"] for r in runs])),
            "per_round": [{k: r[LATENCY][k] for k in ("median", "p99", "n")} | {
                "lost": r["pipeline_frames_lost"]["median"]} for r in runs],
            "note": "capture -> command through live perception/policy/safety nodes, frames that got one; "
                    "medians over rounds", **extra}


def bench_pipeline_browsers(frames: int = 1000, fps: float = 30.0, browsers: int = 2, rounds: int = 2,
                            browser_nice: int = BROWSER_NICE) -> dict:
    """Bench JSON entries: ``pipeline_no_dashboard_ms`` and ``pipeline_<N>_browsers_ms`` (capture to
    command, medians over ``rounds`` alternated rounds of ``frames`` frames each) and
    ``pipeline_browsers_p99_ratio`` (with / without, against :data:`P99_RATIO_LIMIT`)."""
    if browsers < 1 or rounds < 1:
        raise ValueError(f"browsers and rounds must be >= 1, got {browsers} and {rounds}")
    without, with_browsers, cpu = [], [], []
    for i in range(rounds):
        print(f"round {i + 1}/{rounds}: the pipeline alone, then watched by a dashboard and {browsers} browsers",
              flush=True)
        without.append(bench_pipeline_stages(frames=frames, fps=fps))
        record: dict = {}
        with_browsers.append(bench_pipeline_stages(
            frames=frames, fps=fps, watchers=lambda s, ns: watched_by_browsers(s, ns, browsers, record, browser_nice)))
        cpu.append(record["watch_cpu_cores"])
    base, watched = _condition(without, "no dashboard"), _condition(
        with_browsers, f"dashboard node (nice 10) + {browsers} headless Chromium (software WebGL, nice {browser_nice})",
        watch_cpu_cores=float(np.median(cpu)), browser_nice=browser_nice)
    ratio = watched["p99"] / base["p99"]
    pair_ratios = [w[LATENCY]["p99"] / b[LATENCY]["p99"] for b, w in zip(without, with_browsers)]
    return {
        "pipeline_no_dashboard_ms": base,
        f"pipeline_{browsers}_browsers_ms": watched,
        "pipeline_browsers_p99_ratio": {
            "median": ratio, "p95": ratio, "p99": ratio, "n": rounds, "unit": "x", "limit": P99_RATIO_LIMIT,
            "within_limit": bool(ratio <= P99_RATIO_LIMIT), "p50_ratio": watched["median"] / base["median"],
            "per_round": pair_ratios, "note": f"p99 with {browsers} browsers / p99 without (medians over rounds)"},
    }
