"""Human-like inverse models (issue 14): fitting, early recognition, sequences, feints, switching dynamics.

    python benchmarks/inverse.py [--only fit recognition novelty sequences feints slds] [--clips 150]
                                 [--models potential second_order minimum_jerk]
                                 [--markdown BENCHMARKS.md] [--json inverse.json]

Every figure is measured on the project's human-like demonstrators
(``demonstrators.clip_set`` / ``sequence_reach``: minimum-jerk reaches with
wobble, tremor and 1 cm noise), never on a model's own samples, and the
paper's potential field is re-measured in the same run as the baseline.

* ``fit``: the defaults of ``models/inverse.py``. On 100 *training* reaches
  (seed 2024, disjoint from every evaluation seed) the grid point that maximises
  ``sum_clips log p(z | true goal)`` (the exact Kalman bank's evidence given the
  labelled goal, ``log p(z) + log p(i = goal | z) + log K``). The minimum-jerk
  duration and onset grids are the training clips' duration and onset
  quantiles at 1/8, 3/8, 5/8, 7/8 (the labels a demonstration comes with).
* ``recognition``: 150 evaluation reaches among 5 targets (seed 7): the exact
  posterior's argmax right at 20%, one third and half of the movement; the
  default SMC (500 particles) against exact, mean over frames and clips of the
  total-variation distance.
* ``sequences``: two-reach sequences, four intentions over four targets, two
  sharing their first reach (``experiments/intentions_demo.py``): last decision
  right, and first decision right before the first reach ends (unique first
  reaches), SMC at 500 particles and the exact switch-time bank.
* ``novelty``: the novelty detector of each model, chosen without the evaluation
  clips (``novelty_choice``): candidate thresholds at percentiles of the model's
  own scores on reaches without a change, recovery on training feints (seed 1),
  the best within a 5% false-alarm budget (``inverse.NOVELTY`` holds the choice).
* ``feints``: 100 reaches that change goal mid-reach among 5 targets (seed 0):
  recovery (last decision = the new goal) of Rao-Blackwellised SMC with the
  detector calibrated for the model (and the paper's KL default) against the
  exact switch-aware observer (``SwitchTimeBank`` over every ordered pair of
  goals with a constant switch hazard), with standard errors over the clips.
* ``slds``: a 3-mode manoeuvring target (mode-indexed ``LinearGaussian``
  weights): exact static-mode bank vs a numpy Kalman bank, IMM vs its
  switching truth, RB SMC vs a 100,000-particle bootstrap reference.

Shapes: observations ``(B, T, 2)``, posteriors ``(B, T, K)``.
"""
from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
from speed_report import update_markdown  # one section writer for every benchmark

import motorsim_ppl as msp
from motorsim_ppl.models import demonstrators, inverse, reaching

BEGIN, END = "<!-- benchmarks/inverse.py: begin -->", "<!-- benchmarks/inverse.py: end -->"
TRAINING_SEED, EVALUATION_SEED, FEINT_SEED = 2024, 7, 0
MODELS = ("potential", "second_order", "minimum_jerk")
FRACTIONS = (0.2, 1 / 3, 0.5)
PARTICLES = 500


def exact_engine(net):
    """``msp.exact``, or for the minimum-jerk clock (a deterministic counter ``msp.exact`` may refuse) the
    Kalman bank directly: one filter per (goal, duration, onset), the clock's value fixed by the frame."""
    from motorsim_ppl.compiler.exact import KalmanBank

    try:
        return msp.exact(net)
    except msp.ModelError:
        return KalmanBank(net)


# -- fitting ------------------------------------------------------------------------------------------
def labelled_log_likelihood(net, z, goals) -> float:
    """``sum_b log p(z_b | i = goals_b)`` by the exact bank."""
    result = exact_engine(net).run({"z": z})
    last = result.marginal("i")[:, -1]
    chosen = last[torch.arange(len(goals)), torch.as_tensor(goals)]
    return float((result.log_evidence + torch.log(chosen) + math.log(last.shape[-1])).sum())


