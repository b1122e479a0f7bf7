"""Parameters that require gradients with an observed discrete node that reads a real node, optimal proposal, planned.

A cue of the state's sign: ``c_t ~ Categorical(logits = [0, a x_{t-1}])`` (an ``Fn``), beside ``y_t = x_t + e`` and
``x_t = 0.9 x_{t-1} + e``; the cue's ``a`` and both noise scales fitted. The optimal proposal weighs the cue by its
density at the sampled ``x_{t-1}``: the engine's buffer holds the block's draw there, and the replay reads the draw it
writes again pathwise (``fused_gradient.real_values`` into ``BootstrapReplay(discrete_only=True)``), so the gradient
reaches the noise scales through the cue too, as on the per-node engine. A second chain is driven by a real input ``u``,
which the cue reads too (at ``[t]``: the replay gives it the frame's value). (Rao-Blackwellisation, which would
integrate ``x``, refuses a discrete node reading a real one on both engines, ``planning.rao_blackwell_reason``; the
optimal proposal refuses one reading ``x`` at ``[t]``.) Checked: the replay is the run (1e-9, frames missing); the
per-stream gradients agree in law with the per-node engine's (two-sample t, independent seeds: the engines draw
other numbers); never resampled, they match the gradient of the exact evidence (no exact engine takes an ``Fn``: a
grid filter on ``x``, held to ``msp.exact`` without the cue) within Monte Carlo error. A replay that reads the cue's
parent without its pathwise gradient (detached) gives the run's value but is off the per-node engine's law at
|t| = 11.5 and off the exact gradient at |t| = 18.7; one that reads ``x_t`` for ``x_{t-1}`` is 0.29 nats off the run.
"""
from __future__ import annotations

import math

import pytest
import torch
from test_fused_gradient import K_SIGMA, assert_same_law, gradients_on_both_engines
from test_fused_gradient_inputs import batched, flat_gradient, per_stream_gradients
from test_fused_gradient_observed_parents import attached

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.inference.fused import FusedEngine

STREAMS = 32
AR = 0.9


def sign_cue(x, a):
    logit = a * x[..., 0]
    return torch.distributions.Categorical(logits=torch.stack([torch.zeros_like(logit), logit], -1))


def cued_chain(fitted: bool = False, cue: bool = True) -> msp.DBN:
    def param(value, **options):
        return msp.Param(value, **options) if fitted else value

    net = msp.DBN("cue-of-the-state")
    net.node("x", msp.Real(1), init=cpd.LinearGaussian([], [0.0], 1.0),
             cpd=cpd.LinearGaussian([[[AR]]], [0.0], param(0.3, positive=True), given=["x[t-1]"]))
    net.node("y", msp.Real(1), cpd=cpd.Gaussian(param(0.5, positive=True), given=["x"]), observed=True)
    if cue:
        net.node("c", msp.Discrete(2), cpd=cpd.Fn(sign_cue, given=["x[t-1]"], params={"a": param(2.0)}),
                 observed=True)
    return net


def observations(frames: int = 12) -> dict:
    values = msp.simulate(cued_chain(), frames, seed=3, dtype=torch.float64)
    y, c = values["y"].clone(), values["c"].clone()   # (c has no slice-0 CPD: missing at frame 0)
    y[4], c[6] = math.nan, -1
    return {"y": y, "c": c}


def input_cued_chain(fitted: bool = False) -> msp.DBN:
    """The chain driven by a real input ``u_t`` (``x_t = 0.9 x_{t-1} + 0.5 u_t + e``) and cued by
    ``logits = [0, a (x_{t-1} + u_t)]`` (at slice 0, ``a u_0`` with ``a`` fixed at 2)."""
    net = msp.DBN("cue-of-an-input")
    net.node("u", msp.Real(1), input=True)
    net.node("x", msp.Real(1), init=cpd.LinearGaussian([], [0.0], 1.0),
             cpd=cpd.LinearGaussian([[[AR]], [[0.5]]], [0.0], msp.Param(0.3, positive=True) if fitted else 0.3,
                                    given=["x[t-1]", "u"]))
    net.node("y", msp.Real(1), cpd=cpd.Gaussian(0.5, given=["x"]), observed=True)
    net.node("c", msp.Discrete(2), init=cpd.Fn(sign_cue, given=["u"], params={"a": 2.0}),
             cpd=cpd.Fn(lambda x, u, a: sign_cue(x + u, a), given=["x[t-1]", "u"],
                        params={"a": msp.Param(2.0) if fitted else 2.0}), observed=True)
    return net


