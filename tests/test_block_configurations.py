"""The Gaussian block when its matrices differ across discrete configurations, and with full or zero noise (issue 13).

Mode-indexed weights and noise per discrete value used to send the optimal proposal and Rao-Blackwellisation to the
per-node engine; the planned block now keeps one set of matrices per (stream, configuration) and each particle
gathers its configuration's (``inference/fused_block.apply_varying_block``). Each condition: the planned engine
runs it, and its answer agrees with the exact one within Monte Carlo error (``B`` streams of one clip, one
statistic per stream, ``|mean| <= 4 sd / sqrt(B)`` at a fixed seed, as in ``test_one_engine.py``), or, where the
per-node engine draws the same numbers (Rao-Blackwellisation over a static mode in float64), with that reference
to round-off. Breaking the gather of the configurations, the mixture of their covariances, the memo's key or the
gather of the configurations by the ancestors fails these tests (see the report of issue 13).
"""
from __future__ import annotations

import math
import pickle

import linear_oracle
import numpy as np
import pytest
import torch
from test_one_engine import (
    MODE_DYNAMICS,
    STREAMS,
    assert_planned,
    bias_sigmas,
    control_clip,
    full_noise_net,
    mode_weight_net,
)

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.inference.novelty import KLNovelty
from motorsim_ppl.models import demonstrators, reaching

K_SIGMA = 4.0


def per_action_reaching():
    """The reaching model with a gain and a noise scale per goal: the block's weights and noise depend on ``i``."""
    return reaching.build(demonstrators.layout(3), gain=np.array([0.8, 1.0, 1.4]),
                          sigma_i=np.array([0.2, 0.3, 0.45]))


def per_value_covariance_net():
    """A static mode choosing between two full process covariances (``cov=`` per value of ``m``)."""
    q = np.array([[0.02, 0.012], [0.012, 0.03]])
    net = msp.DBN("per-value-cov")
    net.node("m", msp.Discrete(2), init=cpd.Table([0.5, 0.5]), cpd=cpd.Persist())
    net.node("x", msp.Real(2), init=cpd.LinearGaussian([], np.zeros(2), 1.0),
             cpd=cpd.LinearGaussian([0.9 * np.eye(2)], np.zeros((2, 2)), cov=np.stack([q, 8 * q]),
                                    given=["x[t-1]", "m"]))
    net.node("y", msp.Real(2), cpd=cpd.Gaussian(0.3, given=["x"]), observed=True)
    return net


def assert_within_monte_carlo_error(result, exact, discrete: str, real: str) -> None:
    assert bias_sigmas(result.log_evidence - float(exact.log_evidence)) < K_SIGMA
    for k in range(exact.marginal(discrete).shape[-1]):
        error = (result.marginal(discrete)[..., k] - exact.marginal(discrete)[:, k]).sum(1)
        assert bias_sigmas(error) < K_SIGMA, k
    assert bias_sigmas((result.mean(real) - exact.mean(real)).sum((1, 2))) < K_SIGMA
    assert bias_sigmas((result.cov(real) - exact.cov(real)).sum((1, 2, 3))) < K_SIGMA


# -- mode-indexed weights, noise per goal ----------------------------------------------------------------------------
@pytest.mark.parametrize("qmc", [True, False])
def test_mode_indexed_weights_with_the_optimal_proposal_run_planned_and_match_the_exact_bank(qmc):
    y = msp.simulate(mode_weight_net(), frames=15, seed=4, dtype=torch.float64)["y"]
    exact = msp.exact(mode_weight_net()).run({"y": y})
    smc = msp.compile(mode_weight_net(), particles=500, seed=0, proposal="optimal", qmc=qmc)
    assert_planned(smc)
    assert_within_monte_carlo_error(smc.run({"y": y.expand(STREAMS, *y.shape)}), exact, "m", "x")


