"""An observed node of the Gaussian block that reads a lagged latent (issue 13): ``obs_t`` given ``pos_t, pos_{t-1}``.

A velocity-like sensor with no slice-0 CPD leaves slice 0's block without an observation; the planned kernels
concatenated its (empty) list of observed values and crashed (``fused_block.observed_block_values``). The block
itself already writes the observation as ``A_o x_prev + b_o + e`` with ``pos_{t-1}`` among ``x_prev``'s rows, so
``S = A_o P A_o^T + Q_oo`` carries the cross terms between ``pos_t`` and ``pos_{t-1}`` (Rao-Blackwellised) and the
particle's drawn ``pos_{t-1}`` enters the mean (optimal proposal). Checked: Rao-Blackwellised in float64, the
planned filter is ``msp.exact``'s (a static mode: evidence, marginals, means and covariances to round-off, missing
frames too) and the per-node engine's at the same seed (a static or a switching mode, noise per mode); the
optimal proposal within Monte Carlo error of the exact answer (16 streams of one clip, ``|t| < 4``); a node with
an observed slice-0 CPD and the lagged parent later; a fitted weight's gradient by the replay; a detector whose
observation reads ``pos[t-1]``, planned against the per-node engine.

Shapes: ``B`` streams, ``T`` frames; observations ``(B, T, 1)``.
"""
from __future__ import annotations

import math

import pytest
import torch
from test_novelty_unplanned import FORCED, assert_planned_hooks, bootstrap_engines_agree, detector, feints, toy
from test_one_engine import assert_planned, bias_sigmas

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.inference.smc import SMCEngine
from motorsim_ppl.learning import Objective, demonstrations

FRAMES, STREAMS, CLIPS, K_SIGMA = 12, 16, 6, 4.0
MISSING = [4, 7, 8]   # frames without the observation (frame 0 has none either without a slice-0 CPD)


def sensor(first: bool = False, switching: bool = False, per_mode_noise: bool = False, weight=-0.5,
           scale=0.2) -> msp.DBN:
    """``pos_t = pos_{t-1} + bias[i] + N(0, s_i^2)``, ``obs_t = pos_t + weight pos_{t-1} + N(0, scale^2)``; ``first``:
    ``obs_0 = pos_0 + N(0, 0.3^2)`` observed too; ``switching``: ``i`` ``Sticky`` (else static);
    ``per_mode_noise``: ``s_i`` 0.1 / 0.3 (the block's matrices differ across ``i``), else 0.1."""
    net = msp.DBN("lagged-observation")
    net.node("i", msp.Discrete(2), init=cpd.Table([0.5, 0.5]), cpd=cpd.Sticky(0.9) if switching else cpd.Persist())
    noise = [[0.1], [0.3]] if per_mode_noise else 0.1
    net.node("pos", msp.Real(1), init=cpd.LinearGaussian([], bias=[0.0], scale=1.0),
             cpd=cpd.LinearGaussian([1.0], bias=[[0.1], [-0.1]], scale=noise, given=["pos[t-1]", "i"]))
    init = dict(init=cpd.Gaussian(0.3, given=["pos"])) if first else {}
    net.node("obs", msp.Real(1), observed=True, **init,
             cpd=cpd.LinearGaussian([1.0, weight], bias=[0.0], scale=scale, given=["pos", "pos[t-1]"]))
    return net


def clips(net_fn, count: int = CLIPS, missing: bool = True) -> torch.Tensor:
    """``(count, T, 1)`` float64 clips simulated at seeds ``0..count-1``; ``missing``: frames ``MISSING`` dropped
    from every other clip."""
    y = torch.stack([msp.simulate(net_fn(), frames=FRAMES, seed=s, dtype=torch.float64)["obs"] for s in range(count)])
    if missing:
        y[::2, MISSING] = math.nan
    return y


RAO_BLACKWELL = dict(particles=200, seed=0, rao_blackwellize=True, dtype=torch.float64)
STATIC = {"no-first-obs": dict(), "first-obs": dict(first=True), "per-mode-noise": dict(per_mode_noise=True)}


@pytest.mark.parametrize("options", STATIC.values(), ids=STATIC.keys())
def test_rao_blackwellised_lagged_observation_is_the_exact_filter(options):
    def build():
        return sensor(**options)
    y = clips(build)
    smc = msp.compile(build(), **RAO_BLACKWELL)
    assert_planned(smc)
    result, exact = smc.run({"obs": y}), msp.exact(build()).run({"obs": y})
    torch.testing.assert_close(result.log_evidence, exact.log_evidence, rtol=0, atol=1e-9)
    torch.testing.assert_close(result.marginal("i"), exact.marginal("i"), rtol=0, atol=1e-9)
    torch.testing.assert_close(result.mean("pos"), exact.mean("pos"), rtol=0, atol=1e-9)
    torch.testing.assert_close(result.cov("pos"), exact.cov("pos"), rtol=0, atol=1e-9)


@pytest.mark.parametrize("options", list(STATIC.values()) + [dict(switching=True), dict(switching=True, first=True),
                                                             dict(switching=True, per_mode_noise=True)],
                         ids=list(STATIC.keys()) + ["switching", "switching-first-obs", "switching-per-mode-noise"])
def test_rao_blackwellised_lagged_observation_is_the_per_node_filter(options):
    """One clip (both engines then draw the same numbers), a missing frame included."""
    y = clips(lambda: sensor(**options), count=1)[0]
    y[MISSING[0]] = math.nan
    planned, reference = msp.compile(sensor(**options), **RAO_BLACKWELL), msp.compile_reference(sensor(**options),
                                                                                                **RAO_BLACKWELL)
    assert_planned(planned) and isinstance(reference.engine, SMCEngine)
    ours, theirs = planned.run({"obs": y}), reference.run({"obs": y})
    assert abs(float(ours.log_evidence) - float(theirs.log_evidence)) < 1e-9
    assert float((ours.marginal("i") - theirs.marginal("i")).abs().max()) < 1e-9
    assert float((ours.mean("pos") - theirs.mean("pos")).abs().max()) < 1e-9


