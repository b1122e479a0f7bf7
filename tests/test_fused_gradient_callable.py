"""Parameters that require gradients with a CPD the kernels have no form for (``Fn``, a user's family), bootstrap.

The planned kernels draw such a node with the CPD's own ``sample``, its generator seeded by the node's uniform
(``compiler/fused_callable.py``). The run records that seed and the values; the replay
(``compiler/fused_replay.called_again``) calls ``sample`` again on the replayed, attached parents with a generator
so seeded, and checks it gives the run's values. The gradient through the draw is then what the per-node engine's
autograd sees through its own ``cpd.sample``: none for an ``Fn`` (a torch distribution's ``sample`` is detached,
so a Param inside a latent ``Fn`` gets no gradient on either engine), the pathwise one for a family whose ``sample``
is attached. Checked on a random walk ``x_t = x_{t-1} + N(0, q^2)`` seen through ``y_t = x_t + N(0, r^2)``, ``q`` and
``r`` fitted: the replay is the run (1e-9); the per-stream gradients agree in law with the per-node engine's
(two-sample t, independent seeds); never resampled, they sit within Monte Carlo error of the exact gradient (the
Kalman filter of the same walk, autograd through ``msp.exact``); where the draw is attached they are the central
finite difference of the run itself at the same seed (the same draws: 2.1e-9). A CPD that draws from another
generator than the one it is handed is a ``ModelError`` naming it. A replay that detaches the re-drawn values (the
run's values without their graph) gives ``q`` no gradient: off the per-node engine's law at |t| = 39, off the exact
gradient at |t| = inf and 2.59 off the finite differences (``PathwiseNormal``). An observed node of such a family
that another node reads takes its value, or where missing its ``sample`` called again; a replay that zeroes that
draw is caught by the check (a ``ModelError`` at the next missing frame, 0.12 off the run).
"""
from __future__ import annotations

import math

import pytest
import torch
from test_fused_gradient import K_SIGMA, two_sample_sigmas
from test_fused_gradient_inputs import flat_gradient

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.inference.fused import FusedEngine
from motorsim_ppl.inference.smc import SMCEngine
from motorsim_ppl.learning import Objective, demonstrations

STREAMS = 64


def walk(previous, q):
    return torch.distributions.Independent(torch.distributions.Normal(previous, q), 1)


def normal(x, r):
    return torch.distributions.Independent(torch.distributions.Normal(x, r), 1)


class PathwiseNormal(cpd.Fn):
    """A user's family whose ``sample`` is attached: ``loc + scale eps``, ``eps`` from the generator it is handed."""

    family = "PathwiseNormal"

    def sample(self, parents, generator, shape=()):
        dist = self._checked(self.distribution(parents), shape).base_dist
        eps = torch.randn(dist.loc.shape, generator=generator, dtype=dist.loc.dtype)
        return dist.loc + dist.scale * eps


class Careless(cpd.Fn):
    """A family that draws from torch's global generator instead of the one it is handed."""

    family = "Careless"

    def sample(self, parents, generator, shape=()):
        dist = self._checked(self.distribution(parents), shape).base_dist
        return dist.loc + dist.scale * torch.randn(dist.loc.shape, dtype=dist.loc.dtype)


def walk_net(family=cpd.Fn) -> msp.DBN:
    net = msp.DBN(f"walk-{family.family}")
    net.node("x", msp.Real(1), init=cpd.LinearGaussian([], [0.0], 1.0),
             cpd=family(walk, given=["x[t-1]"], params={"q": msp.Param(0.3, positive=True)}))
    net.node("y", msp.Real(1), cpd=cpd.Gaussian(msp.Param(0.5, positive=True), given=["x"]), observed=True)
    return net


def fed_back_net() -> msp.DBN:
    """``y`` (a ``PathwiseNormal``) observed and read by ``x_t = 0.6 x_{t-1} + 0.3 y_{t-1} + N(0, q^2)``: where ``y``
    is missing its value is its CPD's draw, which the replay writes again."""
    net = msp.DBN("fed-back-callable")
    net.node("x", msp.Real(1), init=cpd.LinearGaussian([], [0.0], 1.0),
             cpd=cpd.LinearGaussian([[[0.6]], [[0.3]]], [0.0], msp.Param(0.3, positive=True),
                                    given=["x[t-1]", "y[t-1]"]))
    net.node("y", msp.Real(1), cpd=PathwiseNormal(normal, given=["x"], params={"r": msp.Param(0.5, positive=True)}),
             observed=True)
    return net