@pytest.mark.parametrize("qmc", [True, False])
def test_noise_and_gain_per_goal_with_the_optimal_proposal_run_planned_and_match_the_exact_bank(qmc):
    z = msp.simulate(per_action_reaching(), frames=20, seed=2, dtype=torch.float64)["z"]
    exact = msp.exact(per_action_reaching()).run({"z": z})
    smc = msp.compile(per_action_reaching(), particles=300, seed=0, proposal="optimal", qmc=qmc)
    assert_planned(smc)
    assert_within_monte_carlo_error(smc.run({"z": z.expand(STREAMS, *z.shape)}), exact, "i", "x")


@pytest.mark.parametrize("build,observed,discrete", [(mode_weight_net, "y", "m"), (per_action_reaching, "z", "i"),
                                                     (per_value_covariance_net, "y", "m")])
def test_rao_blackwellisation_over_a_static_mode_runs_planned_as_the_per_node_engine_does(build, observed, discrete):
    """One covariance per (stream, configuration), carried from frame to frame: in float64 the planned engine and
    the per-node engine (one covariance per particle) draw the same numbers and agree to round-off."""
    clip = msp.simulate(build(), frames=15, seed=4, dtype=torch.float64)[observed].clone()
    clip[3] = math.nan
    clip[6, 0] = math.nan
    smc = msp.compile(build(), particles=200, seed=0, rao_blackwellize=True, dtype=torch.float64)
    assert_planned(smc) and smc.method == "rao_blackwell"
    reference = msp.compile_reference(build(), particles=200, seed=0, rao_blackwellize=True, dtype=torch.float64)
    result, expected = smc.run({observed: clip}), reference.run({observed: clip})
    assert abs(float(result.log_evidence) - float(expected.log_evidence)) < 1e-9
    torch.testing.assert_close(result.marginal(discrete), expected.marginal(discrete), rtol=0, atol=1e-9)
    torch.testing.assert_close(result.mean("x"), expected.mean("x"), rtol=0, atol=1e-9)
    torch.testing.assert_close(result.cov("x"), expected.cov("x"), rtol=0, atol=1e-9)


@pytest.mark.parametrize("qmc", [False, True])
def test_rao_blackwellisation_over_a_static_mode_matches_the_exact_bank_within_monte_carlo_error(qmc):
    """Particles drawn from the prior (no stratified allocation): the mode's marginal is a Monte Carlo estimate;
    SQMC reorders the particles every frame, and each keeps its configuration's carried covariance."""
    y = msp.simulate(mode_weight_net(), frames=15, seed=4, dtype=torch.float64)["y"]
    exact = msp.exact(mode_weight_net()).run({"y": y})
    smc = msp.compile(mode_weight_net(), particles=100, seed=0, rao_blackwellize=True, allocation="prior", qmc=qmc)
    assert_planned(smc)
    assert_within_monte_carlo_error(smc.run({"y": y.expand(STREAMS, *y.shape)}), exact, "m", "x")


