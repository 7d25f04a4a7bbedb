"""Does watching slow the loop? ``handover bench pipeline --browsers N`` (the goal: with
two browsers connected, the end-to-end latency p99 rises by at most 10%).

Each round runs :func:`app.bench.stages.bench_pipeline_stages` four times on fresh
pipelines: as it is; with a dashboard node process (started as ``handover run`` starts it)
subscribed to the same namespace and N websocket clients that take every message it pushes and
render nothing (viewers whose browsers run on other machines, as in a study: what serving them
costs this machine); with the dashboard and N headless Chromium browsers (Debian's chromium
and chromium-driver, driven by selenium) showing its page; and with no dashboard beside N
processes that only spin, started as the browsers are (the lowest priority there is): CPU
taken by something that neither draws nor talks to the pipeline. Rounds cycle the conditions
(A/B/C/D/A/B/C/D), so the drift of a shared machine falls on all, and the figures are medians
over rounds. The browsers render WebGL in software (SwiftShader, no GPU needed): what the watchers
cost the machine's cores is reported beside the latencies (``watch_cpu_cores``), since it is not the
dashboard's throttle but the CPU they take from the pipeline, as the busy loops tell.
"""

from __future__ import annotations

import asyncio
import contextlib
import multiprocessing as mp
import shutil
import subprocess
import time
from typing import Iterator

import numpy as np
import psutil

from app.bench.stages import bench_pipeline_stages
from app.runtime.graph import node_argv
from app.runtime.heartbeat import HeartbeatMonitor
from app.runtime.priority import enter_idle_session, idle_session
from app.runtime.realtime import wait_alive
from app.runtime.supervisor import SupervisorConfig
from app.runtime.transport import free_loopback_port

#: The issue's bound on p99(with browsers) / p99(without).
P99_RATIO_LIMIT = 1.10
#: The browsers stand for researchers' screens, which in a study run on their own machines:
#: on this one they get the lowest CPU priority, so the bench measures what the dashboard
#: node (itself at nice 10, app/nodes/dashboard_node.py) costs the loop, not what two
#: software-WebGL renderers cost the shared cores. "idle": chromedriver and all it starts in a
#: session of their own at nice 19 in Linux's SCHED_IDLE class (app/runtime/priority.py): a nice value
#: on the processes does not hold, since Chromium run as root sets its own threads' nice
#: (compositor and IO threads -8, the rest 0), and under autogroups it only counts within a session.
#: ``--browser-priority normal`` measures the browsers as they start themselves.
BROWSER_PRIORITIES = ("idle", "normal")
PAGE_TIMEOUT_S = 90.0  # software WebGL on a loaded machine with few cores takes a while to show a page
LATENCY = "pipeline_capture_to_command_ms"


@contextlib.contextmanager
def headless_chromium(window_size: str = "1400,900", page_timeout_s: float = PAGE_TIMEOUT_S,
                      priority: str = "normal") -> Iterator:
    """A selenium driver of Debian's headless Chromium with the system chromedriver (nothing
    downloaded); WebGL through SwiftShader, so no GPU is needed. ``priority`` "idle": the
    driver and the browser run in a session of their own at nice 19 in the SCHED_IDLE class
    (see :data:`BROWSER_PRIORITIES`)."""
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
    if priority not in BROWSER_PRIORITIES:
        raise ValueError(f"browser priority must be one of {BROWSER_PRIORITIES}, got {priority!r}")
    popen_kw = {"start_new_session": True, "preexec_fn": idle_session} if priority == "idle" else {}
    driver = webdriver.Chrome(service=Service(chromedriver, popen_kw=popen_kw), options=options)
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
    """The endpoint the pipeline nodes joined ``session`` on (app/runtime/realtime.py picks its port):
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
def dashboard_node(session, namespace: str) -> Iterator[tuple[int, subprocess.Popen]]:
    """A dashboard node process on the pipeline's namespace, alive: yields its port and process."""
    port = free_loopback_port()
    argv = node_argv("dashboard", listening_endpoint(session), namespace, "--host", "127.0.0.1", "--port", str(port))
    # a session of its own, as `handover run`'s supervisor starts it: with autogroups the
    # scheduler shares the CPU between sessions first, so sharing this process's would not be
    # the live session's scheduling
    dashboard = subprocess.Popen(argv, stdout=subprocess.DEVNULL, start_new_session=True)
    monitor = HeartbeatMonitor(session, namespace, timeout_s=SupervisorConfig().stale_after_s)
    try:
        wait_alive(monitor, ["dashboard"], PAGE_TIMEOUT_S)
        yield port, dashboard
    finally:
        monitor.close()
        dashboard.terminate()
        try:
            dashboard.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            dashboard.kill()
            dashboard.wait()