def timing_grid(clips, size: int = 4):
    """Duration and onset grids (s): the training clips' quantiles at ``(2n + 1) / (2 size)``."""
    levels = (2 * np.arange(size) + 1) / (2 * size)
    durations = np.quantile([c.info["duration"] for c in clips], levels)
    onsets = np.quantile([c.info["onset"] for c in clips], levels)
    return tuple(np.round(durations, 3).tolist()), tuple(np.round(onsets, 3).tolist())


def fit(count: int = 100) -> dict:
    """Grid maximum-likelihood fits of both human-like inverse models on the training clips."""
    targets, clips = demonstrators.clip_set(5, count, False, TRAINING_SEED)
    z, goals = torch.stack([c.z for c in clips]), [c.final_goal for c in clips]
    rows = {}
    best = max(((labelled_log_likelihood(reaching.build(targets, inverse=inverse.SecondOrder(
        w * w, 2 * zeta * w, sigma)), z, goals), w, zeta, sigma)
        for w, zeta, sigma in itertools.product((2.0, 2.5, 3.0, 4.0, 6.0), (0.6, 0.8, 1.0), (0.03, 0.05, 0.1))))
    rows["second_order"] = {"log_likelihood": best[0], "frequency": best[1], "damping_ratio": best[2],
                            "stiffness": best[1] ** 2, "damping": 2 * best[1] * best[2], "sigma_u": best[3]}
    print("second_order", rows["second_order"], flush=True)
    durations, onsets = timing_grid(clips)
    best = max(((labelled_log_likelihood(reaching.build(targets, inverse=inverse.MinimumJerk(
        durations, onsets, su, sv, sa)), z, goals), su, sv, sa)
        for su, sv, sa in itertools.product((0.01, 0.03, 0.1), (0.001, 0.01, 0.03), (0.01, 0.1, 0.3))))
    rows["minimum_jerk"] = {"log_likelihood": best[0], "durations": durations, "onsets": onsets,
                            "sigma_u": best[1], "sigma_v": best[2], "sigma_a": best[3]}
    print("minimum_jerk", rows["minimum_jerk"], flush=True)
    return rows


# -- recognition ---------------------------------------------------------------------------------------
def right_at(posterior, clips, fraction: float) -> float:
    """Share of clips whose posterior argmax is the goal ``fraction`` into the movement (onset + fraction T)."""
    hits = []
    for b, clip in enumerate(clips):
        frame = min(posterior.shape[1] - 1, round((clip.info["onset"] + fraction * clip.info["duration"])
                                                  * demonstrators.FPS))
        hits.append(int(posterior[b, frame].argmax()) == clip.final_goal)
    return float(np.mean(hits))


def recognition(count: int = 150) -> list:
    targets, clips = demonstrators.clip_set(5, count, False, EVALUATION_SEED)
    z = torch.stack([c.z for c in clips])
    rows = []
    for name in MODELS:
        net = reaching.build(targets, inverse=name)
        started = time.perf_counter()
        exact = exact_engine(net).run({"z": z}).marginal("i")
        exact_seconds = time.perf_counter() - started
        # The default may be the exact bank itself (static goals); the particle filter is asked for by name.
        default_method = msp.compile(net, particles=PARTICLES, seed=0).method
        smc = msp.compile(net, particles=PARTICLES, seed=0, rao_blackwellize=True)
        started = time.perf_counter()
        approximate = smc.run({"z": z}).marginal("i")
        smc_seconds = time.perf_counter() - started
        tv = 0.5 * (approximate.double() - exact.double()).abs().sum(-1).mean(-1)
        rows.append({"inverse": name, "clips": count, **{f"right_at_{f:.2f}": right_at(exact, clips, f)
                                                        for f in FRACTIONS},
                     "default_method": default_method, "smc_method": smc.method, "smc_mean_tv": float(tv.mean()),
                     "smc_max_tv": float(tv.max()),
                     "exact_seconds": exact_seconds, "smc_seconds": smc_seconds})
        print(rows[-1], flush=True)
    return rows


