"""SQMC for the bootstrap and Rao-Blackwellised filters against their i.i.d. versions (issue 13).

``compile(qmc=True)`` with ``proposal="bootstrap"`` or ``rao_blackwellize=True`` draws the kernels' uniforms and
normals from one randomised Sobol set per stream and frame, whose first coordinate picks the Hilbert-ordered
ancestors (``inference/qmc.py``). Mean TV of ``marginal("i")`` to an exact answer at several particle counts,
averaged over clips and seeds, and the slope of log(TV) against log(P) (-0.5 is i.i.d. Monte Carlo):

* bootstrap: 20 human-like five-target reaches (static goal; ``benchmarks/accuracy.py``'s clips), exact by the
  Kalman bank;
* Rao-Blackwellised: 8 two-target feints of 12 frames under a switching goal (``reaching.build(stay=0.9)``),
  exact by enumerating the 4,096 goal sequences (``tests/test_imm.enumerated_switching_filter``). With a static
  goal the Rao-Blackwellised filter is already near exact and rarely resamples (docs/sqmc.md).

CPU time per clip (``time.process_time``), one torch thread.

    python benchmarks/sqmc_methods.py [--quick] [--markdown BENCHMARKS.md]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

import motorsim_ppl as msp
from motorsim_ppl.models import demonstrators, reaching

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from accuracy import at_time, clips  # noqa: E402
from speed_report import update_markdown  # noqa: E402  (one section writer for every benchmark)
from test_imm import enumerated_switching_filter  # noqa: E402

VARIANTS = {"bootstrap": {"proposal": "bootstrap"}, "rao_blackwell": {"rao_blackwellize": True}}
LABELS = {"bootstrap": "bootstrap", "rao_blackwell": "Rao-Blackwellised"}


def bootstrap_case(num_clips: int):
    targets, observed = clips(5, num_clips, seed=1005)
    net = reaching.build(targets)
    return net, observed, msp.exact(net).run(observed).marginal("i").double()


def switching_case(num_clips: int):
    targets = demonstrators.layout(2)
    reaches = [demonstrators.human_reach(targets, k % 2, frames=12, seed=k, switch_to=(k + 1) % 2, switch_at=0.3,
                                         duration=0.5) for k in range(num_clips)]
    exact = torch.tensor(np.stack([enumerated_switching_filter(c.z.double().numpy(), targets, 0.9)[0]
                                   for c in reaches]))
    return reaching.build(targets, stay=0.9), {"z": torch.stack([c.z for c in reaches])}, exact


def measure(method: str, case, particles, seeds: int) -> list[dict]:
    net, observed, exact = case
    streams = exact.shape[0]
    rows = []
    for sqmc in (True, False):
        for num in particles:
            errors, seconds = [], []
            for seed in range(seeds):
                smc = msp.compile(net, particles=num, seed=seed, qmc=sqmc, **VARIANTS[method])
                start = time.process_time()
                result = smc.run(observed)
                seconds.append((time.process_time() - start) / streams)
                errors.append(float((0.5 * (result.marginal("i").double() - exact).abs().sum(-1)).mean()))
            rows.append(dict(method=method, sqmc=sqmc, particles=num, tv=float(np.mean(errors)),
                             seconds=float(np.median(seconds))))
            print(f"{method:>13} {'SQMC' if sqmc else 'i.i.d.':>6} P={num:>5}: TV {rows[-1]['tv']:.5f}  "
                  f"{1000 * rows[-1]['seconds']:.1f} ms/clip", flush=True)
    return rows


def slope(rows) -> float:
    return float(np.polyfit(np.log([r["particles"] for r in rows]), np.log([max(r["tv"], 1e-12) for r in rows]),
                            1)[0])


def markdown(rows, particles, setup: str) -> str:
    lines = ["<!-- sqmc-methods:start -->", "## SQMC for the bootstrap and Rao-Blackwellised filters (issue 13)", "",
             "`python benchmarks/sqmc_methods.py` — mean TV of `marginal(\"i\")` to an exact answer, " + setup +
             "; `qmc=True` against the i.i.d. filter (systematic resampling at ESS < P/2), CPU ms per clip.", "",
             "| method | " + " | ".join(f"P={p}" for p in particles) + " | slope d log TV / d log P |",
             "|---|" + "---|" * (len(particles) + 1)]
    for method in VARIANTS:
        for sqmc in (True, False):
            mine = [r for r in rows if r["method"] == method and r["sqmc"] == sqmc]
            cells = [f"{r['tv']:.5f} ({1000 * r['seconds']:.1f} ms)" for r in mine]
            label = f"{LABELS[method]}, {'SQMC (`qmc=True`)' if sqmc else 'i.i.d.'}"
            lines.append(f"| {label} | " + " | ".join(cells) + f" | {slope(mine):+.2f} |")
    lines.append("")
    for method in VARIANTS:   # the i.i.d. filter's largest run's CPU time, and SQMC's TV interpolated there
        iid = [r for r in rows if r["method"] == method and not r["sqmc"]]
        budget = iid[-1]["seconds"]
        sqmc = at_time([r for r in rows if r["method"] == method and r["sqmc"]], budget)
        lines.append(f"At equal CPU time ({1000 * budget:.1f} ms per clip, the i.i.d. filter at "
                     f"P={iid[-1]['particles']}): {LABELS[method]} SQMC TV {sqmc:.5f}, i.i.d. {iid[-1]['tv']:.5f}.")
    lines += ["", "Bootstrap rows: 5-target human-like reaches with a static goal, exact by the Kalman bank. "
              "Rao-Blackwellised rows: 2-target feints under a switching goal (`stay=0.9`, 12 frames), exact by "
              "enumerating every goal sequence; with a static goal that filter is near exact and SQMC's every-step "
              "resampling only adds noise (docs/sqmc.md). A slope steeper than the i.i.d. row's is the "
              "quasi-Monte Carlo gain.", "<!-- sqmc-methods:end -->"]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="fewer clips, seeds and particle counts")
    parser.add_argument("--markdown", default=None, help="write the section into this markdown file")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    particles = [100, 400, 1600] if args.quick else [100, 250, 500, 1000, 2000, 4000]
    reaches, feints, seeds = (5, 4, 2) if args.quick else (20, 8, 3)
    rows = measure("bootstrap", bootstrap_case(reaches), particles, seeds)
    rows += measure("rao_blackwell", switching_case(feints), particles, seeds)
    setup = f"{reaches} reaches / {feints} feints x {seeds} seeds"
    text = markdown(rows, particles, setup)
    print(text)
    if args.markdown:
        update_markdown(Path(args.markdown), text, "<!-- sqmc-methods:start -->", "<!-- sqmc-methods:end -->")
    return 0


if __name__ == "__main__":
    sys.exit(main())