def test_the_block_memo_keeps_streams_with_different_missing_patterns_apart():
    """Three clips, each with its own missing frames and coordinates, filtered as three streams of one run: each
    stream equals its clip filtered alone by the per-node engine (a memo keyed on the wrong inputs would hand
    one stream another's matrices)."""
    clips = torch.stack([msp.simulate(per_action_reaching(), frames=12, seed=s, dtype=torch.float64)["z"]
                         for s in (1, 2, 3)])
    clips[0, 2] = math.nan
    clips[1, 5, 1] = math.nan
    clips[2, 5, 0] = math.nan
    clips[2, 8] = math.nan
    smc = msp.compile(per_action_reaching(), particles=150, seed=0, rao_blackwellize=True, dtype=torch.float64)
    assert_planned(smc)
    result = smc.run({"z": clips})
    for stream in range(3):
        exact = msp.exact(per_action_reaching()).run({"z": clips[stream]})
        alone = msp.compile_reference(per_action_reaching(), particles=150, seed=0, rao_blackwellize=True,
                            dtype=torch.float64).run({"z": clips[stream]})
        # Stratified allocation over three goals: what remains is the resampling of the goals, the same in both.
        assert abs(float(result.log_evidence[stream]) - float(alone.log_evidence)) < 1e-9, stream
        torch.testing.assert_close(result.cov("x")[stream], alone.cov("x"), rtol=0, atol=1e-9)
        assert abs(float(result.log_evidence[stream]) - float(exact.log_evidence)) < 1e-2, stream
    # The optimal proposal memoises on the presence mask alone (no carried covariance): copies of each clip,
    # each clip's streams held to its exact filter within Monte Carlo error.
    copies = 8
    optimal = msp.compile(per_action_reaching(), particles=150, seed=0, proposal="optimal")
    assert_planned(optimal)
    result = optimal.run({"z": clips.repeat_interleave(copies, 0)})
    for stream in range(3):
        exact = msp.exact(per_action_reaching()).run({"z": clips[stream]})
        rows = slice(stream * copies, (stream + 1) * copies)
        assert bias_sigmas(result.log_evidence[rows] - float(exact.log_evidence)) < K_SIGMA, stream
        assert bias_sigmas((result.mean("x")[rows] - exact.mean("x")).sum((1, 2))) < K_SIGMA, stream


# -- switching modes: the optimal proposal plans them, Rao-Blackwellisation needs a covariance per particle -----------
STAY = 0.85


def switching_net():
    net = msp.DBN("switching")
    net.node("m", msp.Discrete(2), init=cpd.Table([0.5, 0.5]), cpd=cpd.Sticky(STAY))
    net.node("x", msp.Real(2), init=cpd.LinearGaussian([], np.array([1.0, 0.0]), 0.5),
             cpd=cpd.LinearGaussian([MODE_DYNAMICS], np.zeros((2, 2)), 0.2, given=["x[t-1]", "m"]))
    net.node("y", msp.Real(2), cpd=cpd.Gaussian(0.3, given=["x"]), observed=True)
    return net


def switching_truth(y):
    """The exact filter of ``switching_net`` on ``y``: every one of the ``2^T`` mode paths (``linear_oracle``)."""
    transition = STAY * np.eye(2) + (1 - STAY) / 2
    return linear_oracle.switching_posterior(y.numpy(), MODE_DYNAMICS, 0.04 * np.eye(2), np.array([1.0, 0.0]),
                                             0.25 * np.eye(2), np.eye(2), 0.09 * np.eye(2), np.full(2, 0.5),
                                             transition)


@pytest.mark.parametrize("options", [dict(proposal="optimal"), dict(rao_blackwellize=True)])
def test_switching_modes_run_planned_and_match_the_enumerated_filter(options):
    """``m`` redrawn each frame (``Sticky``): the exact filter enumerates all ``2^10`` mode paths; the planned
    optimal proposal and Rao-Blackwellised filter (its covariance carried per particle) are held to it within
    Monte Carlo error."""
    y = msp.simulate(switching_net(), frames=10, seed=5, dtype=torch.float64)["y"]
    marginal, evidence = switching_truth(y)
    smc = msp.compile(switching_net(), particles=500, seed=0, **options)
    assert_planned(smc)
    result = smc.run({"y": y.expand(STREAMS, *y.shape)})
    assert bias_sigmas(result.log_evidence - evidence) < K_SIGMA
    assert bias_sigmas((result.marginal("m")[..., 0] - torch.as_tensor(marginal[:, 0])).sum(1)) < K_SIGMA