# -- sequences ---------------------------------------------------------------------------------------
def sequences(models=MODELS, clips_per_intention: int = 25) -> list:
    from motorsim_ppl.experiments import intentions_demo

    rows = []
    for name in models:
        report = intentions_demo.evaluate(particles=PARTICLES, clips_per_intention=clips_per_intention, seed=11,
                                          exact=True, batch=25, inverse=name)
        rows.append({"inverse": name, "clips": report["smc"]["clips"], "method": report["method"],
                     "smc_last": report["smc"]["last_correct"], "smc_early": report["smc"]["early_correct"],
                     "exact_last": report["exact"]["last_correct"], "exact_early": report["exact"]["early_correct"],
                     "max_abs_error": report["max_abs_error"], "seconds": report["seconds"],
                     **{f"{side}_{kind}_se": report[side][f"{kind}_correct_stderr"] for side in ("smc", "exact")
                        for kind in ("last", "early")}})
        print(rows[-1], flush=True)
    return rows


# -- feints ------------------------------------------------------------------------------------------
def switch_aware_observer(targets, name: str, frames: int):
    """The exact observer of at most one goal switch (``sweep.ideal_observer``'s, with inverse model ``name``):
    a switch-time bank over sequences ``[a]`` and ``[a, b]``, ``p(switch) = 0.5``, constant hazard (mean 0.6 s)."""
    from motorsim_ppl.experiments.sweep import switch_observer

    return switch_observer(targets, frames, name)


def novelty_for(name: str):
    """The detector calibrated for inverse model ``name`` (``inverse.novelty_detector``; see ``novelty_choice``)."""
    return inverse.novelty_detector(name)


# -- novelty calibration per inverse model -----------------------------------------------------------
CALIBRATION_SEEDS, TRAINING_FEINT_SEED, FALSE_ALARM_BUDGET = (9, 12), 1, 0.05


def novelty_choice(name: str, calibration_clips: int = 50, training_clips: int = 50) -> dict:
    """Choose the detector of inverse model ``name`` without the evaluation clips (seed 0).

    1. Scores with injection off on reaches without a change (2 and 5 targets, seeds 9 and 12, as
       ``docs/novelty.md``), for ``SurpriseNovelty`` and ``KLNovelty``; candidate thresholds at their
       95th, 97th and 99th percentiles (false alarms 5%, 3%, 1% of frames).
    2. Recovery of each candidate on training feints (5 targets, seed 1).
    3. The best recovery among candidates within the 5% false-alarm budget; ties go to fewer false alarms.
    """
    from motorsim_ppl.inference import novelty

    detector = inverse.novelty_detector(name)
    actions = detector.actions
    candidates = []
    for family in ("surprise", "kl"):
        pooled = []
        for seed in CALIBRATION_SEEDS:
            targets, statics = demonstrators.clip_set(seed - 7, calibration_clips, False, seed, 55)
            probe = novelty.DETECTORS[family](threshold=float("inf"), actions=actions)
            smc = msp.compile(reaching.build(targets, inverse=name), particles=PARTICLES, seed=7, novelty=probe)
            trace = smc.run({"z": torch.stack([c.z for c in statics])}).extras["novelty_score"][:, 1:]
            pooled.append(trace[torch.isfinite(trace)])
        pooled = torch.cat(pooled).numpy()
        candidates += [{"detector": family, "quantile": q, "threshold": float(np.quantile(pooled, q)),
                        "false_alarms": 1 - q} for q in (0.95, 0.97, 0.99)]
    targets, feints = demonstrators.clip_set(5, training_clips, True, TRAINING_FEINT_SEED, 55)
    z = torch.stack([c.z for c in feints])
    for row in candidates:
        probe = novelty.DETECTORS[row["detector"]](threshold=row["threshold"], actions=actions)
        smc = msp.compile(reaching.build(targets, inverse=name), particles=PARTICLES, seed=0, novelty=probe)
        row["training_recovery"] = float(np.mean(last_right(smc.run({"z": z}).marginal("i"), feints)))
        print(name, row, flush=True)
    allowed = [r for r in candidates if r["false_alarms"] <= FALSE_ALARM_BUDGET + 1e-9]
    best = max(allowed, key=lambda r: (r["training_recovery"], -r["false_alarms"]))
    return {"inverse": name, "candidates": candidates, "chosen": best}


