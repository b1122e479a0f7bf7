"""Observed nodes read by other nodes run on the planned bootstrap kernels (``compiler/fused_observed.py``).

Two models: an HMM whose transition reads the previous observation (``h_t | h_{t-1}, o_{t-1}``; exact by the
forward algorithm), and a real chain observed through an autoregressive emission (``y_t | x_t, y_{t-1}``; exact
by a Kalman filter on ``(x_t, y_t)`` written here, which also covers the frame where ``y`` is missing and must
be drawn). As in ``test_one_engine.py``: ``B`` streams filter copies of one clip, each gives its summed error,
and ``|mean| <= K_SIGMA * sd / sqrt(B)`` (fixed seed). Kernels that keep the drawn value where the observation
is present (the slot never filled) fail these checks (see the report of issue 13).
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.inference.fused import FusedEngine

K_SIGMA = 4.0
STREAMS = 16
# x_t = 0.9 x_{t-1} + N(0, 0.3^2), y_t = x_t + 0.5 y_{t-1} + N(0, 0.5^2); x_0 ~ N(0, 1), y_0 = x_0 + N(0, 0.5^2).
AR, FEEDBACK, STATE_SCALE, OBSERVATION_SCALE = 0.9, 0.5, 0.3, 0.5


def feedback_hmm() -> msp.DBN:
    net = msp.DBN("observation-feedback")
    after = np.array([[[0.8, 0.1, 0.1], [0.2, 0.7, 0.1]],      # (h[t-1], o[t-1], h): the last observation steers
                      [[0.15, 0.7, 0.15], [0.1, 0.2, 0.7]],
                      [[0.1, 0.2, 0.7], [0.6, 0.2, 0.2]]])
    net.node("h", msp.Discrete(3), init=cpd.Table([0.5, 0.3, 0.2]), cpd=cpd.Table(after, given=["h[t-1]", "o[t-1]"]))
    net.node("o", msp.Discrete(2), cpd=cpd.Table([[0.8, 0.2], [0.4, 0.6], [0.1, 0.9]], given=["h"]), observed=True)
    return net


def autoregressive_emission() -> msp.DBN:
    net = msp.DBN("autoregressive-emission")
    net.node("x", msp.Real(1), init=cpd.LinearGaussian([], [0.0], 1.0),
             cpd=cpd.LinearGaussian([[[AR]]], [0.0], STATE_SCALE, given=["x[t-1]"]))
    net.node("y", msp.Real(1), init=cpd.Gaussian(OBSERVATION_SCALE, given=["x"]),
             cpd=cpd.LinearGaussian([[[1.0]], [[FEEDBACK]]], [0.0], OBSERVATION_SCALE, given=["x", "y[t-1]"]),
             observed=True)
    return net


def kalman_on_x_and_y(y: np.ndarray):
    """Filtering means of ``x`` ``(T,)`` and the log-evidence, the state ``s = (x_t, y_t)`` (``y`` exact when seen)."""
    q, r = STATE_SCALE ** 2, OBSERVATION_SCALE ** 2
    F = np.array([[AR, 0.0], [AR, FEEDBACK]])
    Q = np.array([[q, q], [q, q + r]])
    mean, cov = np.zeros(2), np.array([[1.0, 1.0], [1.0, 1.0 + r]])
    means, log_evidence = [], 0.0
    for t, value in enumerate(y):
        if t:
            mean, cov = F @ mean, F @ cov @ F.T + Q
        if not math.isnan(value):   # condition on y_t = value (H = [0, 1], no extra noise)
            variance = cov[1, 1]
            log_evidence += -0.5 * (math.log(2 * math.pi * variance) + (value - mean[1]) ** 2 / variance)
            gain = cov[:, 1] / variance
            mean, cov = mean + gain * (value - mean[1]), cov - np.outer(gain, cov[1])
        means.append(mean[0])
    return np.array(means), log_evidence


def bias_sigmas(per_stream: torch.Tensor) -> float:
    d = per_stream.double()
    return float(d.mean().abs() / (d.std() / math.sqrt(d.numel())))


def assert_planned(smc) -> None:
    assert isinstance(smc.engine, FusedEngine) and "per-node" not in repr(smc), repr(smc)


def test_a_transition_that_reads_the_last_observation_runs_planned_and_matches_the_forward_algorithm():
    net = feedback_hmm()
    o = msp.simulate(net, 12, seed=3)["o"].clone()
    o[4] = -1   # missing: the children read a draw from o's CPD, as the forward algorithm marginalises it
    exact = msp.exact(net).run({"o": o})
    smc = msp.compile(net, particles=500, seed=0, proposal="bootstrap")
    assert_planned(smc)
    result = smc.run({"o": o.expand(STREAMS, -1)})
    for value in range(3):
        error = (result.marginal("h")[..., value] - exact.marginal("h")[:, value]).sum(1)
        assert bias_sigmas(error) < K_SIGMA, (value, error)
    assert bias_sigmas(result.log_evidence - float(exact.log_evidence)) < K_SIGMA
    assert "o" not in result.marginals   # observed: given, not summarised


@pytest.mark.parametrize("proposal", ["bootstrap", "optimal"])
def test_an_autoregressive_emission_runs_planned_and_matches_the_kalman_filter(proposal):
    """y_6 missing: the bootstrap draws it from its CPD, the optimal proposal's block draws it with x_6; y_7 reads
    the draw either way."""
    net = autoregressive_emission()
    y = msp.simulate(net, 15, seed=4, dtype=torch.float64)["y"].clone()
    y[6] = math.nan
    means, log_evidence = kalman_on_x_and_y(y[:, 0].numpy())
    smc = msp.compile(net, particles=1000, seed=0, proposal=proposal)
    assert_planned(smc)
    result = smc.run({"y": y.expand(STREAMS, *y.shape)})
    error = (result.mean("x")[..., 0] - torch.as_tensor(means)).sum(1)
    assert bias_sigmas(error) < K_SIGMA, error
    assert bias_sigmas(result.log_evidence - log_evidence) < K_SIGMA, result.log_evidence - log_evidence
    for frame in (6, 7):   # the missing frame and the one that reads it
        assert bias_sigmas(result.mean("x")[:, frame, 0] - float(means[frame])) < K_SIGMA, frame


@pytest.mark.parametrize("net", [feedback_hmm, autoregressive_emission])
def test_online_steps_give_the_bits_of_a_run(net):
    net = net()
    values = msp.simulate(net, 8, seed=5, dtype=torch.float64)
    name = "o" if "o" in values else "y"
    clip = values[name].clone()
    clip[3] = -1 if name == "o" else math.nan
    smc = msp.compile(net, particles=200, seed=1, proposal="bootstrap")
    state = smc.init()
    for t in range(clip.shape[0]):
        state = smc.step(state, {name: clip[t]})
    assert float(state.log_evidence) == float(smc.run({name: clip}).log_evidence)


def test_a_gaussian_block_with_an_observed_parent_runs_planned():
    """(Was: stays on the per-node engine.) The block pins ``y``'s slot (``tests/test_block_observed.py``)."""
    smc = msp.compile(autoregressive_emission(), particles=50)
    assert_planned(smc)
    assert smc.method == "optimal"   # what best_method picks here