def test_switching_modes_rao_blackwellised_carry_a_covariance_per_particle_as_the_per_node_engine_does():
    """In float64 both engines draw the same numbers: the planned per-particle covariances (resampled with their
    particles) give the per-node engine's answer to round-off, online (``init``/``step``) as in a run."""
    y = msp.simulate(switching_net(), frames=10, seed=5, dtype=torch.float64)["y"].clone()
    y[3] = math.nan
    y[6, 1] = math.nan
    smc = msp.compile(switching_net(), particles=200, seed=0, rao_blackwellize=True, dtype=torch.float64)
    assert_planned(smc)
    assert smc.engine.program.step.block.per_particle
    reference = msp.compile_reference(switching_net(), particles=200, seed=0, rao_blackwellize=True,
                                      dtype=torch.float64)
    result, expected = smc.run({"y": y}), reference.run({"y": y})
    assert abs(float(result.log_evidence) - float(expected.log_evidence)) < 1e-9
    torch.testing.assert_close(result.marginal("m"), expected.marginal("m"), rtol=0, atol=1e-9)
    torch.testing.assert_close(result.mean("x"), expected.mean("x"), rtol=0, atol=1e-9)
    torch.testing.assert_close(result.cov("x"), expected.cov("x"), rtol=0, atol=1e-9)
    state = smc.init()
    for t in range(y.shape[0]):
        state = pickle.loads(pickle.dumps(smc.step(state, {"y": y[t]})))
    assert float(state.log_evidence) == float(result.log_evidence)
    assert tuple(state.block_cov.shape) == (1, 200, 2, 2)


def first_only_net():
    net = msp.DBN("first-only")
    net.node("m", msp.Discrete(2), init=cpd.Table([0.5, 0.5]), cpd=cpd.Sticky(STAY))
    net.node("x", msp.Real(1), init=cpd.LinearGaussian([], np.array([[0.0], [1.0]]), np.array([[0.5], [2.0]]),
                                                         given=["m"]),
             cpd=cpd.LinearGaussian([np.ones((1, 1))], np.zeros(1), 0.2, given=["x[t-1]"]))
    net.node("y", msp.Real(1), cpd=cpd.Gaussian(0.3, given=["x"]), observed=True)
    return net


def test_a_mode_read_by_the_first_block_alone_runs_planned_rao_blackwellised():
    """(Was: ..._stays_on_the_per_node_engine_rao_blackwellised.) Each particle keeps the covariance its slice-0
    mode gave it: the later block, shared, is stacked per configuration (``block_plan.per_configuration``) and both
    carry the covariance per particle; in float64 it is the per-node engine's filter to round-off."""
    net = first_only_net()
    smc = msp.compile(net, particles=200, seed=0, rao_blackwellize=True, dtype=torch.float64)
    assert_planned(smc)
    assert all(part.block.per_particle for part in (smc.engine.program.first, smc.engine.program.step))
    reference = msp.compile_reference(net, particles=200, seed=0, rao_blackwellize=True, dtype=torch.float64)
    y = msp.simulate(net, frames=12, seed=6, dtype=torch.float64)["y"].clone()
    y[4] = math.nan
    result, expected = smc.run({"y": y}), reference.run({"y": y})
    assert abs(float(result.log_evidence) - float(expected.log_evidence)) < 1e-9
    torch.testing.assert_close(result.marginal("m"), expected.marginal("m"), rtol=0, atol=1e-9)
    torch.testing.assert_close(result.mean("x"), expected.mean("x"), rtol=0, atol=1e-9)
    torch.testing.assert_close(result.cov("x"), expected.cov("x"), rtol=0, atol=1e-9)
    assert_planned(msp.compile(net, particles=20, proposal="optimal"))