def last_right(posterior, clips) -> list:
    decisions = msp.recognize(posterior, 0.7, 5)
    return [r.last is not None and r.last.action == c.final_goal for r, c in zip(decisions, clips)]


def recovery_row(recovered, reference) -> dict:
    """Recovery rates with binomial standard errors, and the paired difference with its standard error."""
    recovered, reference = np.asarray(recovered, float), np.asarray(reference, float)
    count, difference = len(recovered), recovered - reference
    return {"clips": count, "smc_recovery": float(recovered.mean()),
            "smc_se": float(recovered.std(ddof=1) / math.sqrt(count)) if count > 1 else math.nan,
            "switch_aware_recovery": float(reference.mean()),
            "switch_aware_se": float(reference.std(ddof=1) / math.sqrt(count)) if count > 1 else math.nan,
            "difference": float(difference.mean()),
            "difference_se": float(difference.std(ddof=1) / math.sqrt(count)) if count > 1 else math.nan}


def feints(count: int = 100, frames: int = 55, models=MODELS) -> list:
    targets, clips = demonstrators.clip_set(5, count, True, FEINT_SEED, frames)
    z = torch.stack([c.z for c in clips])
    rows = []
    for name in models:
        observer = switch_aware_observer(targets, name, frames)
        started = time.perf_counter()
        reference = last_right(observer.run({"z": z}).marginal("i"), clips)
        observer_seconds = time.perf_counter() - started
        detectors = {"calibrated": novelty_for(name)}
        if name != "potential":
            # The paper's default KL detector, calibrated on the potential field: the figure before calibration.
            detectors["paper default KL"] = msp.inference.KLNovelty(actions=novelty_for(name).actions)
        for label, detector in detectors.items():
            smc = msp.compile(reaching.build(targets, inverse=name), particles=PARTICLES, seed=0, novelty=detector)
            result = smc.run({"z": z})
            recovered = last_right(result.marginal("i"), clips)
            threshold = detector.threshold if detector.threshold is not None else \
                type(detector).calibrated.get(smc.method, type(detector).calibrated["bootstrap"])
            rows.append({"inverse": name, "detector": f"{type(detector).__name__}({threshold:g})",
                         "label": label, "smc_method": smc.method, "observer_filters": observer.num_configs,
                         "observer_seconds": observer_seconds, "injections_per_clip": len(result.injections) / count,
                         **recovery_row(recovered, reference)})
            print(rows[-1], flush=True)
    return rows


