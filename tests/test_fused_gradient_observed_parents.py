"""Parameters that require gradients with an observed node another node reads, optimal and Rao-Blackwellised, planned.

``tests/test_block_observed.py``'s models with fitted Params. The steered chain: a discrete ``o`` read at ``[t-1]``
by the chain it steers (its value, the run's draw from its CPD where missing: ``BootstrapReplay(discrete_only=True)``
with ``fed_back``), and with ``feedback`` a real ``y`` read at ``[t-1]``, which the block pins
(``fused_block.GaussianBlock.pin``; the replay's ``fused_gradient.pinned``: the observed value with a zero posterior
covariance where present, the block's posterior draw written again pathwise where missing). ``read_in_slice``: a real
``y`` read at ``[t]`` by another block node, conditioned on in the block's own algebra. Checked: the replay is the run
(1e-9, frames of ``o`` and ``y`` missing); the per-stream gradients agree in law with the per-node engine's
(two-sample t over streams, independent seeds: the engines draw other numbers); without a discrete latent the
Rao-Blackwellised filter is the Kalman filter, so its evidence and gradient are ``msp.exact``'s and the per-node
engine's to round-off, and the optimal proposal's, never resampled, is the exact gradient within Monte Carlo error.
With a second observed discrete node reading ``o`` (``q_t | o_t``, its table fitted) the replay must give ``q`` the
run's draw of ``o`` where ``o`` is missing: a discrete replay planned without ``fed_back`` reads the zero-filled
observation there and is 0.68 nats (Rao-Blackwellised) / 0.79 (optimal) off the run.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from test_block_observed import CASES, clip, read_in_slice, steered_chain
from test_fused_gradient import K_SIGMA, assert_same_law, gradients_on_both_engines
from test_fused_gradient_inputs import batched, flat_gradient, per_stream_gradients

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.inference.fused import FusedEngine
from motorsim_ppl.learning import Objective, demonstrations

STREAMS = 32


def attached(net, data: dict):
    """``(network at theta, theta leaves)``: the network ``msp.fit`` differentiates, at its initial values."""
    objective = Objective(net, demonstrations(net, data), "smc")
    theta = {n: t.clone().requires_grad_() for n, t in objective.initial().items()}
    return objective.network(theta), list(theta.values())


def steered_data(feedback: bool, per_mode: bool) -> dict:
    o, y = clip(steered_chain(feedback, per_mode))
    return {"o": o, "y": y}


def in_slice_data() -> dict:
    values = msp.simulate(read_in_slice(), 10, seed=12, dtype=torch.float64)
    y, v = values["y"].clone(), values["v"].clone()
    y[3], v[5] = math.nan, math.nan
    return {"y": y, "v": v}


@pytest.mark.parametrize("feedback, per_mode, options", CASES)
def test_the_replay_is_the_run(feedback, per_mode, options):
    data = steered_data(feedback, per_mode)
    net, leaves = attached(steered_chain(feedback, per_mode, fitted=True), data)
    smc = msp.compile(net, particles=64, seed=0, dtype=torch.float64, **options)
    assert isinstance(smc.engine, FusedEngine) and "per-node" not in repr(smc)
    result = smc.run(batched(data, 4))
    detached = msp.compile(steered_chain(feedback, per_mode), particles=64, seed=0, dtype=torch.float64,
                           **options).run(batched(data, 4))
    torch.testing.assert_close(result.log_evidence_increments.detach(), detached.log_evidence_increments, rtol=0,
                               atol=1e-9)
    gradient = flat_gradient(result.log_evidence.sum(), leaves)
    assert bool(torch.isfinite(gradient).all()) and float(gradient.abs().max()) > 0


@pytest.mark.parametrize("feedback, per_mode, options", [CASES[0], CASES[2], CASES[3]])
def test_gradients_agree_in_law_with_the_per_node_engine(feedback, per_mode, options):
    data = steered_data(feedback, per_mode)
    planned, reference = gradients_on_both_engines(
        lambda: attached(steered_chain(feedback, per_mode, fitted=True), data), batched(data, STREAMS), **options)
    assert_same_law(planned, reference, finite_only=True)


def test_rao_blackwellised_evidence_and_gradient_read_in_slice_are_the_kalman_filters():
    """No discrete latent: every particle carries the Kalman filter, so both engines and ``msp.exact`` agree."""
    data = in_slice_data()
    found = {}
    for name, build in (("planned", msp.compile), ("reference", msp.compile_reference), ("exact", None)):
        net, leaves = attached(read_in_slice(fitted=True), data)
        smc = msp.exact(net) if build is None else build(net, particles=8, seed=0, rao_blackwellize=True,
                                                         dtype=torch.float64)
        if name == "planned":
            assert isinstance(smc.engine, FusedEngine) and "per-node" not in repr(smc)
        result = smc.run(data)
        found[name] = (float(result.log_evidence.detach()), flat_gradient(result.log_evidence.sum(), leaves))
    evidence, gradient = found["planned"]
    assert float(found["exact"][1].abs().min()) > 1e-3
    for name in ("reference", "exact"):
        assert abs(evidence - found[name][0]) < 1e-9, name
        torch.testing.assert_close(gradient, found[name][1], rtol=1e-9, atol=1e-12, msg=name)


def test_optimal_gradients_read_in_slice_never_resampled_match_the_exact_gradient():
    data = in_slice_data()
    net, leaves = attached(read_in_slice(fitted=True), data)
    smc = msp.compile(net, particles=200, seed=0, dtype=torch.float64, proposal="optimal", ess_threshold=0.0)
    assert isinstance(smc.engine, FusedEngine)
    gradients = per_stream_gradients(smc.run(batched(data, STREAMS)).log_evidence, leaves)
    exact_net, exact_leaves = attached(read_in_slice(fitted=True), data)
    exact = flat_gradient(msp.exact(exact_net).run(data).log_evidence.sum(), exact_leaves)
    sigmas = (gradients.mean(0) - exact).abs() / (gradients.std(0) / math.sqrt(STREAMS))
    assert bool((sigmas < K_SIGMA).all()), (sigmas, gradients.mean(0), exact)


def read_observation(fitted: bool = False) -> msp.DBN:
    """The steered chain (no feedback of ``y``) with ``q_t ~ Table(p(q | o_t))`` observed: ``o`` is read by ``h`` at
    ``[t-1]`` and by ``q`` at ``[t]``."""
    net = steered_chain(False, False, fitted=fitted)
    table = np.array([[0.7, 0.3], [0.2, 0.8]])
    net.node("q", msp.Discrete(2), cpd=cpd.Table(msp.Param(table) if fitted else table, given=["o"]), observed=True)
    return net


def read_observation_data() -> dict:
    values = msp.simulate(read_observation(), 8, seed=11, dtype=torch.float64)
    data = {name: values[name].clone() for name in ("o", "y", "q")}
    data["o"][[2, 4]] = -1   # q reads the run's draw of o there
    data["y"][[1, 3]] = math.nan
    return data


@pytest.mark.parametrize("options", [dict(rao_blackwellize=True), dict(proposal="optimal", qmc=False)])
def test_an_observed_discrete_node_reading_a_missing_one_replays_the_run_and_agrees_in_law(options):
    data = read_observation_data()
    net, leaves = attached(read_observation(fitted=True), data)
    result = msp.compile(net, particles=64, seed=0, dtype=torch.float64, **options).run(batched(data, 4))
    detached = msp.compile(read_observation(), particles=64, seed=0, dtype=torch.float64, **options).run(
        batched(data, 4))
    torch.testing.assert_close(result.log_evidence_increments.detach(), detached.log_evidence_increments, rtol=0,
                               atol=1e-9)
    planned, reference = gradients_on_both_engines(
        lambda: attached(read_observation(fitted=True), data), batched(data, STREAMS), **options)
    assert_same_law(planned, reference, finite_only=True)
