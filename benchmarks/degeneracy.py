"""How often msp.DegeneracyWarning fires: misspecified vs well-specified data (issue 17).

    python benchmarks/degeneracy.py [--runs 100] [--markdown BENCHMARKS.md]

Setting (the issue's acceptance): the paper's reaching model with 3 targets
(``demonstrators.layout(3)``), the bootstrap filter at 100 particles, 38 frames.

* **misspecified**: data simulated from *another model* -- the same declaration with
  its targets twice as far (radius 0.8 m) and a twice faster controller (gain 2), so
  the hand moves faster than the filter's inverse models allow;
* **well-specified**: data simulated from the filter's own model;
* for context, human-like minimum-jerk reaches (``demonstrators.human_reach``), which
  neither model generated, and the optimal / Rao-Blackwellised filters on the
  well-specified data.

Two figures per row: the share of runs where ``CompiledSMC.run`` warned (weight
collapse: ESS below 1.5 on 3 consecutive observed frames; where ESS fell below 1.5 on
2 frames without that, also the evidence rule), and where ``msp.diagnose`` warned
(both rules on every run: 3 frames whose log-evidence increment lies more than 12
robust spreads below the increments of 32 replicate sequences simulated from the
model). Each run has its own data seed; the filter seed is fixed.
"""
from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import torch

import motorsim_ppl as msp
from motorsim_ppl.models import demonstrators, reaching

ROOT = Path(__file__).resolve().parent.parent
BEGIN, END = "<!-- degeneracy:begin -->", "<!-- degeneracy:end -->"
FRAMES = 38


def rates(smc, make_data, runs: int) -> tuple[float, float]:
    """Share of runs flagged by the automatic warning and by ``msp.diagnose``."""
    automatic = diagnosed = 0
    for run in range(runs):
        observations = {"z": make_data(run)}
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", msp.DegeneracyWarning)
            result = smc.run(observations)
            automatic += any(issubclass(w.category, msp.DegeneracyWarning) for w in caught)
            diagnosed += msp.diagnose(smc, observations, result=result, warn=False).degenerate
    return automatic / runs, diagnosed / runs


def measure(runs: int) -> list[dict]:
    torch.set_num_threads(1)
    targets = demonstrators.layout(3)
    model = reaching.build(targets)
    other = reaching.build(demonstrators.layout(3, radius=0.8), gain=2.0)
    data = {
        "misspecified (targets x2 farther, gain 2)": lambda k: msp.simulate(other, FRAMES, seed=10_000 + k)["z"],
        "well-specified (the model's own data)": lambda k: msp.simulate(model, FRAMES, seed=20_000 + k)["z"],
        "human-like minimum-jerk reaches": lambda k: demonstrators.human_reach(targets, k % 3, frames=FRAMES,
                                                                               seed=30_000 + k).z,
    }
    rows = []
    for method in ("bootstrap", "optimal", "rao_blackwell"):
        options = {"rao_blackwellize": True} if method == "rao_blackwell" else {"proposal": method,
                                                                                   "rao_blackwellize": False}
        smc = msp.compile(model, particles=100, seed=0, **options)
        for name, make in data.items():
            if method != "bootstrap" and name.startswith("misspecified"):
                continue
            started = time.perf_counter()
            automatic, diagnosed = rates(smc, make, runs)
            rows.append({"method": method, "data": name, "runs": runs, "automatic": automatic,
                         "diagnose": diagnosed, "seconds": time.perf_counter() - started})
            print(f"{method:<14} {name:<44} run() warned {automatic:6.1%}  diagnose warned {diagnosed:6.1%}",
                  flush=True)
    return rows


def markdown(rows: list[dict]) -> str:
    lines = [BEGIN, "## Degeneracy warnings: misspecified vs well-specified data (`benchmarks/degeneracy.py`, "
             "issue 17)", "",
             "Reaching model, 3 targets, 100 particles, 38 frames, one data seed per run. `run()` = the warning "
             "every `CompiledSMC.run` issues (ESS < 1.5 on 3 consecutive observed frames; runs with ESS < 1.5 on "
             "2 frames are also checked by the evidence rule); `diagnose` = `msp.diagnose` (both rules on every "
             "run: 3 frames with increments > 12 robust spreads below 32 replicate sequences simulated from the "
             "model). Acceptance: >= 95% on misspecified, <= 2% on well-specified data (bootstrap).", "",
             "| filter | data | runs | `run()` warned | `diagnose` warned |", "|---|---|---|---|---|"]
    for row in rows:
        lines.append(f"| {row['method']} | {row['data']} | {row['runs']} | {row['automatic']:.0%} | "
                     f"{row['diagnose']:.0%} |")
    lines += ["", "The test suite runs with `filterwarnings = error`, so every default test is a well-specified "
              "run in which a false alarm would fail: the tests that expect the warning (a lying proposal, "
              "feints without novelty detection, hostile fuzz data) say so with `pytest.warns`.", END]
    return "\n".join(lines)


def update(path: Path, section: str) -> None:
    text = path.read_text()
    if BEGIN in text:
        text = text[:text.index(BEGIN)] + section + text[text.index(END) + len(END):]
    else:
        text = text.rstrip("\n") + "\n\n" + section + "\n"
    path.write_text(text)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=100)
    parser.add_argument("--markdown", default=None, help="update this Markdown file's degeneracy section")
    args = parser.parse_args(argv)
    rows = measure(args.runs)
    section = markdown(rows)
    print(section)
    if args.markdown:
        update(Path(args.markdown), section)
    return 0


if __name__ == "__main__":
    sys.exit(main())