def linear_walk_net() -> msp.DBN:
    """The same walk as a Kalman filter: ``msp.exact``'s evidence and its gradient."""
    net = msp.DBN("walk-linear")
    net.node("x", msp.Real(1), init=cpd.LinearGaussian([], [0.0], 1.0),
             cpd=cpd.LinearGaussian([[[1.0]]], [0.0], msp.Param(0.3, positive=True), given=["x[t-1]"]))
    net.node("y", msp.Real(1), cpd=cpd.Gaussian(msp.Param(0.5, positive=True), given=["x"]), observed=True)
    return net


def clip(frames=12) -> torch.Tensor:
    y = msp.simulate(linear_walk_net(), frames=frames, seed=3, dtype=torch.float64)["y"].clone()
    return y


def attached(net: msp.DBN, y: torch.Tensor):
    objective = Objective(net, demonstrations(net, {"y": y.unsqueeze(0)}), "smc")
    theta = {n: t.clone().requires_grad_() for n, t in objective.initial().items()}
    return objective.network(theta), list(theta.values())


def gradients(evidence: torch.Tensor, leaves: list) -> torch.Tensor:
    """``(B, parameters)``; a parameter the evidence does not depend on has gradient 0 (autograd: ``None``)."""
    rows = []
    for b in range(evidence.shape[0]):
        grads = torch.autograd.grad(evidence[b], leaves, retain_graph=True, allow_unused=True)
        rows.append(torch.stack([torch.zeros((), dtype=torch.float64) if g is None else g for g in grads]))
    return torch.stack(rows)


FAMILIES = [cpd.Fn, PathwiseNormal]


@pytest.mark.parametrize("family", FAMILIES)
def test_a_fitted_walk_without_a_planned_form_runs_planned_and_the_replay_is_the_run(family):
    y = clip()
    y[4] = math.nan
    for options in ({}, {"qmc": True}):
        net, leaves = attached(walk_net(family), y)
        smc = msp.compile(net, particles=64, seed=0, dtype=torch.float64, proposal="bootstrap", **options)
        assert isinstance(smc.engine, FusedEngine) and "per-node" not in repr(smc), options
        result = smc.run({"y": y.expand(4, *y.shape)})
        detached = msp.compile(walk_net(family), particles=64, seed=0, dtype=torch.float64, proposal="bootstrap",
                               **options).run({"y": y.expand(4, *y.shape)})
        torch.testing.assert_close(result.log_evidence.detach(), detached.log_evidence, rtol=0, atol=1e-9)
        q, r = gradients(result.log_evidence, leaves).T
        assert bool(r.abs().min() > 0) and bool(torch.isfinite(r).all())
        # An Fn's draw carries no gradient (nor on the per-node engine); an attached sample does.
        assert bool((q == 0).all()) if family is cpd.Fn else bool((q.abs() > 0).all() and torch.isfinite(q).all())
    with pytest.raises(msp.ModelError, match="differentiate whole runs"):
        smc.step(smc.init(), {"y": y[0]})


def test_float32_runs_replay_too():
    y = clip()
    net, leaves = attached(walk_net(PathwiseNormal), y)
    result = msp.compile(net, particles=64, seed=0, proposal="bootstrap").run({"y": y.expand(4, *y.shape)})
    detached = msp.compile(walk_net(PathwiseNormal), particles=64, seed=0, proposal="bootstrap").run(
        {"y": y.expand(4, *y.shape)})
    torch.testing.assert_close(result.log_evidence.detach(), detached.log_evidence, rtol=0, atol=1e-4)
    assert bool(torch.isfinite(gradients(result.log_evidence, leaves)).all())


def test_a_sample_that_ignores_its_generator_is_an_error_naming_the_node():
    y = clip()
    net, _ = attached(walk_net(Careless), y)
    smc = msp.compile(net, particles=16, seed=0, dtype=torch.float64, proposal="bootstrap")
    with pytest.raises(msp.ModelError, match="node 'x' \\(Careless\\) at frame 1: .*generator"):
        smc.run({"y": y})


def test_an_observed_node_without_a_planned_form_read_by_another_is_drawn_again_where_missing():
    y = msp.simulate(fed_back_net(), frames=12, seed=3, dtype=torch.float64)["y"].clone()
    y[4] = math.nan
    y[8] = math.nan
    net, leaves = attached(fed_back_net(), y)
    smc = msp.compile(net, particles=64, seed=0, dtype=torch.float64, proposal="bootstrap")
    assert isinstance(smc.engine, FusedEngine) and "per-node" not in repr(smc)
    result = smc.run({"y": y.expand(4, *y.shape)})
    detached = msp.compile(fed_back_net(), particles=64, seed=0, dtype=torch.float64, proposal="bootstrap").run(
        {"y": y.expand(4, *y.shape)})
    torch.testing.assert_close(result.log_evidence.detach(), detached.log_evidence, rtol=0, atol=1e-9)
    per_stream = {}
    for build, seed in ((msp.compile, 0), (msp.compile_reference, 1)):
        net, leaves = attached(fed_back_net(), y)
        smc = build(net, particles=64, seed=seed, dtype=torch.float64, proposal="bootstrap")
        per_stream[build] = gradients(smc.run({"y": y.expand(STREAMS, *y.shape)}).log_evidence, leaves)
    sigmas = two_sample_sigmas(per_stream[msp.compile], per_stream[msp.compile_reference])
    assert bool((sigmas < K_SIGMA).all()), sigmas


