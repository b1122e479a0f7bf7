"""Pyro's GaussianHMM log-density tests, declared as motorsim-ppl DBNs with full covariances.

Source: pyro-ppl/pyro ``tests/distributions/test_hmm.py::test_gaussian_hmm_log_prob``
(random time-varying models from ``tests/ops/gaussian.py::random_mvn``). Pyro's
generative model::

    z_{-1} ~ init;   z_t = z_{t-1} @ trans_mat[t] + trans_dist[t];   x_t = z_t @ obs_mat[t] + obs_dist[t]

Here every parameter is indexed by a discrete *input* ``k_t = t`` (a time index
supplied with the data), the noises are declared with ``cov=`` directly, and slice 0
is ``z_0 ~ N(m_init @ A_0 + b_0, A_0^T P_init A_0 + Q_0)`` (the first transition applied
to Pyro's initial state). Pyro's ``GaussianHMM.log_prob`` and ``.filter`` are the
references; both run in float64 here.
"""
import itertools

import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl import cpd

dist = pytest.importorskip("pyro.distributions")
DOUBLE = torch.float64


def random_mvn(generator, batch_shape, dim):
    """Pyro's ``random_mvn``: ``loc ~ N(0, I)``, ``cov = W W^T`` with ``W`` ``(dim, 2 dim)`` standard normal."""
    loc = torch.randn(batch_shape + (dim,), generator=generator, dtype=DOUBLE)
    factor = torch.randn(batch_shape + (dim, 2 * dim), generator=generator, dtype=DOUBLE)
    return dist.MultivariateNormal(loc, factor @ factor.transpose(-1, -2))


def pyro_case(seed, num_steps, hidden_dim, obs_dim):
    generator = torch.Generator().manual_seed(seed)
    init = random_mvn(generator, (), hidden_dim)
    trans_mat = torch.randn(num_steps, hidden_dim, hidden_dim, generator=generator, dtype=DOUBLE)
    trans = random_mvn(generator, (num_steps,), hidden_dim)
    obs_mat = torch.randn(num_steps, hidden_dim, obs_dim, generator=generator, dtype=DOUBLE)
    obs = random_mvn(generator, (num_steps,), obs_dim)
    hmm = dist.GaussianHMM(init, trans_mat, trans, obs_mat, obs)
    data = obs.loc + torch.randn(num_steps, obs_dim, generator=generator, dtype=DOUBLE)   # seeded, unlike .sample()
    return hmm, (init, trans_mat, trans, obs_mat, obs), data


def as_dbn(init, trans_mat, trans, obs_mat, obs):
    """The same model as a DBN: row-vector matrices transposed, parameters indexed by the input ``k``."""
    num_steps, hidden_dim = trans.loc.shape
    A0 = trans_mat[0]
    net = msp.DBN("pyro-gaussian-hmm")
    net.node("k", msp.Discrete(num_steps), input=True)
    net.node("z", msp.Real(hidden_dim),
             init=cpd.LinearGaussian([], init.loc @ A0 + trans.loc[0],
                                     cov=A0.T @ init.covariance_matrix @ A0 + trans.covariance_matrix[0]),
             cpd=cpd.LinearGaussian([trans_mat.transpose(-1, -2)], trans.loc, cov=trans.covariance_matrix,
                                    given=["z[t-1]", "k"]))
    net.node("x", msp.Real(obs.loc.shape[-1]),
             cpd=cpd.LinearGaussian([obs_mat.transpose(-1, -2)], obs.loc, cov=obs.covariance_matrix, given=["z", "k"]),
             observed=True)
    return net


CASES = list(itertools.product([1, 2, 3, 4, 6], [1, 2, 3], [1, 2, 3]))   # 45 models: steps x hidden x obs dims


@pytest.mark.parametrize("num_steps, hidden_dim, obs_dim", CASES)
def test_gaussian_hmm_log_prob_and_filter(num_steps, hidden_dim, obs_dim):
    seed = 100 * num_steps + 10 * hidden_dim + obs_dim
    hmm, params, data = pyro_case(seed, num_steps, hidden_dim, obs_dim)
    expected = float(hmm.log_prob(data))
    result = msp.exact(as_dbn(*params)).run({"x": data, "k": torch.arange(num_steps)})
    assert abs(float(result.log_evidence) - expected) <= 1e-10 * abs(expected), (float(result.log_evidence), expected)
    final = hmm.filter(data)   # p(z_{T-1} | x_0:T-1)
    torch.testing.assert_close(result.mean("z")[-1], final.loc, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(result.cov("z")[-1], final.covariance_matrix, rtol=1e-10, atol=1e-10)
