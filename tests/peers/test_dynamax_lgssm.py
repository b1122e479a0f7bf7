"""dynamax's input- and time-indexing LGSSM cases, against their closed forms (no JAX needed).

Source: probml/dynamax ``dynamax/linear_gaussian_ssm/inference_test_utils.py::make_timing_case``
(used by ``inference_test.py::test_inference_input_indexing``). A scalar model whose
parameters change every step and depend on the input ``u_t`` (``scale_t = u_t / 2``)::

    x_0 ~ N(0, 1);   x_t = s_t x_{t-1} + s_t u_t + s_t + N(0, s_t)   (t >= 1; Q_0 is never used)
    y_t = x_t + 0.5 u_t + N(0, 1),   u = (8, 2, 4),   y = (4, 4, 5)

Its expected filtered moments and marginal log-likelihood are exact fractions (innovations
0, 0, -13 with variances 2, 5/2, 27/5). Here the time-varying weights are indexed by a
discrete input ``k_t = t`` and the input ``u`` is a real input node; ``Q_0`` is set to 1e6
so that using it by mistake would show.
"""
import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl import cpd

DOUBLE = torch.float64


def timing_case(num_timesteps):
    inputs = np.array([[8.0], [2.0], [4.0]])[:num_timesteps]
    emissions = np.array([[4.0], [4.0], [5.0]])[:num_timesteps]
    if num_timesteps == 3:
        log_likelihood = -0.5 * (3 * np.log(2 * np.pi) + np.log(27) + 169 / (27 / 5))
    else:
        log_likelihood = -0.5 * np.log(4 * np.pi)
    expected = dict(filtered_means=np.array([0, 3, 146 / 27])[:num_timesteps, None],
                    filtered_covariances=np.array([1 / 2, 3 / 5, 22 / 27])[:num_timesteps, None, None],
                    marginal_loglik=log_likelihood)
    return inputs, emissions, expected


def timing_net(inputs):
    frames = len(inputs)
    scale = inputs / 2                                    # (T, 1)
    dynamics_cov = scale[:, :, None].copy()
    dynamics_cov[0] = 1e6                                 # dynamax puts NaN here: the first state has no transition
    net = msp.DBN("dynamax-timing")
    net.node("k", msp.Discrete(frames), input=True)
    net.node("u", msp.Real(1), input=True)
    net.node("x", msp.Real(1), init=cpd.LinearGaussian([], np.zeros(1), cov=np.eye(1)),
             cpd=cpd.LinearGaussian([scale[:, :, None], scale[:, :, None]], scale, cov=dynamics_cov,
                                    given=["x[t-1]", "u", "k"]))
    net.node("y", msp.Real(1), cpd=cpd.LinearGaussian([1.0, np.array([[0.5]])], np.zeros(1), cov=np.eye(1),
                                                      given=["x", "u"]), observed=True)
    return net


@pytest.mark.parametrize("num_timesteps", [1, 3])
def test_inference_input_indexing(num_timesteps):
    inputs, emissions, expected = timing_case(num_timesteps)
    obs = {"y": torch.tensor(emissions), "u": torch.tensor(inputs), "k": torch.arange(num_timesteps)}
    result = msp.exact(timing_net(inputs)).run(obs)
    np.testing.assert_allclose(result.mean("x").numpy(), expected["filtered_means"], rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(result.cov("x").numpy(), expected["filtered_covariances"], rtol=1e-8, atol=1e-12)
    assert abs(float(result.log_evidence) - expected["marginal_loglik"]) <= 1e-8 * abs(expected["marginal_loglik"])


@pytest.mark.parametrize("num_timesteps", [1, 3])
def test_rao_blackwellised_smc_is_exact_on_the_timing_case(num_timesteps):
    """No discrete latent: every particle carries the same Kalman filter, so SMC is exact too."""
    inputs, emissions, expected = timing_case(num_timesteps)
    obs = {"y": torch.tensor(emissions), "u": torch.tensor(inputs), "k": torch.arange(num_timesteps)}
    smc = msp.compile(timing_net(inputs), particles=4, seed=0, rao_blackwellize=True, dtype=DOUBLE)
    result = smc.run(obs)
    assert abs(float(result.log_evidence) - expected["marginal_loglik"]) <= 1e-8 * abs(expected["marginal_loglik"])
