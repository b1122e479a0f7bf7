"""The live page's server (issue 16): step time per frame and websocket round trip, against the 40 ms frame.

    python benchmarks/live.py [--connections 1 20] [--frames 30] [--markdown BENCHMARKS.md]

Baseline, measured in the same run: the bare online ``smc.step`` on a human-like
reach (what the server must at least spend). Then ``live.Session.step`` (the
step plus the decision rule and the reply) for each engine the page can run,
and the websocket round trip through the real server (uvicorn on 127.0.0.1)
with 1 and 20 concurrent connections sending at 25 fps: once with the server
in this process (sharing the clients' GIL) and once as a ``motorsim live``
process of its own, as it runs for browsers. Ratios: to the
baseline, and to the 40 ms frame budget (below 1: the page keeps up).
Single-threaded torch.
"""
from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from live_support import pointer_path, running_server  # noqa: E402

from motorsim_ppl.live import Session, reaching_model  # noqa: E402

BEGIN, END = "<!-- benchmarks/live.py: begin -->", "<!-- benchmarks/live.py: end -->"
BUDGET_MS = 40.0
ENGINES = {"default (compile's choice)": ("auto", {}),
           "Rao-Blackwellised SMC, 500": ("smc", {"rao_blackwellize": True}),
           "bootstrap SMC, 500": ("bootstrap", {"proposal": "bootstrap"})}


def model_for(options):
    import motorsim_ppl as msp
    from motorsim_ppl.models import reaching

    model = reaching_model(particles=500)
    model.smc = msp.compile(reaching.build(model.targets), particles=500, seed=0, **options)
    return model


def bare_steps(model, paths) -> list:
    times = []
    for path in paths:
        state = model.smc.init()
        for row in path:
            begin = time.perf_counter()
            state = model.smc.step(state, {"z": torch.tensor(row)})
            times.append(1000 * (time.perf_counter() - begin))
    return times


def session_steps(model, paths) -> list:
    times = []
    for path in paths:
        session = Session(model)
        for row in path:
            begin = time.perf_counter()
            session.step(list(map(float, row)))
            times.append(1000 * (time.perf_counter() - begin))
    return times


async def _client(port, path):
    import websockets

    round_trips = []
    async with websockets.connect(f"ws://127.0.0.1:{port}/ws") as socket:
        await socket.recv()
        for row in path:
            begin = time.perf_counter()
            await socket.send(json.dumps({"type": "frame", "z": row.tolist()}))
            await socket.recv()
            round_trips.append(1000 * (time.perf_counter() - begin))
            await asyncio.sleep(max(0.0, BUDGET_MS / 1000 - (time.perf_counter() - begin)))
    return round_trips


async def _everyone(port, paths, connections):
    return await asyncio.gather(*[_client(port, paths[k % len(paths)]) for k in range(connections)])


def round_trips(model, paths, connections: int) -> list:
    """Server in this process (it shares the GIL with the clients): an upper bound on the latency."""
    with running_server(model) as (_, port):
        return [x for client in asyncio.run(_everyone(port, paths, connections)) for x in client]


def round_trips_subprocess(engine: str, paths, connections: int) -> list:
    """The deployed case: ``motorsim live`` in its own process, the clients here (as browsers would be)."""
    import subprocess
    import urllib.request

    from live_support import free_port

    port = free_port()
    server = subprocess.Popen([sys.executable, "-m", "motorsim_ppl.cli", "live", "--port", str(port), "--engine",
                               engine], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                urllib.request.urlopen(f"http://127.0.0.1:{port}/config", timeout=2)
                break
            except OSError:
                if time.monotonic() > deadline or server.poll() is not None:
                    raise RuntimeError("motorsim live did not start") from None
                time.sleep(0.2)
        return [x for client in asyncio.run(_everyone(port, paths, connections)) for x in client]
    finally:
        server.terminate()
        server.wait(30)


def summary(times) -> tuple:
    return statistics.median(times), float(np.percentile(times, 95))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--connections", type=int, nargs="+", default=[1, 20])
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--markdown", type=Path, default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    paths = [pointer_path(reaching_model(particles=10).targets, k % 5, seed=k, frames=args.frames) for k in range(5)]
    rows = []
    for name, (engine, options) in ENGINES.items():
        model = model_for(options)
        base = summary(bare_steps(model, paths))
        step = summary(session_steps(model, paths))
        rows.append((f"{name} [{model.smc.method}]", "bare `smc.step` (baseline)", *base, 1.0))
        rows.append((f"{name} [{model.smc.method}]", "`Session.step`", *step, step[0] / base[0]))
        for count in args.connections:
            trip = summary(round_trips(model, paths, count))
            rows.append((f"{name} [{model.smc.method}]", f"round trip, {count} connection(s), server in-process",
                         *trip, trip[0] / base[0]))
            trip = summary(round_trips_subprocess(engine, paths, count))
            rows.append((f"{name} [{model.smc.method}]", f"round trip, {count} connection(s), `motorsim live` "
                         f"process", *trip, trip[0] / base[0]))
    lines = [BEGIN, "## Live page server (`benchmarks/live.py`, issue 16)", "",
             __doc__.split("\n\n", 2)[2].strip().replace("\n", " "), "",
             "| engine | measured | median ms | p95 ms | median / baseline | median / 40 ms frame |",
             "|---|---|---|---|---|---|"]
    lines += [f"| {e} | {what} | {m:.2f} | {p:.2f} | {r:.2f} | {m / BUDGET_MS:.3f} |" for e, what, m, p, r in rows]
    lines += ["", f"Machine: {os.cpu_count()} CPUs, torch {torch.__version__}, load average "
              f"{os.getloadavg()[0]:.1f}; {len(paths)} reaches x {args.frames} frames.", END]
    text = "\n".join(lines)
    print(text)
    if args.markdown is not None:
        current = args.markdown.read_text() if args.markdown.exists() else ""
        if BEGIN in current and END in current:
            current = current[:current.index(BEGIN)] + text + current[current.index(END) + len(END):]
        else:
            current = current.rstrip() + "\n\n" + text + "\n"
        args.markdown.write_text(current)
    return 0


if __name__ == "__main__":
    sys.exit(main())