# -- report ------------------------------------------------------------------------------------------
def markdown(results: dict) -> str:
    text = (f"### Human-like inverse models (`benchmarks/inverse.py`)\n\nLoad average {os.getloadavg()[0]:.1f}, "
            f"{torch.get_num_threads()} torch thread(s). Clips: `demonstrators.clip_set` (minimum-jerk reaches with "
            f"wobble, tremor, 1 cm noise), never the models' own samples; parameters fitted on training seed "
            f"{TRAINING_SEED}, evaluated on other seeds.\n\n")
    if "fit" in results:
        text += "#### Fitted parameters (maximum likelihood on 100 training reaches)\n\n"
        for name, row in results["fit"].items():
            text += f"* `{name}`: " + ", ".join(f"{k} = {v if not isinstance(v, float) else round(v, 4)}"
                                                for k, v in row.items()) + "\n"
        text += "\n"
    if "recognition" in results:
        text += ("#### Early recognition, 5 targets, exact posterior\n\n| inverse | clips | right at 20% | right at "
                 "1/3 | right at 1/2 | compile default (500) | SMC | SMC mean TV to exact | max TV | exact s | "
                 "SMC s |\n"
                 "|---|---|---|---|---|---|---|---|---|---|---|\n")
        for r in results["recognition"]:
            text += (f"| {r['inverse']} | {r['clips']} | {r['right_at_0.20']:.3f} | {r['right_at_0.33']:.3f} | "
                     f"{r['right_at_0.50']:.3f} | {r.get('default_method', '-')} | {r['smc_method']} | "
                     f"{r['smc_mean_tv']:.4f} | "
                     f"{r['smc_max_tv']:.3f} | {r['exact_seconds']:.1f} | {r['smc_seconds']:.1f} |\n")
        text += "\n"
    if "sequences" in results:
        text += ("#### Two-reach sequences (4 intentions, 4 targets)\n\n| inverse | clips | SMC (500) last right | "
                 "SMC early right | exact last right | exact early right | max abs error p(j) |\n"
                 "|---|---|---|---|---|---|---|\n")
        for r in results["sequences"]:
            text += (f"| {r['inverse']} | {r['clips']} | {r['smc_last']:.2f} ± {r['smc_last_se']:.2f} | "
                     f"{r['smc_early']:.2f} ± {r['smc_early_se']:.2f} | "
                     f"{r['exact_last']:.2f} ± {r['exact_last_se']:.2f} | "
                     f"{r['exact_early']:.2f} ± {r['exact_early_se']:.2f} | {r['max_abs_error']:.3f} |\n")
        text += "\n"
    if "novelty" in results:
        text += ("#### Novelty detector per inverse model (calibration seeds 9, 12; training feints seed 1)\n\n"
                 "| inverse | detector | quantile | threshold | false alarms | training recovery |\n"
                 "|---|---|---|---|---|---|\n")
        for choice in results["novelty"]:
            for r in choice["candidates"]:
                mark = "**" if r is choice["chosen"] or r == choice["chosen"] else ""
                text += (f"| {choice['inverse']} | {r['detector']} | {r['quantile']} | {r['threshold']:.3g} | "
                         f"{r['false_alarms']:.0%} | {mark}{r['training_recovery']:.2f}{mark} |\n")
        text += "\n"
    if "feints" in results:
        text += ("#### Feints (goal switch mid-reach), 5 targets, seed 0 (± standard errors over clips)\n\n"
                 "| inverse | detector | clips | SMC (500) recovery | exact switch-aware observer | difference "
                 "(paired) | injections / clip | observer filters | observer s |\n"
                 "|---|---|---|---|---|---|---|---|---|\n")
        for r in results["feints"]:
            text += (f"| {r['inverse']} | {r['label']}: `{r['detector']}` | {r['clips']} | {r['smc_recovery']:.2f} ± "
                     f"{r['smc_se']:.2f} | {r['switch_aware_recovery']:.2f} ± {r['switch_aware_se']:.2f} | "
                     f"{r['difference']:+.2f} ± {r['difference_se']:.2f} | {r['injections_per_clip']:.1f} | "
                     f"{r['observer_filters']} | {r['observer_seconds']:.0f} |\n")
        text += "\n"
    if "slds" in results:
        text += "#### Switching linear dynamics: 3-mode manoeuvring target\n\n"
        text += "".join(f"* {k}: {v}\n" for k, v in results["slds"].items()) + "\n"
    return text


STAGES = {"fit": lambda args: fit(), "recognition": lambda args: recognition(args.clips),
          "novelty": lambda args: [novelty_choice(name) for name in args.models],
          "sequences": lambda args: sequences(args.models), "feints": lambda args: feints(models=args.models),
          "slds": lambda args: __import__("slds").benchmark()}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--only", nargs="+", choices=list(STAGES), default=list(STAGES))
    parser.add_argument("--clips", type=int, default=150)
    parser.add_argument("--models", nargs="+", choices=MODELS, default=list(MODELS),
                        help="inverse models for the novelty and feints stages")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--markdown", type=Path, default=None)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    sys.path.insert(0, str(Path(__file__).parent))
    results = {stage: STAGES[stage](args) for stage in args.only}
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    text = markdown(results)
    print(text)
    if args.markdown:
        update_markdown(args.markdown, f"{BEGIN}\n{text}{END}\n", BEGIN, END)
    return 0


if __name__ == "__main__":
    sys.exit(main())