@contextlib.contextmanager
def _timed_cpu(processes: list[psutil.Process], record: dict) -> Iterator[None]:
    """``record["watch_cpu_cores"]``: the CPU ``processes`` took while this was held, in cores."""
    cpu0, wall0 = _cpu_s(processes), time.perf_counter()
    yield
    record["watch_cpu_cores"] = (_cpu_s(processes) - cpu0) / (time.perf_counter() - wall0)


@contextlib.contextmanager
def watched_by_browsers(session, namespace: str, browsers: int, record: dict,
                        browser_priority: str = "idle") -> Iterator[None]:
    """A dashboard node and ``browsers`` Chromium pages on it, live before this yields, the
    browsers at ``browser_priority`` (:data:`BROWSER_PRIORITIES`)."""
    with dashboard_node(session, namespace) as (port, dashboard), contextlib.ExitStack() as stack:
        drivers = [stack.enter_context(headless_chromium(priority=browser_priority)) for _ in range(browsers)]
        for driver in drivers:
            open_dashboard(driver, f"http://127.0.0.1:{port}")
        time.sleep(2.0)  # the scene's first full push reaches every page before timing
        pages = [p for d in drivers for p in psutil.Process(d.service.process.pid).children(recursive=True)]
        with _timed_cpu([psutil.Process(dashboard.pid)] + pages, record):
            yield


async def _drain(url: str, clients: int, connected, stop, received) -> None:
    import viser
    import websockets

    async def one(i: int) -> None:
        async with websockets.connect(url, subprotocols=[f"viser-v{viser.__version__}"], max_size=None) as ws:
            first = await ws.recv()
            received[i] += len(first)
            connected.release()
            while not stop.is_set():
                try:
                    received[i] += len(await asyncio.wait_for(ws.recv(), timeout=0.2))
                except asyncio.TimeoutError:
                    pass

    await asyncio.gather(*(one(i) for i in range(clients)))


def _stream_viewers(url: str, clients: int, connected, stop, received) -> None:
    # they stand in for browsers on other machines, which cost this one nothing: the lowest
    # priority there is, in a session of their own, as the bench's browsers
    enter_idle_session()
    asyncio.run(_drain(url, clients, connected, stop, received))


@contextlib.contextmanager
def watched_by_streams(session, namespace: str, clients: int, record: dict) -> Iterator[None]:
    """A dashboard node and ``clients`` websocket viewers on it (one process; they speak viser's
    protocol, take every message and render nothing), connected before this yields;
    ``record["viewer_kbps"]``: what the dashboard sent each viewer meanwhile."""
    context = mp.get_context("spawn")
    connected, stop = context.Semaphore(0), context.Event()
    received = context.Array("q", clients)
    with dashboard_node(session, namespace) as (port, dashboard):
        viewers = context.Process(target=_stream_viewers, daemon=True,
                                  args=(f"ws://127.0.0.1:{port}", clients, connected, stop, received))
        viewers.start()
        try:
            for _ in range(clients):
                if not connected.acquire(timeout=PAGE_TIMEOUT_S):
                    raise RuntimeError(f"a websocket viewer got nothing from the dashboard within {PAGE_TIMEOUT_S:.0f} s")
            time.sleep(2.0)  # the scene's first full push, as for the browsers
            sent0, wall0 = sum(received), time.perf_counter()
            with _timed_cpu([psutil.Process(dashboard.pid), psutil.Process(viewers.pid)], record):
                yield
            record["viewer_kbps"] = (sum(received) - sent0) * 8e-3 / (time.perf_counter() - wall0) / clients
        finally:
            stop.set()
            viewers.join(timeout=10.0)
            if viewers.is_alive():
                viewers.kill()


def _spin(spinning) -> None:
    enter_idle_session()
    spinning.release()
    while True:
        pass


@contextlib.contextmanager
def busy_loops(count: int, record: dict) -> Iterator[list[int]]:
    """``count`` processes that only spin, each in a session of its own at the lowest priority
    (:func:`app.runtime.priority.idle_session`, as the bench's browsers), running before this yields
    their pids; ``record["watch_cpu_cores"]``: the CPU they took meanwhile."""
    context = mp.get_context("spawn")
    spinning = context.Semaphore(0)
    loops = [context.Process(target=_spin, args=(spinning,), daemon=True) for _ in range(count)]
    for loop in loops:
        loop.start()
    try:
        for _ in loops:
            if not spinning.acquire(timeout=PAGE_TIMEOUT_S):
                raise RuntimeError(f"a busy loop did not start within {PAGE_TIMEOUT_S:.0f} s")
        with _timed_cpu([psutil.Process(loop.pid) for loop in loops], record):
            yield [loop.pid for loop in loops]
    finally:
        for loop in loops:
            loop.kill()
            loop.join()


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


