"""Parameters that require gradients with an observed node that another node reads, bootstrap, planned.

``tests/test_fused_observed.py``'s two models with fitted Params: an HMM whose transition reads the previous
observation (the emission table fitted), and a real chain observed through an autoregressive emission (the feedback
weight and the state noise fitted), with frames of ``y`` missing, where the node's value is drawn from its CPD. The
replay (``compiler/fused_replay.BootstrapReplay``) gives the node its observed value, or the run's draw written again
pathwise where missing, as the per-node engine does. Checked: the replay is the run (1e-9), and the per-stream
gradients agree in law with the per-node engine's (two-sample t, independent seeds). A replay that reads the
observation where it is missing (zeros) is off the run by 1.2 nats and off the per-node engine's law at |t| = 13.4
(the autoregressive chain; the HMM's discrete draws are the run's recorded ones either way).
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from test_fused_gradient import assert_same_law, flat_per_stream_gradients, gradients_on_both_engines

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.inference.fused import FusedEngine
from motorsim_ppl.learning import Objective, demonstrations

STREAMS = 64


def feedback_hmm() -> msp.DBN:
    net = msp.DBN("observation-feedback")
    after = np.array([[[0.8, 0.1, 0.1], [0.2, 0.7, 0.1]], [[0.15, 0.7, 0.15], [0.1, 0.2, 0.7]],
                      [[0.1, 0.2, 0.7], [0.6, 0.2, 0.2]]])
    net.node("h", msp.Discrete(3), init=cpd.Table([0.5, 0.3, 0.2]), cpd=cpd.Table(after, given=["h[t-1]", "o[t-1]"]))
    net.node("o", msp.Discrete(2), cpd=cpd.Table(msp.Param(np.array([[0.8, 0.2], [0.4, 0.6], [0.1, 0.9]])),
                                                 given=["h"]), observed=True)
    return net


def autoregressive_emission() -> msp.DBN:
    net = msp.DBN("autoregressive-emission")
    net.node("x", msp.Real(1), init=cpd.LinearGaussian([], [0.0], 1.0),
             cpd=cpd.LinearGaussian([[[0.9]]], [0.0], msp.Param(0.3, positive=True), given=["x[t-1]"]))
    net.node("y", msp.Real(1), init=cpd.Gaussian(0.5, given=["x"]),
             cpd=cpd.LinearGaussian([[[1.0]], msp.Param(np.array([[0.5]]))], [0.0], 0.5, given=["x", "y[t-1]"]),
             observed=True)
    return net


def observations(name: str) -> dict:
    if name == "hmm":
        o = msp.simulate(feedback_hmm(), frames=15, seed=3)["o"].clone()
        o[5] = -1
        return {"o": o}
    y = msp.simulate(autoregressive_emission(), frames=15, seed=3, dtype=torch.float64)["y"].clone()
    y[4] = math.nan
    y[9] = math.nan
    return {"y": y}


MODELS = {"hmm": feedback_hmm, "autoregressive": autoregressive_emission}


def attached(name: str, data: dict):
    net = MODELS[name]()
    objective = Objective(net, demonstrations(net, data), "smc")
    theta = {n: t.clone().requires_grad_() for n, t in objective.initial().items()}
    return objective.network(theta), list(theta.values())



def batched(data: dict, streams: int) -> dict:
    return {n: v.expand(streams, *v.shape) for n, v in data.items()}


@pytest.mark.parametrize("name", MODELS)
def test_the_replay_is_the_run(name):
    data = observations(name)
    net, leaves = attached(name, data)
    smc = msp.compile(net, particles=64, seed=0, dtype=torch.float64, proposal="bootstrap")
    assert isinstance(smc.engine, FusedEngine) and "per-node" not in repr(smc)
    result = smc.run(batched(data, 4))
    detached = msp.compile(MODELS[name](), particles=64, seed=0, dtype=torch.float64, proposal="bootstrap").run(
        batched(data, 4))
    torch.testing.assert_close(result.log_evidence_increments.detach(), detached.log_evidence_increments, rtol=0,
                               atol=1e-9)
    gradient = flat_per_stream_gradients(result.log_evidence.sum().reshape(1), leaves)
    assert bool(torch.isfinite(gradient).all()) and float(gradient.abs().max()) > 0


@pytest.mark.parametrize("name", MODELS)
def test_gradients_agree_in_law_with_the_per_node_engine(name):
    data = observations(name)
    planned, reference = gradients_on_both_engines(
        lambda: attached(name, data), batched(data, STREAMS), proposal="bootstrap")
    assert_same_law(planned, reference)
