"""Switching linear dynamics (issue 14): the 3-mode manoeuvring target (``models/manoeuvring.py``).

    python benchmarks/slds.py            (also a stage of benchmarks/inverse.py)

* static mode: the exact Kalman bank vs an independent numpy Kalman bank (40 frames), max abs difference;
* switching mode (Sticky 0.9), 8 frames: the exact filter by enumerating all 3^8 mode paths (numpy);
  IMM's total-variation error; RB SMC (500 particles, 8 seeds) vs exact in standard errors;
* switching mode, 30 frames: RB SMC (500 particles, 8 seeds) vs a bootstrap reference of 100,000 particles
  (4 seeds, so its own Monte Carlo error is measured too), the largest difference in combined standard errors.
* switching mode, 38 frames, one stream, 500 particles: RB SMC's CPU time per clip on the planned kernels (the
  block's covariance carried per particle) against the per-node engine (``msp.compile_reference``), same run.
  ``python benchmarks/slds.py --speed`` runs this line alone.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import torch

import motorsim_ppl as msp
from motorsim_ppl.models import manoeuvring

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
import linear_oracle  # noqa: E402
import test_slds as model  # noqa: E402


def runs(net, y, particles: int, seeds, **options) -> np.ndarray:
    return np.stack([msp.compile(net, particles=particles, seed=s, **options).run({"y": y}).marginal("m")
                     .double().numpy() for s in seeds])


def speed(repeats: int = 7) -> dict:
    """Median CPU time (``time.process_time``) per 38-frame clip, Rao-Blackwellised, planned vs per-node."""
    y = model.observations(38, seed=3)
    switching = manoeuvring.build(stay=model.STAY, **model.PARAMS)
    medians = {}
    for backend, build in ((None, msp.compile), ("generic", msp.compile_reference)):
        smc = build(switching, particles=500, seed=0)
        smc.run({"y": y})
        times = []
        for _ in range(repeats):
            started = time.process_time()
            smc.run({"y": y})
            times.append(time.process_time() - started)
        medians[backend] = 1e3 * float(np.median(times))
    key = "RB SMC 500 particles x 38 frames, one stream: planned / per-node CPU ms per clip"
    out = {key: f"{medians[None]:.1f} / {medians['generic']:.1f} (ratio {medians['generic'] / medians[None]:.2f})"}
    print(f"{key}: {out[key]}", flush=True)
    return out


def benchmark() -> dict:
    out = speed()
    y = model.observations(40, seed=1)
    modes, Q, m0, P0, H, R = model.numpy_model()
    F = np.broadcast_to(modes[:, None], (3, 40, 4, 4)).copy()
    increments = linear_oracle.increments(y.numpy()[None], F, np.zeros((3, 40, 4)), np.stack([Q] * 3),
                                          np.stack([m0] * 3), np.stack([P0] * 3), H, R)
    expected = linear_oracle.posterior(increments, np.log(np.full(3, 1 / 3)), [0, 1, 2])[0]
    exact = msp.exact(manoeuvring.build(**model.PARAMS)).run({"y": y}).marginal("m").numpy()
    out["static bank vs numpy Kalman bank, max abs difference (40 frames)"] = f"{np.abs(exact - expected).max():.1e}"
    y = model.observations(8, seed=3)
    truth, _ = linear_oracle.switching_posterior(y.numpy(), modes, Q, m0, P0, H, R, np.full(3, 1 / 3),
                                                 model.sticky_transition())
    switching = manoeuvring.build(stay=model.STAY, **model.PARAMS)
    imm = msp.exact(switching, approximate=True).run({"y": y}).marginal("m").numpy()
    tv = 0.5 * np.abs(imm - truth).sum(-1)
    out["IMM vs exact enumeration (8 frames), TV max / mean"] = f"{tv.max():.4f} / {tv.mean():.4f}"
    rb = runs(switching, y, 500, range(8))
    z = np.abs(rb.mean(0) - truth) / (rb.std(0, ddof=1) / np.sqrt(8) + 1e-12)
    out["RB SMC 500 x 8 seeds vs exact enumeration, max |error| / standard error"] = f"{z.max():.2f}"
    y = model.observations(30, seed=5)
    started = time.perf_counter()
    reference = runs(switching, y, 100_000, range(100, 104), proposal="bootstrap")
    seconds = time.perf_counter() - started
    rb = runs(switching, y, 500, range(8))
    standard_error = np.sqrt(rb.var(0, ddof=1) / 8 + reference.var(0, ddof=1) / 4) + 1e-12
    z = np.abs(rb.mean(0) - reference.mean(0)) / standard_error
    out["RB SMC 500 x 8 seeds vs bootstrap 100,000 x 4 seeds (30 frames), max |difference| / combined SE"] = \
        f"{z.max():.2f} (mean abs difference {np.abs(rb.mean(0) - reference.mean(0)).mean():.4f}; " \
        f"bootstrap reference {seconds:.1f} s)"
    for key, value in out.items():
        print(f"{key}: {value}", flush=True)
    return out


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--speed", action="store_true", help="only the RB timing, planned vs per-node")
    torch.set_num_threads(1)
    if parser.parse_args().speed:
        speed()
    else:
        benchmark()
