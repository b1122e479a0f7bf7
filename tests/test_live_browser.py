"""The live page in a real headless browser: scripted human-like mouse reaches are recognised before they end.

Playwright for Python drives Debian's chromium (``apt-get install chromium``; Playwright's own browser
download is never used). Where either is absent the test is skipped with the reason, except under
``make test-browser`` (``MOTORSIM_REQUIRE_BROWSER=1``), where that is a failure. Writes a screenshot and the
timings to ``browser-artifacts/`` (or ``$MOTORSIM_ARTIFACTS``).
"""
from __future__ import annotations

import json
import os
import shutil
import statistics
import time
from pathlib import Path

import numpy as np
import pytest

CHROMIUM = os.environ.get("MOTORSIM_CHROMIUM") or shutil.which("chromium") or "/usr/bin/chromium"
LAUNCH_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
               "--disable-background-networking", "--disable-component-update", "--disable-sync"]
ARTIFACTS = Path(os.environ.get("MOTORSIM_ARTIFACTS", Path(__file__).resolve().parent.parent / "browser-artifacts"))


def _unavailable(reason):
    if os.environ.get("MOTORSIM_REQUIRE_BROWSER") == "1":
        pytest.fail(f"make test-browser: {reason}")
    pytest.skip(reason)


def _browser_parts():
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        _unavailable("Playwright for Python is not installed (pip install 'motorsim-ppl[browser]'; never "
                     "`playwright install`): the live-page browser test needs it")
    if not Path(CHROMIUM).is_file():
        _unavailable(f"no chromium at {CHROMIUM} (apt-get install -y chromium): the live-page browser test needs it")
    pytest.importorskip("uvicorn", reason="motorsim live needs uvicorn (pip install 'motorsim-ppl[live]')")
    return sync_playwright


def _reach(page, path_px, start_px, far_px, frame_seconds=0.04):
    """Rest on the start disc, then follow ``path_px`` in real time; returns the page clock at the path's end."""
    page.mouse.move(*far_px)
    page.mouse.move(*start_px, steps=5)
    time.sleep(0.12)                                  # a few frames at rest, as a person starts
    duration = frame_seconds * (len(path_px) - 1)
    begin = time.perf_counter()
    while True:
        elapsed = time.perf_counter() - begin
        position = min(elapsed / frame_seconds, len(path_px) - 1)
        low = int(position)
        high = min(low + 1, len(path_px) - 1)
        point = path_px[low] + (position - low) * (path_px[high] - path_px[low])
        page.mouse.move(float(point[0]), float(point[1]))
        if elapsed >= duration:
            return page.evaluate("performance.now()")
        time.sleep(0.006)


@pytest.mark.browser
@pytest.mark.parametrize("engine, options", [("auto", {}), ("smc", {"rao_blackwellize": True})],
                         ids=["default_engine", "rao_blackwell_smc"])
def test_scripted_human_reaches_are_recognised_before_the_path_ends(engine, options):
    sync_playwright = _browser_parts()
    from live_support import pointer_path, running_server

    from motorsim_ppl.live import reaching_model

    model = reaching_model(particles=500, seed=0, options=options)
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    outcomes = []
    with running_server(model) as (server, port), sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=CHROMIUM, args=LAUNCH_ARGS, headless=True)
        page = browser.new_page(viewport={"width": 1320, "height": 760})
        page.goto(f"http://127.0.0.1:{port}/")
        page.wait_for_selector("body[data-ready='1']", timeout=30_000)
        to_px = "([x, y]) => window.live.worldToPx(x, y)"
        start_px = page.evaluate(to_px, list(model.start))
        far_px = page.evaluate(to_px, [0.0, -0.15])
        for goal in range(5):
            path = pointer_path(model.targets, goal, seed=100 + goal)
            path_px = np.array([page.evaluate(to_px, [float(x), float(y)]) for x, y in path])
            latencies_before = page.evaluate("window.live.latencies.length")
            end = _reach(page, path_px, start_px, far_px)
            live = page.evaluate("({decision: window.live.decision, decisionAt: window.live.decisionAt, "
                                 "frames: window.live.frame, replies: window.live.replies, "
                                 "latencies: window.live.latencies, stepMs: window.live.stepMs, "
                                 "errors: window.live.errors, shown: document.getElementById('decision').dataset})")
            assert live["errors"] == []
            assert live["decision"] is not None, f"goal {goal}: no decision before the path ended"
            assert live["decision"]["goal"] == goal and live["shown"]["goal"] == str(goal)
            assert live["decisionAt"] < end, f"goal {goal}: decided only after the path ended"
            latencies = live["latencies"][latencies_before:]
            outcomes.append({"goal": goal, "decision_frame": live["decision"]["frame"],
                             "decided_before_end_ms": end - live["decisionAt"], "frames_sent": live["frames"],
                             "latency_median_ms": statistics.median(latencies),
                             "latency_p95_ms": float(np.percentile(latencies, 95))})
            if goal == 4:
                time.sleep(0.3)
                page.screenshot(path=str(ARTIFACTS / f"live-browser-{engine}.png"))
        page.evaluate("window.live.state = 'paused'")     # stop sending; let the last replies arrive
        time.sleep(0.5)
        replies, sent_total = page.evaluate("[window.live.replies, window.live.sentTotal]")
        step_ms = page.evaluate("window.live.stepMs")
        browser.close()
        stats = server.app.state.registry.stats()
    timing = {"targets": outcomes, "server_step_ms_median": statistics.median(step_ms),
              "server_step_ms_p95": float(np.percentile(step_ms, 95)), "replies": replies, "sent": sent_total,
              "method": model.smc.method, "particles": model.particles, "server_stats": stats}
    (ARTIFACTS / f"live-timing-{engine}.json").write_text(json.dumps(timing, indent=1))
    print("\n" + json.dumps(timing, indent=1))
    assert sent_total == replies and stats["errors"] == 0        # every frame answered, none refused
