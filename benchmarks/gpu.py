"""Issue 13's method table on a chosen device: every method vs Pyro's SMCFilter, single stream and batched.

    python benchmarks/gpu.py [--device cuda|cpu] [--repeats 5] [--streams 1000] [--out gpu.json]

Single stream (5 targets, 500 particles, 38 frames) and ``--streams`` x 500 particles, each
method compiled with ``device=`` (Pyro's SMCFilter stays on the CPU: it is the baseline of
``benchmarks/run.py``). On a GPU the times are synchronised (``torch.cuda.synchronize``) before
they are read. Exit status 2 when the device is not available (the message says why).
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

import motorsim_ppl as msp
from motorsim_ppl.models import demonstrators, reaching

sys.path.insert(0, str(Path(__file__).resolve().parent))
from run import ACCEPTANCE, FRAMES, PARAMS, clips, contender_options, observations, pyro_fn  # noqa: E402

BATCHED = ("bootstrap", "optimal_iid", "rao_blackwell")


def timed(fn, repeats: int, device: str) -> float:
    """Median wall seconds of ``fn`` after a warm-up, synchronised on CUDA."""
    def call():
        fn()
        if device.startswith("cuda"):
            torch.cuda.synchronize()

    call()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        call()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def table(device: str, repeats: int, streams: int) -> dict:
    targets = demonstrators.layout(5)
    net = reaching.build(targets, **PARAMS)
    single, batch = clips(targets, 1), clips(targets, streams, seed=1)
    rows = {}
    for name in ACCEPTANCE:
        options = contender_options(name)
        try:
            smc = msp.compile(net, particles=500, seed=0, device=device, **options)
        except msp.ModelError as why:   # e.g. a method the device's engine does not run
            rows[name] = {"error": str(why)}
            continue
        obs = observations(single)
        rows[name] = {"method": smc.method, "engine": type(smc.engine).__name__,
                      "seconds": timed(lambda smc=smc, obs=obs: smc.run(obs), repeats, device)}
        if name in BATCHED:
            big = msp.compile(net, particles=500, seed=0, device=device, **options)
            seconds = timed(lambda big=big: big.run(observations(batch)), max(1, repeats // 2), device)
            rows[name]["batched_seconds"] = seconds
            rows[name]["batched_particle_steps_per_s"] = streams * 500 * FRAMES / seconds
    pyro = timed(pyro_fn(targets, single, 500), repeats, "cpu")
    for row in rows.values():
        if "seconds" in row:
            row["speedup_vs_pyro_cpu"] = pyro / row["seconds"]
    return {"device": device, "device_name": torch.cuda.get_device_name() if device.startswith("cuda") else "cpu",
            "streams": streams, "pyro_seconds": pyro, "rows": rows}


def markdown(result: dict) -> str:
    lines = [f"### Methods on {result['device']} ({result['device_name']}), vs Pyro SMCFilter on the CPU", "",
             "| contender | what runs | single stream | vs Pyro | "
             f"{result['streams']} streams x 500: wall | particle-steps/s |", "|---|---|---|---|---|---|"]
    for name, row in result["rows"].items():
        if "error" in row:
            lines.append(f"| {name} | not run: {row['error']} | | | | |")
            continue
        batched = row.get("batched_seconds")
        lines.append(f"| {name} | {row['method']}, {row['engine']} | {1e3 * row['seconds']:.1f} ms | "
                     f"{row['speedup_vs_pyro_cpu']:.1f}x | "
                     + (f"{1e3 * batched:.0f} ms | {row['batched_particle_steps_per_s']:.3g} |" if batched else "| |"))
    return "\n".join(lines + ["", f"Pyro SMCFilter (CPU): {1e3 * result['pyro_seconds']:.1f} ms per clip."])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda", help="torch device for our engines (default: cuda)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--streams", type=int, default=1000, help="streams of the batched run (default: 1000)")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (default: 1)")
    parser.add_argument("--out", type=Path, default=None, help="write the figures as JSON")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    try:
        msp.compile(reaching.build(demonstrators.layout(2)), device=args.device, rao_blackwellize=True)
    except msp.ModelError as why:
        print(f"gpu.py: {why}", file=sys.stderr)
        return 2
    result = table(args.device, args.repeats, args.streams)
    print(markdown(result))
    if args.out:
        args.out.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
