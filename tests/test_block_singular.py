"""An observed node of the Gaussian block with a singular covariance given the previous slice (issue 13).

``y_t = x_{t-1}`` with no noise: given the sampled previous slice the optimal proposal's predictive density is a
delta (``S = Q_yy = 0``), which almost no particle meets: both engines refuse it by name
(``block_plan.SingularObservation``; the per-node engine used to run into a collapse). Rao-Blackwellisation
carries ``x_{t-1}``'s covariance, so ``S = A P A^T + Q`` is regular: the planned block runs it (it used to fall
back to the per-node engine), held to the Kalman bank (over a static mode every particle's filter is exact: to
float32 round-off) and, in float64 where both engines draw the same numbers, to the per-node engine at 1e-9.
Where the carried covariance misses the coordinate too, both engines floor ``chol(S)``'s diagonal alike.
"""
from __future__ import annotations

import importlib

import numpy as np
import pytest
import torch
from test_one_engine import STREAMS, assert_planned

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.compiler.block_plan import SingularObservation
from motorsim_ppl.compiler.fused_plan import plan_program
from motorsim_ppl.inference.smc import SMCEngine
from motorsim_ppl.models import reaching
from motorsim_ppl.models.demonstrators import layout


def delayed_sensor_net():
    """A static mode ``m`` drifting ``x`` up or down; ``y_t = x_{t-1}`` exactly (``y_0 = x_0 + N(0, 0.2^2)``) and
    ``w_t = x_t + N(0, 0.3^2)``."""
    net = msp.DBN("delayed-sensor")
    net.node("m", msp.Discrete(2), init=cpd.Table([0.5, 0.5]), cpd=cpd.Persist())
    net.node("x", msp.Real(1), init=cpd.LinearGaussian([], np.zeros(1), 1.0),
             cpd=cpd.LinearGaussian([np.ones((1, 1))], np.array([[0.1], [-0.1]]), 0.1, given=["x[t-1]", "m"]))
    net.node("y", msp.Real(1), init=cpd.Gaussian(0.2, given=["x"]),
             cpd=cpd.LinearGaussian([np.ones((1, 1))], np.zeros(1), 0.0, given=["x[t-1]"]), observed=True)
    net.node("w", msp.Real(1), cpd=cpd.Gaussian(0.3, given=["x"]), observed=True)
    return net


def test_the_optimal_proposal_refuses_a_delta_density_on_both_engines():
    """(Was: ..._stays_on_the_per_node_engine, tests/test_block_configurations.py.)"""
    net = delayed_sensor_net()
    with pytest.raises(msp.ModelError, match="node 'y'.*singular covariance"):
        plan_program(net, 20, method="optimal")
    for backend in (None, "generic"):
        build = msp.compile_reference if backend == "generic" else msp.compile
        with pytest.raises(msp.ModelError, match="node 'y'.*rao_blackwellize=True"):
            build(net, particles=20, proposal="optimal")


def test_the_reference_engine_checks_the_observation_noise_without_planning_the_block(monkeypatch):
    """``compile_reference(proposal="optimal")`` asks ``block_plan.check_observation_noise`` (the block's ``Q`` at
    each configuration), which agrees with the planner's refusal: same error, same message, no kernels planned."""
    compile_module = importlib.import_module("motorsim_ppl.compiler.compile")
    planned_errors = {}
    nets = {"delayed": delayed_sensor_net, "known": known_offset_net,
            "regular": lambda: known_offset_net(singular=False), "reaching": lambda: reaching.build(layout(3))}
    for name, build in nets.items():
        try:
            plan_program(build(), 20, method="optimal")
        except SingularObservation as error:
            planned_errors[name] = str(error)
    assert sorted(planned_errors) == ["delayed", "known"]

    def no_planning(*args, **kwargs):
        raise AssertionError("the reference engine planned the kernels")

    monkeypatch.setattr(compile_module, "build_program", no_planning)
    for name, build in nets.items():
        if name in planned_errors:
            with pytest.raises(SingularObservation) as caught:
                msp.compile_reference(build(), particles=20, proposal="optimal")
            assert str(caught.value) == planned_errors[name]
        else:
            assert isinstance(msp.compile_reference(build(), particles=20, proposal="optimal").engine, SMCEngine)