def _ratio(base: dict, watched: dict, without: list[dict], with_watchers: list[dict], rounds: int, what: str) -> dict:
    ratio = watched["p99"] / base["p99"]
    pair_ratios = [w[LATENCY]["p99"] / b[LATENCY]["p99"] for b, w in zip(without, with_watchers)]
    return {"median": ratio, "p95": ratio, "p99": ratio, "n": rounds, "unit": "x", "limit": P99_RATIO_LIMIT,
            "within_limit": bool(ratio <= P99_RATIO_LIMIT), "p50_ratio": watched["median"] / base["median"],
            "per_round": pair_ratios, "note": f"p99 with {what} / p99 without (medians over rounds)"}


def bench_pipeline_browsers(frames: int = 1000, fps: float = 30.0, browsers: int = 2, rounds: int = 2,
                            browser_priority: str = "idle") -> dict:
    """Bench JSON entries: ``pipeline_no_dashboard_ms``, ``pipeline_<N>_stream_viewers_ms``,
    ``pipeline_<N>_browsers_ms`` and ``pipeline_<N>_busy_loops_ms`` (capture to command,
    medians over ``rounds`` rounds of ``frames`` frames each, the conditions in turn) and
    ``pipeline_stream_viewers_p99_ratio``, ``pipeline_browsers_p99_ratio``,
    ``pipeline_busy_loops_p99_ratio`` (with / alone, against :data:`P99_RATIO_LIMIT`)."""
    if browsers < 1 or rounds < 1:
        raise ValueError(f"browsers and rounds must be >= 1, got {browsers} and {rounds}")
    without, streamed, browsed, spun, stream_records, browser_records, spin_records = [], [], [], [], [], [], []
    for i in range(rounds):
        print(f"round {i + 1}/{rounds}: the pipeline alone, then watched by a dashboard and {browsers} "
              f"websocket viewers, then by a dashboard and {browsers} browsers, then beside {browsers} "
              "busy loops", flush=True)
        without.append(bench_pipeline_stages(frames=frames, fps=fps))
        stream_records.append({})
        streamed.append(bench_pipeline_stages(
            frames=frames, fps=fps, watchers=lambda s, ns: watched_by_streams(s, ns, browsers, stream_records[-1])))
        browser_records.append({})
        browsed.append(bench_pipeline_stages(frames=frames, fps=fps, watchers=lambda s, ns: watched_by_browsers(
            s, ns, browsers, browser_records[-1], browser_priority)))
        spin_records.append({})
        spun.append(bench_pipeline_stages(frames=frames, fps=fps,
                                          watchers=lambda s, ns: busy_loops(browsers, spin_records[-1])))
    base = _condition(without, "no dashboard")
    streams = _condition(
        streamed, f"dashboard node (nice 10, own session) + {browsers} websocket viewers that render "
                  "nothing, idle priority (browsers on other machines)",
        watch_cpu_cores=float(np.median([r["watch_cpu_cores"] for r in stream_records])),
        viewer_kbps=float(np.median([r["viewer_kbps"] for r in stream_records])))
    pages = _condition(
        browsed, f"dashboard node (nice 10, own session) + {browsers} headless Chromium (software WebGL, "
                 f"{browser_priority} priority)",
        watch_cpu_cores=float(np.median([r["watch_cpu_cores"] for r in browser_records])),
        browser_priority=browser_priority)
    loops = _condition(spun, f"no dashboard; {browsers} processes that only spin, idle priority (CPU load alone)",
                       watch_cpu_cores=float(np.median([r["watch_cpu_cores"] for r in spin_records])))
    return {
        "pipeline_no_dashboard_ms": base,
        f"pipeline_{browsers}_stream_viewers_ms": streams,
        f"pipeline_{browsers}_browsers_ms": pages,
        "pipeline_stream_viewers_p99_ratio": _ratio(base, streams, without, streamed, rounds,
                                                    f"{browsers} websocket viewers"),
        "pipeline_browsers_p99_ratio": _ratio(base, pages, without, browsed, rounds, f"{browsers} browsers"),
        f"pipeline_{browsers}_busy_loops_ms": loops,
        "pipeline_busy_loops_p99_ratio": _ratio(base, loops, without, spun, rounds, f"{browsers} busy loops"),
    }
