"""Feints and novelty detection with the human-like inverse models (issue 14; benchmarks/inverse.py)."""
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl.models import demonstrators, inverse, reaching

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import inverse as bench  # noqa: E402  (benchmarks/inverse.py: the switch-aware observer, the decision rule)


def _scores(name, detector, clips, targets):
    probe = type(detector)(threshold=float("inf"), actions=detector.actions)
    smc = msp.compile(reaching.build(targets, inverse=name), particles=500, seed=7, novelty=probe)
    trace = smc.run({"z": torch.stack([c.z for c in clips])}).extras["novelty_score"][:, 1:]
    return trace[torch.isfinite(trace)].numpy()


@pytest.mark.slow
def test_second_order_detector_keeps_its_false_alarm_budget_where_the_paper_default_does_not():
    """On reaches without a change (seed 31, not a calibration seed), with injection off: the detector calibrated
    for second_order fires on at most 5% of frames (chosen at 3.1%); the paper's KL default, calibrated on the
    potential field, fires on about 11% (the cause of its repeated late injections)."""
    targets, clips = demonstrators.clip_set(5, 20, False, 31, 55)
    chosen = inverse.novelty_detector("second_order")
    rate = float((_scores("second_order", chosen, clips, targets) > chosen.threshold).mean())
    paper = msp.inference.KLNovelty()
    paper_rate = float((_scores("second_order", paper, clips, targets) > paper.calibrated["rao_blackwell"]).mean())
    frames = 20 * 54
    tolerance = 3 * np.sqrt(0.05 * 0.95 / frames)          # binomial error of a 5% rate over these frames
    assert rate <= 0.05 + tolerance, rate
    assert paper_rate > 0.05 + tolerance, paper_rate


def test_novelty_detector_names_the_model_and_refuses_others():
    assert isinstance(inverse.novelty_detector("potential"), msp.inference.KLNovelty)
    assert inverse.novelty_detector("minimum_jerk").actions == ("i", "duration", "onset", "phase")
    assert inverse.novelty_detector(inverse.SecondOrder()).threshold == inverse.NOVELTY["second_order"][1]
    with pytest.raises(msp.ModelError, match="inverse must be one of"):
        inverse.novelty_detector("spline")


@pytest.mark.slow
def test_second_order_feints_recover_within_five_points_of_the_switch_aware_observer():
    """100 evaluation feints (seed 0), 4 SMC seeds: recovery with the calibrated detector at least the exact
    switch-aware observer's minus 0.05 (measured 0.9625 vs 1.00; 0.964 over 8 seeds, seed-to-seed sd 0.009);
    the paper's KL default misses it (0.9325; 0.933 over 8 seeds, 3.5 seed sds below the bound)."""
    targets, clips = demonstrators.clip_set(5, 100, True, bench.FEINT_SEED, 55)
    z = torch.stack([c.z for c in clips])
    reference = np.mean(bench.last_right(bench.switch_aware_observer(targets, "second_order", 55).run({"z": z})
                                         .marginal("i"), clips))

    def recovery(make):
        rates = []
        for seed in range(4):
            smc = msp.compile(reaching.build(targets, inverse="second_order"), particles=500, seed=seed,
                              novelty=make())
            rates.append(np.mean(bench.last_right(smc.run({"z": z}).marginal("i"), clips)))
        return float(np.mean(rates))

    assert recovery(lambda: inverse.novelty_detector("second_order")) >= reference - 0.05
    assert recovery(msp.inference.KLNovelty) < reference - 0.05


@pytest.mark.slow
@pytest.mark.stat
def test_minimum_jerk_two_reach_sequences_against_its_exact_switch_time_bank():
    """Issue 14's sequence rules with ``inverse="minimum_jerk"`` on 5 fresh demonstrations per intention.

    Measured on 100 clips (seed 11, benchmarks/inverse.py): SMC (500) and the exact bank 1.00 last and 1.00 early.
    At a true rate of 0.95, P(<= 15 of 20) ~ 3e-4 and P(<= 6 of 10) ~ 1e-4: a failure is a regression.
    """
    from motorsim_ppl.experiments import intentions_demo

    report = intentions_demo.evaluate(particles=500, clips_per_intention=5, seed=1, batch=10, exact=True,
                                      inverse="minimum_jerk")
    assert report["method"] == "rao_blackwell"
    for side in ("smc", "exact"):
        assert report[side]["last_correct"] >= 0.8, side
        assert report[side]["early_correct"] >= 0.7, side


@pytest.mark.slow
def test_minimum_jerk_feints_recover_within_five_points_of_the_switch_aware_observer():
    """100 evaluation feints (seed 0): SMC with the KL detector calibrated for minimum jerk recovers at least as
    many as the exact switch-aware observer (17,680 filters a clip) minus 5 (measured 100 vs 100); the paper's KL
    default (0.43, calibrated on the potential field) misses it (89). Fewer clips do not separate the two: on the
    first 40 the default recovers 38, the observer 40."""
    targets, clips = demonstrators.clip_set(5, 100, True, bench.FEINT_SEED, 55)
    z = torch.stack([c.z for c in clips])
    reference = sum(bench.last_right(bench.switch_aware_observer(targets, "minimum_jerk", 55).run({"z": z})
                                     .marginal("i"), clips))

    def recovered(detector):
        smc = msp.compile(reaching.build(targets, inverse="minimum_jerk"), particles=500, seed=0, novelty=detector)
        return sum(bench.last_right(smc.run({"z": z}).marginal("i"), clips))

    assert recovered(inverse.novelty_detector("minimum_jerk")) >= reference - 5
    assert recovered(msp.inference.KLNovelty(actions=("i", "duration", "onset", "phase"))) < reference - 5