def test_a_mode_read_by_the_first_block_alone_matches_its_two_kalman_filters():
    """The exact answer: ``m_0`` picks one of two Kalman filters for ``x``, later modes only follow the chain, so
    ``p(x_t | y)`` is their mixture by ``p(m_0 | y_{0:t})``. 16 streams, per-stream errors, ``|t| < K_SIGMA``."""
    net = first_only_net()
    y = msp.simulate(net, frames=12, seed=11, dtype=torch.float64)["y"].clone()   # y_0 = 0.27: both modes plausible
    y[4] = math.nan
    values = y[:, 0].numpy()
    means, log_w = np.zeros((2, len(values))), np.full((2, len(values)), math.log(0.5))   # per frame
    for mode, (mean, var) in enumerate([(0.0, 0.25), (1.0, 4.0)]):
        evidence = math.log(0.5)
        for t, value in enumerate(values):
            if t:
                var += 0.04
            if not math.isnan(value):
                total = var + 0.09
                evidence += -0.5 * (math.log(2 * math.pi * total) + (value - mean) ** 2 / total)
                gain = var / total
                mean, var = mean + gain * (value - mean), var * (1 - gain)
            means[mode, t], log_w[mode, t] = mean, evidence
    smc = msp.compile(net, particles=300, seed=0, rao_blackwellize=True, allocation="prior", dtype=torch.float64)
    assert_planned(smc)
    result = smc.run({"y": y.expand(STREAMS, *y.shape)})
    top = log_w[:, -1].max()
    evidence = top + math.log(np.exp(log_w[:, -1] - top).sum())
    assert bias_sigmas(result.log_evidence - evidence) < K_SIGMA
    weight = np.exp(log_w - log_w.max(0))
    weight = weight / weight.sum(0)                                  # p(m_0 | y_{0:t}) (2, T)
    error = (result.mean("x")[..., 0] - torch.as_tensor((weight * means).sum(0))).sum(1)
    assert bias_sigmas(error) < K_SIGMA, error


# -- full-covariance and zero noise ----------------------------------------------------------------------------------
@pytest.mark.parametrize("deterministic", [False, True])
def test_full_covariance_and_zero_noise_in_the_block_run_planned_and_match_the_kalman_filter(deterministic):
    observations = control_clip()
    observations["y"] = msp.simulate(full_noise_net(deterministic), frames=15, seed=3, dtype=torch.float64,
                                     inputs={"u": observations["u"]})["y"].clone()
    observations["y"][4, 1] = math.nan
    observations["y"][7] = math.nan
    exact = msp.exact(full_noise_net(deterministic)).run(observations)
    rao_blackwellised = msp.compile(full_noise_net(deterministic), particles=50, seed=0, rao_blackwellize=True)
    assert_planned(rao_blackwellised)
    result = rao_blackwellised.run(observations)   # no discrete latent: the Kalman filter itself
    assert abs(float(result.log_evidence) - float(exact.log_evidence)) < 1e-5
    assert float((result.mean("x") - exact.mean("x")).abs().max()) < 1e-5
    assert float((result.cov("x") - exact.cov("x")).abs().max()) < 1e-5
    optimal = msp.compile(full_noise_net(deterministic), particles=300, seed=0, proposal="optimal")
    assert_planned(optimal)
    replicated = {n: v.expand(STREAMS, *v.shape) for n, v in observations.items()}
    result = optimal.run(replicated)
    assert bias_sigmas(result.log_evidence - float(exact.log_evidence)) < K_SIGMA
    for frame in (4, 14):
        for coordinate in range(2):
            error = result.mean("x")[:, frame, coordinate] - exact.mean("x")[frame, coordinate]
            assert bias_sigmas(error) < K_SIGMA, (frame, coordinate)


# (test_an_observation_with_a_singular_covariance_given_the_previous_slice_stays_on_the_per_node_engine: an error
# on both engines with the optimal proposal, planned Rao-Blackwellised, tests/test_block_singular.py.)


@pytest.mark.parametrize("options", [dict(rao_blackwellize=True), dict(proposal="optimal")])
def test_novelty_with_a_varying_block_runs_planned(options):
    """(Was: stays on the per-node engine.) Rao-Blackwellised, a detector plans the block per particle; with the
    optimal proposal an injected particle is drawn at once (tests/test_novelty_varying.py)."""
    smc = msp.compile(per_action_reaching(), particles=50, novelty=KLNovelty(), **options)
    assert_planned(smc)
    z = msp.simulate(per_action_reaching(), frames=8, seed=2, dtype=torch.float64)["z"]
    assert torch.isfinite(smc.run({"z": z}).log_evidence).all()
    assert_planned(msp.compile(reaching.build(demonstrators.layout(3)), particles=50, novelty=KLNovelty(), **options))


