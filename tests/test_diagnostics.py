"""Filter diagnostics and msp.DegeneracyWarning (inference/diagnostics.py, calibrate.py).

The full 100 + 100 measurement is benchmarks/degeneracy.py (BENCHMARKS.md); here a smaller one with the same
settings: bootstrap at 100 particles on the reaching model, well-specified data simulated from the model, and
misspecified data from another model (targets twice as far, a twice faster controller).
"""
from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl.inference import diagnostics, novelty
from motorsim_ppl.models import demonstrators, reaching

TARGETS = demonstrators.layout(3)


def misspecified(seed, frames=38):
    other = reaching.build(demonstrators.layout(3, radius=0.8), gain=2.0)
    return msp.simulate(other, frames, seed=seed)["z"]


def well_specified(seed, frames=38):
    return msp.simulate(reaching.build(TARGETS), frames, seed=seed)["z"]


def test_diagnostics_fields_and_shapes():
    smc = msp.compile(reaching.build(TARGETS), particles=100, proposal="bootstrap", seed=0)
    z = well_specified(0, frames=20)
    z[5] = float("nan")
    d = smc.run({"z": z}).diagnostics
    assert tuple(d.ess.shape) == (20,) and tuple(d.log_evidence_increments.shape) == (20,)
    assert d.resampled.dtype == torch.bool and not bool(d.injected.any())
    ancestors = d.distinct_ancestors
    assert bool((ancestors[~d.resampled] == 100).all()) and bool((ancestors[d.resampled] < 100).all())
    assert d.degenerate is False and d.flagged_frames == []
    assert "healthy" in repr(d)


def test_batched_diagnostics_flag_each_stream():
    smc = msp.compile(reaching.build(TARGETS), particles=100, proposal="bootstrap", seed=0)
    z = torch.stack([well_specified(1), misspecified(1)])
    with pytest.warns(msp.DegeneracyWarning, match=r"stream 1: ESS below 1.5 of 100 particles"):
        d = smc.run({"z": z}).diagnostics
    assert d.flags.tolist() == [False, True] and d.flagged_frames[0] == [] and len(d.flagged_frames[1]) >= 3


def test_warning_names_frames_and_remedies():
    smc = msp.compile(reaching.build(TARGETS), particles=100, proposal="bootstrap", seed=0)
    with pytest.warns(msp.DegeneracyWarning) as caught:
        smc.run({"z": misspecified(2)})
    text = str(caught[0].message)
    for words in ("at frames", "more particles", "proposal='optimal'", "rao_blackwellize=True", "KLNovelty"):
        assert words in text
    assert issubclass(msp.DegeneracyWarning, UserWarning)


def test_injections_are_recorded():
    targets = demonstrators.layout(2)
    clip = demonstrators.human_reach(targets, 0, frames=40, seed=2, switch_to=1)
    smc = msp.compile(reaching.build(targets), particles=200, proposal="bootstrap", seed=0,
                      novelty=novelty.KLNovelty())
    d = smc.run({"z": clip.z}).diagnostics
    assert int(d.injected.sum()) >= 1


def test_exact_engines_never_degenerate():
    net = reaching.build(TARGETS)
    result = msp.exact(net).run({"z": misspecified(3)})
    assert result.diagnostics.degenerate is False


def test_long_runs_skip_frames_without_evidence():
    mask = torch.tensor([[True, True, False, True, True, True, False]])
    observed = torch.tensor([[True, True, True, True, False, True, True]])
    assert diagnostics.long_runs(mask, observed, 2) == [[0, 1, 3, 5]]
    assert diagnostics.long_runs(mask, observed, 3) == [[]]   # 3, (4 unobserved), 5 is a run of two


def looped_long_runs(mask, observed, run_length):
    """``long_runs`` frame by frame (the definition; it was the implementation until array passes replaced it)."""
    out = []
    for flags, seen in zip(mask.tolist(), observed.tolist()):
        frames, current = [], []
        for t, (flag, present) in enumerate(zip(flags, seen)):
            if not present:
                continue
            if flag:
                current.append(t)
                continue
            if len(current) >= run_length:
                frames += current
            current = []
        if len(current) >= run_length:
            frames += current
        out.append(frames)
    return out


def test_long_runs_by_array_passes_find_the_frames_of_the_loop():
    """Power: counting a run's frames with ``>`` instead of ``>=`` differs on 241 of these 300 cases."""
    generator, differ = torch.Generator().manual_seed(0), 0
    for _ in range(300):
        streams, frames = (int(v) for v in torch.randint(1, 40, (2,), generator=generator))
        mask = torch.rand(streams, frames, generator=generator) < float(torch.rand((), generator=generator))
        present = 0.5 + 0.5 * float(torch.rand((), generator=generator))
        observed = torch.rand(streams, frames, generator=generator) < present
        run_length = int(torch.randint(1, 5, (), generator=generator))
        differ += diagnostics.long_runs(mask, observed, run_length) != looped_long_runs(mask, observed, run_length)
    assert differ == 0


@pytest.mark.stat
def test_degeneracy_warning_rates_small_version_of_the_benchmark():
    """20 + 20 runs (benchmarks/degeneracy.py runs 100 + 100): fires on misspecified data, quiet on the model's own."""
    smc = msp.compile(reaching.build(TARGETS), particles=100, proposal="bootstrap", seed=0)
    automatic, calibrated = [], []
    for seed in range(20):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", msp.DegeneracyWarning)
            result = smc.run({"z": misspecified(seed)})
        automatic.append(any(issubclass(w.category, msp.DegeneracyWarning) for w in caught))
        calibrated.append(msp.diagnose(smc, {"z": misspecified(seed)}, result=result, warn=False).degenerate)
    assert sum(calibrated) >= 19 and sum(automatic) >= 18
    for seed in range(100, 120):   # any DegeneracyWarning here fails the test (filterwarnings = error)
        z = well_specified(seed)
        result = smc.run({"z": z})
        assert not msp.diagnose(smc, {"z": z}, result=result).degenerate


def test_diagnose_flags_evidence_outside_the_predictive_without_weight_collapse():
    """A discrete HMM cannot collapse its weights; data from another HMM show up in the evidence rule."""
    from motorsim_ppl import cpd

    def hmm(emission):
        net = msp.DBN("hmm")
        net.node("h", msp.Discrete(2), init=cpd.Table([0.5, 0.5]),
                 cpd=cpd.Table([[0.95, 0.05], [0.05, 0.95]], given=["h[t-1]"]))
        net.node("o", msp.Discrete(3), cpd=cpd.Table(emission, given=["h"]), observed=True)
        return net

    model = hmm(np.array([[0.9985, 0.001, 0.0005], [0.0005, 0.001, 0.9985]]))
    smc = msp.compile(model, particles=200, seed=0)
    other = {"o": torch.full((60,), 1)}   # the symbol the model almost never emits, every frame
    own = {"o": msp.simulate(model, 60, seed=4)["o"]}
    assert not msp.diagnose(smc, own).degenerate
    with pytest.warns(msp.DegeneracyWarning, match="spreads below what the model predicts"):
        assert msp.diagnose(smc, other).degenerate
