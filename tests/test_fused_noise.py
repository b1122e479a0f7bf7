"""Bootstrap kernels for noise whose factor differs across discrete parent values, and for observed coordinates
without noise (``compiler/fused_noise.py``; issue 13).

Both used to fall back to the per-node engine. Each test checks that the planned engine runs the model and holds
its answer to an exact one within Monte Carlo error (``B`` streams of one clip, one statistic per stream,
``|mean| <= 4 sd / sqrt(B)`` at a fixed seed, as in ``test_one_engine.py``): the Kalman bank for a full covariance
per value of a static mode, an enumerated forward filter for a point-mass coordinate. A singular declared ``cov=``
of an observed node has no density on either engine: both raise the same ``ModelError`` when they weigh by it.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from test_one_engine import STREAMS, assert_planned, bias_sigmas

import motorsim_ppl as msp
from motorsim_ppl import cpd

K_SIGMA = 4.0
Q = np.array([[0.02, 0.012], [0.012, 0.03]])
R = np.array([[[0.09, 0.06], [0.06, 0.09]], [[0.09, -0.06], [-0.06, 0.09]]])   # per value of m


def per_value_factor_net():
    """A static mode ``m`` choosing the process covariance (``Q`` or ``6 Q``) and the observation covariance
    (correlated one way or the other): both nodes' factors differ across ``m`` (exact: a Kalman bank)."""
    net = msp.DBN("per-value-factors")
    net.node("m", msp.Discrete(2), init=cpd.Table([0.5, 0.5]), cpd=cpd.Persist())
    net.node("x", msp.Real(2), init=cpd.LinearGaussian([], np.zeros(2), 1.0),
             cpd=cpd.LinearGaussian([np.eye(2)], np.zeros((2, 2)), cov=np.stack([Q, 6 * Q]), given=["x[t-1]", "m"]))
    net.node("y", msp.Real(2), cpd=cpd.LinearGaussian([np.eye(2)], np.zeros((2, 2)), cov=R, given=["x", "m"]),
             observed=True)
    return net


def test_per_value_noise_factors_with_the_bootstrap_run_planned_and_match_the_exact_bank():
    """(Was: ..._stay_on_the_per_node_engine, tests/test_one_engine.py.) Each particle draws and weighs with its
    configuration's factor; a frame with one coordinate missing weighs the other under its configuration's
    covariance restricted to it."""
    y = msp.simulate(per_value_factor_net(), frames=15, seed=5, dtype=torch.float64)["y"].clone()
    y[4, 1] = math.nan
    y[7] = math.nan
    exact = msp.exact(per_value_factor_net()).run({"y": y})
    smc = msp.compile(per_value_factor_net(), particles=2000, seed=0, proposal="bootstrap")
    assert_planned(smc)
    result = smc.run({"y": y.expand(STREAMS, *y.shape)})
    assert bias_sigmas(result.log_evidence - float(exact.log_evidence)) < K_SIGMA
    for k in range(2):
        assert bias_sigmas((result.marginal("m")[..., k] - exact.marginal("m")[:, k]).sum(1)) < K_SIGMA, k
    for frame in (4, 14):
        for coordinate in range(2):
            error = result.mean("x")[:, frame, coordinate] - exact.mean("x")[frame, coordinate]
            assert bias_sigmas(error) < K_SIGMA, (frame, coordinate)


# -- observed coordinates without noise: point masses --------------------------------------------------------------
BIAS = np.array([[0.5, 0.0], [-0.5, 0.3], [0.2, -0.4]])
SCALE = np.array([[0.0, 0.5], [0.0, 0.4], [0.3, 0.5]])   # coordinate 0 exact in modes 0 and 1
PRIOR, STAY = np.array([0.5, 0.3, 0.2]), 0.85


def point_mass_net():
    """A switching mode ``m`` seen through ``z = bias[m] + N(0, diag(scale[m]^2))``, where ``scale=0`` makes
    coordinate 0 of modes 0 and 1 a point mass: a value equal to ``bias[m, 0]`` names the mode among them."""
    net = msp.DBN("point-mass")
    net.node("m", msp.Discrete(3), init=cpd.Table(PRIOR), cpd=cpd.Sticky(STAY))
    net.node("z", msp.Real(2), cpd=cpd.LinearGaussian([], BIAS, SCALE, given=["m"]), observed=True)
    return net