def input_observations() -> dict:
    u = torch.randn(12, 1, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    values = msp.simulate(input_cued_chain(), 12, seed=3, dtype=torch.float64, inputs={"u": u})
    c = values["c"].clone()
    c[5] = -1
    return {"y": values["y"], "c": c, "u": u}


MODELS = {"state": (cued_chain, observations), "input": (input_cued_chain, input_observations)}


def grid_log_evidence(net: msp.DBN, data: dict, points: int = 1601, half_width: float = 8.0) -> torch.Tensor:
    """``log p(data)`` by a forward filter on a grid over ``x`` (trapezoid-free Riemann sums: the densities are
    smooth and vanish at the ends), differentiable in the network's attached Params."""
    grid = torch.linspace(-half_width, half_width, points, dtype=torch.float64)
    step = float(grid[1] - grid[0])
    state, sensor = net.nodes["x"].cpd.scale.reshape(()), net.nodes["y"].cpd.scale.reshape(())
    normal = torch.distributions.Normal
    move = normal(AR * grid[None, :], state).log_prob(grid[:, None]).exp() * step        # (to, from)
    density, log_evidence = normal(0.0, 1.0).log_prob(grid).exp(), torch.zeros((), dtype=torch.float64)
    for t in range(data["y"].shape[0]):
        if t:
            if "c" in data and int(data["c"][t]) >= 0:
                cue = net.nodes["c"].cpd.distribution([grid[:, None]])
                density = density * cue.log_prob(data["c"][t].expand(points)).exp()
            density = move @ density
        if not math.isnan(float(data["y"][t, 0])):
            density = density * normal(grid, sensor).log_prob(data["y"][t, 0]).exp()
        mass = density.sum() * step
        log_evidence, density = log_evidence + torch.log(mass), density / mass
    return log_evidence


def test_the_grid_filter_is_the_kalman_filter_without_the_cue():
    data = observations()
    net = cued_chain(cue=False)
    exact = float(msp.exact(net).run({"y": data["y"]}).log_evidence)
    assert abs(float(grid_log_evidence(net, {"y": data["y"]})) - exact) < 1e-9


@pytest.mark.parametrize("model, qmc", [("state", None), ("state", False), ("input", None)])
def test_the_replay_is_the_run(model, qmc):
    declare, read = MODELS[model]
    data = read()
    net, leaves = attached(declare(fitted=True), data)
    smc = msp.compile(net, particles=64, seed=0, dtype=torch.float64, qmc=qmc)
    assert isinstance(smc.engine, FusedEngine) and "per-node" not in repr(smc) and smc.method == "optimal"
    result = smc.run(batched(data, 4))
    detached = msp.compile(declare(), particles=64, seed=0, dtype=torch.float64, qmc=qmc).run(batched(data, 4))
    torch.testing.assert_close(result.log_evidence_increments.detach(), detached.log_evidence_increments, rtol=0,
                               atol=1e-9)
    gradient = flat_gradient(result.log_evidence.sum(), leaves)
    assert bool(torch.isfinite(gradient).all()) and bool((gradient.abs() > 0).all())


@pytest.mark.parametrize("model", MODELS)
def test_gradients_agree_in_law_with_the_per_node_engine(model):
    declare, read = MODELS[model]
    data = read()
    planned, reference = gradients_on_both_engines(
        lambda: attached(declare(fitted=True), data), batched(data, STREAMS), proposal="optimal")
    assert_same_law(planned, reference)


def test_gradients_never_resampled_match_the_exact_gradient():
    data = observations(frames=8)
    net, leaves = attached(cued_chain(fitted=True), data)
    smc = msp.compile(net, particles=200, seed=0, dtype=torch.float64, proposal="optimal", ess_threshold=0.0)
    gradients = per_stream_gradients(smc.run(batched(data, STREAMS)).log_evidence, leaves)
    exact_net, exact_leaves = attached(cued_chain(fitted=True), data)
    exact = flat_gradient(grid_log_evidence(exact_net, data), exact_leaves)
    assert float(exact.abs().min()) > 1e-2   # (the cue's gain among them)
    sigmas = (gradients.mean(0) - exact).abs() / (gradients.std(0) / math.sqrt(STREAMS))
    assert bool((sigmas < K_SIGMA).all()), (sigmas, gradients.mean(0), exact)