def test_rao_blackwellisation_of_a_delayed_noiseless_sensor_runs_planned_and_matches_the_kalman_bank():
    observations = msp.simulate(delayed_sensor_net(), frames=15, seed=3, dtype=torch.float64)
    observations = {name: observations[name] for name in ("y", "w")}
    exact = msp.exact(delayed_sensor_net()).run(observations)
    smc = msp.compile(delayed_sensor_net(), particles=100, seed=0, rao_blackwellize=True)
    assert_planned(smc)
    result = smc.run({n: v.expand(STREAMS, *v.shape) for n, v in observations.items()})
    # Two static configurations, 50 particles each (stratified): every particle's Kalman filter is exact, so the
    # filter is the bank up to float32 round-off, in every stream.
    assert float((result.log_evidence - float(exact.log_evidence)).abs().max()) < 1e-5
    for statistic, reference in ((result.marginal("m"), exact.marginal("m")), (result.mean("x"), exact.mean("x")),
                                 (result.cov("x"), exact.cov("x"))):
        assert float((statistic - reference).abs().max()) < 1e-5
    planned = msp.compile(delayed_sensor_net(), particles=100, seed=0, rao_blackwellize=True, dtype=torch.float64)
    reference = msp.compile_reference(delayed_sensor_net(), particles=100, seed=0, rao_blackwellize=True,
                                      dtype=torch.float64)
    assert_planned(planned) and isinstance(reference.engine, SMCEngine)
    ours, theirs = planned.run(observations), reference.run(observations)
    assert abs(float(ours.log_evidence) - float(theirs.log_evidence)) < 1e-9
    for name, read in (("m", lambda r: r.marginal("m")), ("x", lambda r: r.mean("x")), ("P", lambda r: r.cov("x"))):
        assert float((read(ours) - read(theirs)).abs().max()) < 1e-9, name


def known_offset_net(scale=0.3, singular=True):
    """``y_t = k_{t-1}`` where ``k`` is known exactly (zero noise from a zero start): the carried covariance does not
    reach ``y`` either, so ``S`` is singular Rao-Blackwellised too (``singular=False``: ``y`` has noise 0.1).
    ``w_t = x_t + N(0, scale^2)``."""
    net = msp.DBN("known-offset")
    net.node("m", msp.Discrete(2), init=cpd.Table([0.5, 0.5]), cpd=cpd.Persist())
    net.node("k", msp.Real(1), init=cpd.LinearGaussian([], np.zeros(1), 0.0),
             cpd=cpd.LinearGaussian([np.ones((1, 1))], np.zeros(1), 0.0, given=["k[t-1]"]))
    net.node("x", msp.Real(1), init=cpd.LinearGaussian([], np.zeros(1), 1.0),
             cpd=cpd.LinearGaussian([np.ones((1, 1))], np.array([[0.1], [-0.1]]), 0.1, given=["x[t-1]", "m"]))
    net.node("y", msp.Real(1), init=cpd.Gaussian(0.2, given=["x"]),
             cpd=cpd.LinearGaussian([np.ones((1, 1))], np.zeros(1), 0.0 if singular else 0.1, given=["k[t-1]"]),
             observed=True)
    net.node("w", msp.Real(1), cpd=cpd.Gaussian(scale, given=["x"]), observed=True)
    return net


def test_a_singular_observation_that_the_carried_covariance_misses_is_floored_as_on_the_per_node_engine():
    """``chol(S)``'s diagonal floored at 1e-150 (``fused_block.floored``, the per-node engine's
    ``gaussian._DIAGONAL_FLOOR``): the same filter on both engines in float64, where an unfloored solve fails."""
    observations = msp.simulate(known_offset_net(), frames=8, seed=3, dtype=torch.float64)
    observations = {name: observations[name] for name in ("y", "w")}
    options = dict(particles=50, seed=0, rao_blackwellize=True, dtype=torch.float64)
    planned = msp.compile(known_offset_net(), **options)
    reference = msp.compile_reference(known_offset_net(), **options)
    assert_planned(planned)
    ours, theirs = planned.run(observations), reference.run(observations)
    assert abs(float(ours.log_evidence) - float(theirs.log_evidence)) < 1e-9 * abs(float(theirs.log_evidence))
    assert float((ours.marginal("m") - theirs.marginal("m")).abs().max()) < 1e-9
    assert float((ours.mean("x") - theirs.mean("x")).abs().max()) < 1e-9