def point_mass_filter(z: np.ndarray) -> tuple[float, np.ndarray]:
    """The enumerated forward filter: ``(log evidence, p(m_t | z_0:t) (T, 3))``, a zero-scale coordinate adding 0
    where the (float32) value equals the (float32) mean, ``-inf`` elsewhere, a missing (NaN) one nothing."""
    z, bias = torch.tensor(z).float().double().numpy(), torch.tensor(BIAS).float().double().numpy()
    transition = STAY * np.eye(3) + (1 - STAY) * PRIOR[None]
    log_prior, log_evidence, posteriors = np.log(PRIOR), 0.0, []
    for t in range(len(z)):
        if t:
            log_prior = np.log(np.exp(log_prior) @ transition)
        log_joint = log_prior.copy()
        for k in range(3):
            for d in np.flatnonzero(~np.isnan(z[t])):
                residual, scale = z[t, d] - bias[k, d], SCALE[k, d]
                log_joint[k] += (0.0 if residual == 0 else -np.inf) if scale == 0 else \
                    -0.5 * (residual / scale) ** 2 - np.log(scale) - 0.5 * np.log(2 * np.pi)
        increment = np.logaddexp.reduce(log_joint)
        log_evidence, log_prior = log_evidence + increment, log_joint - increment
        posteriors.append(np.exp(log_prior))
    return log_evidence, np.array(posteriors)


def test_a_zero_scale_observed_coordinate_weighs_as_a_point_mass_on_the_planned_kernels():
    """(Was: per-node.) The planned density of a ``scale=0`` coordinate is the per-node engine's
    (``noise.diagonal_log_prob``): 0 at the mean, ``-inf`` elsewhere. A frame with the point-mass coordinate
    missing and the other present weighs the other alone (the per-node engine refuses that frame: its
    distribution has no per-coordinate marginal)."""
    z = msp.simulate(point_mass_net(), frames=20, seed=1, dtype=torch.float64)["z"].clone()
    complete = z.clone()
    z[3, 1] = math.nan
    z[5, 0] = math.nan
    z[9] = math.nan
    z[12, 0] = math.nan
    for observations in (complete, z):
        log_evidence, posterior = point_mass_filter(observations.numpy())
        smc = msp.compile(point_mass_net(), particles=1000, seed=0, proposal="bootstrap")
        assert_planned(smc)
        result = smc.run({"z": observations.expand(STREAMS, *observations.shape)})
        assert bias_sigmas(result.log_evidence - log_evidence) < K_SIGMA
        for k in range(3):
            error = (result.marginal("m")[..., k] - torch.from_numpy(posterior[:, k])).sum(1)
            # (A mode the point masses rule out on every frame: zero in every stream, as exactly.)
            assert float(error.abs().max()) < 1e-12 or bias_sigmas(error) < K_SIGMA, k
    with pytest.raises(msp.ModelError, match="no torch distribution"):
        msp.compile_reference(point_mass_net(), particles=50, proposal="bootstrap").run({"z": z})


@pytest.mark.parametrize("per_value", [False, True])
def test_a_singular_declared_observation_covariance_raises_on_both_engines(per_value):
    """(Was: per-node.) ``cov=`` singular (in every configuration, or in one of two) has no density: the planned
    engine is chosen and raises the per-node engine's ``ModelError`` where it would weigh by it."""
    singular = np.array([[1.0, 1.0], [1.0, 1.0]])
    net = msp.DBN("singular-observation")
    net.node("m", msp.Discrete(2), init=cpd.Table([0.5, 0.5]), cpd=cpd.Persist())
    net.node("x", msp.Real(2), init=cpd.LinearGaussian([], np.zeros(2), 1.0))
    cov = np.stack([np.eye(2), singular]) if per_value else singular
    net.node("z", msp.Real(2), cpd=cpd.LinearGaussian([np.eye(2)], np.zeros((2, 2)), cov=cov, given=["x", "m"]),
             observed=True)
    z = torch.zeros(3, 2, dtype=torch.float64)
    for backend in (None, "generic"):
        build = msp.compile_reference if backend == "generic" else msp.compile
        smc = build(net, particles=50, proposal="bootstrap")
        if backend is None:
            assert_planned(smc)
        with pytest.raises(msp.ModelError, match="'z': its noise covariance is singular"):
            smc.run({"z": z})
