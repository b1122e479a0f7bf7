"""Accuracy per particle and per second: bootstrap vs optimal vs Rao-Blackwellised (issue 4).

On batches of human-like reaches (minimum-jerk, not the model's own process),
every method is run at several particle counts; the mean TV of ``marginal("i")``
to the exact Kalman-bank posterior is averaged over clips and seeds, the slope of
log(error) against log(particles) is fitted (-0.5 is Monte Carlo; a plateau means
bias), and errors are compared at equal wall time by interpolation.

    python benchmarks/accuracy.py [--quick] [--markdown BENCHMARKS.md]
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
from speed_report import update_markdown  # one section writer for every benchmark (this script's folder)

import motorsim_ppl as msp
from motorsim_ppl.experiments.compare import method_options
from motorsim_ppl.models import demonstrators, reaching

METHODS = ("bootstrap", "optimal", "optimal_iid", "rao_blackwell")   # compile options: compare.method_options
LABELS = {"bootstrap": "bootstrap", "optimal": "optimal (SQMC, the default)",
          "optimal_iid": "optimal, i.i.d. (`qmc=False`)", "rao_blackwell": "Rao-Blackwellised"}


def clips(num_targets, num_clips, seed):
    rng = np.random.default_rng(seed)
    targets = demonstrators.layout(num_targets)
    goals = rng.integers(num_targets, size=num_clips)
    z = torch.stack([demonstrators.human_reach(targets, int(g), seed=rng).z for g in goals])
    return targets, {"z": z}


def measure(num_targets, particles, num_clips, seeds):
    targets, observations = clips(num_targets, num_clips, seed=1000 + num_targets)
    net = reaching.build(targets)
    exact = msp.exact(net).run(observations).marginal("i")
    rows = []
    for method in METHODS:
        options = method_options(method)
        for num in particles:
            errors, times = [], []
            for seed in range(seeds):
                smc = msp.compile(net, particles=num, seed=seed, **options)
                start = time.perf_counter()
                result = smc.run(observations)
                times.append((time.perf_counter() - start) / num_clips)
                errors.append(float(0.5 * (result.marginal("i") - exact).abs().sum(-1).mean()))
            rows.append(dict(targets=num_targets, method=method, particles=num, tv=float(np.mean(errors)),
                             tv_sem=float(np.std(errors) / np.sqrt(seeds)), seconds=float(np.median(times))))
    return rows


def slope(rows):
    x = np.log([r["particles"] for r in rows])
    y = np.log([max(r["tv"], 1e-12) for r in rows])
    return float(np.polyfit(x, y, 1)[0])


def at_time(rows, seconds):
    """TV at a given per-clip wall time, interpolated in log-log (nan outside the measured range)."""
    t = np.log([r["seconds"] for r in rows])
    e = np.log([max(r["tv"], 1e-12) for r in rows])
    order = np.argsort(t)
    if not (t[order][0] <= np.log(seconds) <= t[order][-1]):
        return float("nan")
    return float(np.exp(np.interp(np.log(seconds), t[order], e[order])))


def markdown(all_rows, particles):
    lines = ["<!-- accuracy:start -->", "## Accuracy per particle and per second (issue 4)", "",
             "`python benchmarks/accuracy.py` — mean TV of `marginal(\"i\")` to the exact Kalman bank on batches of "
             "human-like reaches (5-target and 2-target layouts), averaged over clips and seeds; single-threaded "
             "torch, seconds per clip.", ""]
    for num_targets in sorted({r["targets"] for r in all_rows}):
        rows = [r for r in all_rows if r["targets"] == num_targets]
        lines += [f"### {num_targets} targets", "",
                  "| method | " + " | ".join(f"P={p}" for p in particles) + " | slope d log TV / d log P |",
                  "|---|" + "---|" * (len(particles) + 1)]
        for method in METHODS:
            mine = [r for r in rows if r["method"] == method]
            cells = [f"{r['tv']:.4f} ({1000 * r['seconds']:.0f} ms)" for r in mine]
            lines.append(f"| {LABELS[method]} | " + " | ".join(cells) + f" | {slope(mine):+.2f} |")
        budget = np.median([r["seconds"] for r in rows if r["method"] == "bootstrap"][-1:])
        lines += ["", f"At equal wall time ({1000 * budget:.0f} ms per clip, bootstrap's largest run): " + ", ".join(
            f"{LABELS[m]} TV {at_time([r for r in rows if r['method'] == m], budget):.4f}" for m in METHODS), ""]
    lines += ["Slopes near -0.5 are Monte Carlo error shrinking as 1/sqrt(P); a slope near 0 with a small error "
              "is a method already at the exact answer (Rao-Blackwellisation with the goal static), not bias. "
              "`proposal=\"optimal\"` runs as sequential quasi-Monte Carlo by default (`inference/qmc.py`: "
              "Hilbert-ordered resampling and the Gaussian draw from one randomised Sobol set per stream, "
              "resampling every step); its slope steeper than -0.5 is the quasi-Monte Carlo gain. The i.i.d. row "
              "is the same proposal with `qmc=False` (independent draws, systematic resampling at ESS < P/2).",
              "<!-- accuracy:end -->"]
    return "\n".join(lines) + "\n"


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="fewer clips, seeds and particle counts")
    parser.add_argument("--markdown", default=None, help="write the section into this markdown file")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    particles = [100, 500, 2000] if args.quick else [100, 250, 500, 1000, 2000, 4000]
    num_clips, seeds = (4, 2) if args.quick else (20, 3)
    rows = measure(5, particles, num_clips, seeds) + measure(2, particles, num_clips, seeds)
    for r in rows:
        print(f"{r['targets']} targets {r['method']:>13} P={r['particles']:>5}: TV {r['tv']:.4f} ± {r['tv_sem']:.4f}"
              f"  {1000 * r['seconds']:.0f} ms/clip")
    text = markdown(rows, particles)
    print(text)
    if args.markdown:
        update_markdown(Path(args.markdown), text, "<!-- accuracy:start -->", "<!-- accuracy:end -->")


if __name__ == "__main__":
    main()