def assert_within_monte_carlo_error(result, exact) -> None:
    assert bias_sigmas(result.log_evidence - float(exact.log_evidence)) < K_SIGMA
    assert bias_sigmas((result.marginal("i")[..., 0] - exact.marginal("i")[:, 0]).sum(1)) < K_SIGMA
    assert bias_sigmas((result.mean("pos") - exact.mean("pos")).sum((1, 2))) < K_SIGMA


@pytest.mark.parametrize("qmc", [True, False])
@pytest.mark.parametrize("missing", [False, True], ids=["every-frame", "missing-frames"])
@pytest.mark.parametrize("options", STATIC.values(), ids=STATIC.keys())
def test_optimal_proposal_with_a_lagged_observation_matches_the_exact_filter(options, missing, qmc):
    y = msp.simulate(sensor(**options), frames=FRAMES, seed=3, dtype=torch.float64)["obs"].clone()
    if missing:
        y[MISSING] = math.nan
    exact = msp.exact(sensor(**options)).run({"obs": y})
    smc = msp.compile(sensor(**options), particles=300, seed=0, proposal="optimal", qmc=qmc)
    assert_planned(smc)
    assert_within_monte_carlo_error(smc.run({"obs": y.expand(STREAMS, *y.shape)}), exact)


def test_a_fitted_weight_on_the_lagged_parent_differentiates_as_the_exact_evidence():
    """Rao-Blackwellised over a static mode the planned evidence is the exact one as a function of the weight on
    ``pos[t-1]`` and of the noise scale, so the replay's gradient is the exact evidence's: central differences."""
    y = clips(sensor, count=1)[0]
    net = sensor(weight=msp.Param(-0.5), scale=msp.Param(0.2, positive=True))
    objective = Objective(net, demonstrations(net, {"obs": y.unsqueeze(0)}), "smc")
    theta = {n: t.clone().requires_grad_() for n, t in objective.initial().items()}
    smc = msp.compile(objective.network(theta), **RAO_BLACKWELL)
    assert_planned(smc)
    gradient = dict(zip(theta, torch.autograd.grad(smc.run({"obs": y}).log_evidence.sum(), list(theta.values()))))
    step, log_scale = 1e-5, math.log(0.2)   # (a positive Param is fitted as its log)
    for name, at in (("obs.weights.1", lambda s: sensor(weight=-0.5 + s)),
                     ("obs.scale", lambda s: sensor(scale=math.exp(log_scale + s)))):
        ends = [float(msp.exact(at(s)).run({"obs": y}).log_evidence) for s in (step, -step)]
        torch.testing.assert_close(float(gradient[name]), (ends[0] - ends[1]) / (2 * step), rtol=1e-5, atol=1e-6)


@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
@pytest.mark.parametrize("redraw", ["table", "fn"])
@pytest.mark.parametrize("options", [FORCED, dict(threshold=0.43)], ids=["forced", "threshold"])
def test_a_detector_reading_the_lagged_parent_runs_planned_as_the_per_node_filter(redraw, options):
    """``novelty_plan.plan_novelty`` sent a detector whose observation reads ``pos[t-1]`` to the per-node engine only
    because the planned block crashed there. Rao-Blackwellised in float64 at one seed: the per-node engine's filter,
    injections included. (``ess_threshold=0.6``: at 0.5 one clip's ESS sits at exactly half the particles once two
    goals have died, 100 +- 1e-13, and round-off decides whether a stream resamples.)"""
    z = feints("lag", 6, torch.float64)
    settings = dict(RAO_BLACKWELL, novelty=detector(**options), ess_threshold=0.6)
    planned, reference = msp.compile(toy("lag", redraw), **settings), msp.compile_reference(toy("lag", redraw),
                                                                                            **settings)
    assert_planned_hooks(planned)
    assert planned.engine.novelty_plan.per_particle and isinstance(reference.engine, SMCEngine)
    result, expected = planned.run({"obs": z}), reference.run({"obs": z})
    assert int(result.diagnostics.injected.sum()) > 0
    torch.testing.assert_close(result.log_evidence, expected.log_evidence, rtol=0, atol=1e-9)
    torch.testing.assert_close(result.marginal("g"), expected.marginal("g"), rtol=0, atol=1e-9)
    torch.testing.assert_close(result.mean("pos"), expected.mean("pos"), rtol=0, atol=1e-9)
    torch.testing.assert_close(result.cov("pos"), expected.cov("pos"), rtol=0, atol=1e-9)
    assert torch.equal(result.diagnostics.injected, expected.diagnostics.injected)


@pytest.mark.stat
@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
@pytest.mark.parametrize("options", [FORCED, dict(threshold=0.44)], ids=["forced", "threshold"])
def test_optimal_detector_reading_the_lagged_parent_matches_the_per_node_engine(options):
    """The optimal proposal (SQMC) with the same detector: the hooks path with the blocks stacked per
    configuration; the paired differences over 48 feints within 4 standard errors (``bootstrap_engines_agree``).
    Measured: log-evidence 0.68 +- 0.87 (forced), 0.18 +- 0.08 (threshold 0.44) apart."""
    report = bootstrap_engines_agree("lag", "table", options, proposal="optimal")
    assert report["injections"][2] > 1