@pytest.mark.parametrize("family", FAMILIES)
def test_gradients_agree_in_law_with_the_per_node_engine(family):
    y = clip()
    per_stream = {}
    for build, seed in ((msp.compile, 0), (msp.compile_reference, 1)):
        net, leaves = attached(walk_net(family), y)
        smc = build(net, particles=64, seed=seed, dtype=torch.float64, proposal="bootstrap")
        assert isinstance(smc.engine, SMCEngine if build is msp.compile_reference else FusedEngine)
        per_stream[build] = gradients(smc.run({"y": y.expand(STREAMS, *y.shape)}).log_evidence, leaves)
    planned, reference = per_stream[msp.compile], per_stream[msp.compile_reference]
    if family is cpd.Fn:   # q: no gradient on either engine
        assert bool((planned[:, 0] == 0).all() and (reference[:, 0] == 0).all())
        planned, reference = planned[:, 1:], reference[:, 1:]
    sigmas = two_sample_sigmas(planned, reference)
    assert bool((sigmas < K_SIGMA).all()), (sigmas, planned.mean(0), reference.mean(0))


def exact_gradient(y: torch.Tensor) -> torch.Tensor:
    """``d log p(y) / d (q, r)`` in the unconstrained parameters, autograd through the Kalman filter."""
    net, leaves = attached(linear_walk_net(), y)
    evidence = msp.exact(net).run({"y": y}).log_evidence
    return flat_gradient(evidence.sum(), leaves)


def test_never_resampled_the_pathwise_gradients_match_the_exact_gradient():
    """Particles from the prior, never resampled (``ess_threshold=0``): the pathwise gradient of ``log Z_hat`` is
    consistent for that of ``log Z``; an ``Fn``'s walk gives ``r``'s (``q``'s is dropped on both engines)."""
    y = clip(frames=5)
    exact = exact_gradient(y)
    for family, coordinates in ((PathwiseNormal, [0, 1]), (cpd.Fn, [1])):
        net, leaves = attached(walk_net(family), y)
        smc = msp.compile(net, particles=200, seed=0, dtype=torch.float64, proposal="bootstrap", ess_threshold=0.0)
        assert isinstance(smc.engine, FusedEngine)
        per_stream = gradients(smc.run({"y": y.expand(24, *y.shape)}).log_evidence, leaves)[:, coordinates]
        sigmas = (per_stream.mean(0) - exact[coordinates]).abs() / (per_stream.std(0) / math.sqrt(24))
        assert bool((sigmas < K_SIGMA).all()), (family.family, sigmas, per_stream.mean(0), exact)


def test_the_replayed_gradient_is_the_finite_difference_of_the_run_where_the_draw_is_attached():
    """The same seed at theta +- h draws the same numbers (the family's generator is seeded by the node's uniform):
    where no resampling index moves, the run's log-evidence is smooth in theta and its central difference is the
    pathwise gradient, which the replay gives for ``PathwiseNormal``. For an ``Fn`` the run's values still move with
    ``q`` (its ``sample`` is ``loc + q eps`` in value), but neither engine differentiates through it: only ``r``
    matches there."""
    y = clip()
    options = dict(particles=64, seed=0, dtype=torch.float64, proposal="bootstrap")
    for family, coordinates in ((PathwiseNormal, [0, 1]), (cpd.Fn, [1])):
        net, leaves = attached(walk_net(family), y)
        replayed = gradients(msp.compile(net, **options).run({"y": y.expand(8, *y.shape)}).log_evidence, leaves)
        objective = Objective(walk_net(family), demonstrations(walk_net(family), {"y": y.unsqueeze(0)}), "smc")
        theta = objective.initial()
        columns = []
        for name in theta:
            ends = [msp.compile(objective.network({**theta, name: theta[name] + h}), **options).run(
                {"y": y.expand(8, *y.shape)}).log_evidence for h in (1e-6, -1e-6)]
            columns.append((ends[0] - ends[1]) / 2e-6)
        differences = torch.stack(columns, 1)
        torch.testing.assert_close(replayed[:, coordinates], differences[:, coordinates], rtol=0, atol=1e-6)