# -- inputs read at [t-1], static real latents -----------------------------------------------------------------------
def lagged_input_net():
    """x_t = A x_{t-1} + B u_{t-1} + N(0, 0.15^2 I), y_t = x_t + N(0, 0.3^2 I): the input acts one frame late."""
    net = msp.DBN("lagged-input")
    net.node("u", msp.Real(1), input=True)
    net.node("x", msp.Real(2), init=cpd.LinearGaussian([], np.zeros(2), 1.0),
             cpd=cpd.LinearGaussian([np.array([[0.9, 0.1], [0.0, 0.95]]), np.array([[0.0], [0.5]])], np.zeros(2),
                                    0.15, given=["x[t-1]", "u[t-1]"]))
    net.node("y", msp.Real(2), cpd=cpd.Gaussian(0.3, given=["x"]), observed=True)
    return net


def offset_net():
    """An unknown sensor offset ``b`` (static: init only) beside a moving ``x``: z_t = b + x_t + N(0, 0.5^2)."""
    net = msp.DBN("offset")
    net.node("b", msp.Real(1), init=cpd.LinearGaussian([], np.zeros(1), 2.0))
    net.node("x", msp.Real(1), init=cpd.LinearGaussian([], np.zeros(1), 1.0),
             cpd=cpd.LinearGaussian([0.9 * np.ones((1, 1))], np.zeros(1), 0.3, given=["x[t-1]"]))
    net.node("z", msp.Real(1), cpd=cpd.LinearGaussian([np.ones((1, 1)), np.ones((1, 1))], np.zeros(1), 0.5,
                                                      given=["b", "x"]), observed=True)
    return net


def lagged_input_clip() -> dict:
    u = torch.tensor(np.random.default_rng(2).normal(size=(15, 1)))
    y = msp.simulate(lagged_input_net(), frames=15, seed=3, dtype=torch.float64, inputs={"u": u})["y"].clone()
    y[6, 0] = math.nan
    return {"y": y, "u": u}


def offset_clip() -> dict:
    return {"z": msp.simulate(offset_net(), frames=15, seed=3, dtype=torch.float64)["z"]}


@pytest.mark.parametrize("build,clip,real", [(lagged_input_net, lagged_input_clip, ["x"]),
                                             (offset_net, offset_clip, ["b", "x"])])
def test_lagged_inputs_and_static_reals_in_the_block_run_planned_and_match_the_kalman_filter(build, clip, real):
    """No discrete latent: Rao-Blackwellised, the planned engine is the Kalman filter itself (float32 round-off);
    the optimal proposal (SQMC and i.i.d.) is held to it within Monte Carlo error."""
    observations = clip()
    exact = msp.exact(build()).run(observations)
    rao_blackwellised = msp.compile(build(), particles=50, seed=0, rao_blackwellize=True)
    assert_planned(rao_blackwellised)
    result = rao_blackwellised.run(observations)
    assert abs(float(result.log_evidence) - float(exact.log_evidence)) < 1e-5
    for name in real:
        assert float((result.mean(name) - exact.mean(name)).abs().max()) < 1e-5, name
        assert float((result.cov(name) - exact.cov(name)).abs().max()) < 1e-5, name
    replicated = {n: v.expand(STREAMS, *v.shape) for n, v in observations.items()}
    for qmc in (True, False):
        optimal = msp.compile(build(), particles=300, seed=0, proposal="optimal", qmc=qmc)
        assert_planned(optimal)
        result = optimal.run(replicated)
        assert bias_sigmas(result.log_evidence - float(exact.log_evidence)) < K_SIGMA, qmc
        for name in real:
            assert bias_sigmas((result.mean(name) - exact.mean(name)).sum((1, 2))) < K_SIGMA, (name, qmc)
