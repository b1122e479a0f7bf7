"""The live server: one filter per connection, freed on close; 20 concurrent connections; bad frames kept apart."""
from __future__ import annotations

import asyncio
import json
import statistics
import time
import urllib.request

import numpy as np
import pytest
import torch

pytest.importorskip("starlette", reason="motorsim live needs starlette (pip install 'motorsim-ppl[live]')")
pytest.importorskip("uvicorn", reason="motorsim live needs uvicorn (pip install 'motorsim-ppl[live]')")
websockets = pytest.importorskip("websockets", reason="the client side of the test needs websockets")

from live_support import pointer_path, running_server  # noqa: E402

import motorsim_ppl as msp  # noqa: E402
from motorsim_ppl.live import Session, reaching_model  # noqa: E402
from motorsim_ppl.models import demonstrators, reaching  # noqa: E402


@pytest.fixture(scope="module")
def model():
    torch.set_num_threads(1)
    return reaching_model(particles=300, seed=0)


def test_session_steps_match_the_online_api_and_decide(model):
    path = pointer_path(model.targets, 1, seed=0)
    session = Session(model)
    replies = [session.step(list(row)) for row in path]
    state = model.smc.init()
    for row in path:
        state = model.smc.step(state, {"z": torch.tensor(row)})
    torch.testing.assert_close(torch.tensor(replies[-1]["goal"], dtype=torch.float64),
                               state.summary["marginal"]["i"].reshape(-1).double())
    decision = replies[-1]["decision"]
    expected = msp.recognize(np.array([r["goal"] for r in replies]))
    assert decision["goal"] == expected.winner == 1 and decision["frame"] == expected.frame


def test_bad_frames_raise_and_leave_the_filter_as_it_was(model):
    session = Session(model)
    session.step([0.0, 0.0])
    before = session.state
    for bad in ([0.0], "x", [0.0, float("inf")], [True, 0.0], None):
        with pytest.raises(msp.ModelError, match="frame 1"):
            session.step(bad)
        assert session.state is before and len(session.history) == 1
    assert session.step([0.01, None])["frame"] == 1          # one coordinate missing: per-dimension


async def _client(port, path, index):
    """One person: config, reset, a reach frame by frame; returns (decision, step_ms, latency_ms, errors)."""
    async with websockets.connect(f"ws://127.0.0.1:{port}/ws") as socket:
        config = json.loads(await socket.recv())
        assert config["type"] == "config" and len(config["targets"]) == 5
        await socket.send(json.dumps({"type": "reset"}))
        assert json.loads(await socket.recv())["type"] == "reset"
        if index % 5 == 0:   # some clients also send garbage: answered with an error, the filter unharmed
            await socket.send("{not json")
            assert json.loads(await socket.recv())["type"] == "error"
        steps, latencies, decision = [], [], None
        for row in path:
            sent = time.perf_counter()
            await socket.send(json.dumps({"type": "frame", "z": row.tolist(), "sent": 0}))
            reply = json.loads(await socket.recv())
            latencies.append(1000 * (time.perf_counter() - sent))
            assert reply["type"] == "posterior", reply
            steps.append(reply["step_ms"])
            decision = reply["decision"]
            await asyncio.sleep(0.04 - min(0.04, time.perf_counter() - sent))   # 25 fps
        return decision, steps, latencies


def test_twenty_concurrent_connections_without_errors_or_leaked_filters(model):
    with running_server(model) as (server, port):
        registry = server.app.state.registry
        paths = [pointer_path(model.targets, k % 5, seed=k) for k in range(20)]

        async def everyone():
            return await asyncio.gather(*[_client(port, paths[k], k) for k in range(20)])

        results = asyncio.run(everyone())
        deadline = time.monotonic() + 5
        while registry.sessions and time.monotonic() < deadline:
            time.sleep(0.02)
        stats = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/stats", timeout=10).read())
    assert stats["sessions"] == 0 and stats["served"] == 20          # every filter freed on close
    assert stats["errors"] == 4                                       # exactly the 4 garbage messages
    correct = sum(decision is not None and decision["goal"] == k % 5 for k, (decision, _, _) in enumerate(results))
    assert correct >= 19
    steps = [s for _, frames, _ in results for s in frames]
    latencies = [x for _, _, frames in results for x in frames]
    print(f"\n20 connections: step median {statistics.median(steps):.2f} ms, "
          f"round trip median {statistics.median(latencies):.2f} ms, p95 {np.percentile(latencies, 95):.2f} ms")
    assert len(steps) == 20 * 30


def test_page_and_config_are_served_on_localhost_only(model):
    with running_server(model) as (server, port):
        page = urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10).read().decode()
        config = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/config", timeout=10).read())
        assert server.config.host == "127.0.0.1"
    assert "<canvas" in page and "live.js" in page
    assert config["labels"] == [f"goal {k}" for k in range(5)] and config["fps"] == 25.0


def test_live_cli_rejects_a_bad_model(capsys):
    from motorsim_ppl.cli import main

    assert main(["live", "--model", "no-such-model", "--port", "0"]) == 2
    assert "not 'reaching', 'intentions'" in capsys.readouterr().err


def test_motorsim_live_serves_the_page(tmp_path):
    import subprocess
    import sys

    from live_support import free_port

    port = free_port()
    process = subprocess.Popen([sys.executable, "-m", "motorsim_ppl.cli", "live", "--port", str(port),
                                "--particles", "100"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline, config = time.monotonic() + 120, None
        while config is None and time.monotonic() < deadline and process.poll() is None:
            try:
                config = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/config", timeout=5).read())
            except OSError:
                time.sleep(0.2)
        expected = msp.compile(reaching.build(demonstrators.layout(5)), particles=100).method   # what compile picks
        assert config is not None and config["particles"] == 100 and config["method"] == expected
    finally:
        process.terminate()
        output = process.communicate(timeout=30)[0]
    assert f"http://127.0.0.1:{port}/" in output


def test_intention_layer_posterior_is_sent_when_the_model_has_one():
    from motorsim_ppl.live import intentions_model

    model = intentions_model(particles=300, seed=0)
    session = Session(model)
    path = pointer_path(model.targets, 0, seed=3, frames=6)
    replies = [session.step(list(row)) for row in path]
    assert model.config()["intentions"] == ["pour", "drink", "stack"]
    for reply in replies:
        assert len(reply["intention"]) == 3 and abs(sum(reply["intention"]) - 1) < 1e-6
        assert len(reply["goal"]) == 5 and abs(sum(reply["goal"]) - 1) < 1e-6


def test_engine_option_reaches_compile():
    from motorsim_ppl.live import load_model

    assert load_model("reaching", particles=200, options={"rao_blackwellize": True}).smc.method == "rao_blackwell"
    assert load_model("reaching", particles=200, options={"proposal": "bootstrap"}).smc.method == "bootstrap"
