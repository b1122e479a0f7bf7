"""Square-root Gaussian kernels (inference/gaussian.py): precision on ill-conditioned updates (issue 18).

References are closed forms, brute-force numpy conditioning on well-conditioned
blocks, and a 60-digit mpmath Kalman filter on the ill-conditioned ones.
"""
import math

import mpmath
import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.inference.gaussian import block_factor, block_mean, condition_factor, psd_factor

DOUBLE = torch.float64


def two_sensor_net(prior_sd):
    net = msp.DBN("two-sensor")
    net.node("x", msp.Real(1), init=cpd.LinearGaussian([], np.zeros(1), prior_sd))
    net.node("z1", msp.Real(1), cpd=cpd.Gaussian(0.1, given=["x"]), observed=True)
    net.node("z2", msp.Real(1), cpd=cpd.Gaussian(0.1, given=["x"]), observed=True)
    return net


@pytest.mark.parametrize("prior_sd", [10.0, 1e2, 1e3, 1e4, 1e5, 1e6])
def test_two_sensors_of_a_broad_prior_keep_full_precision(prior_sd):
    """Issue 18's case: the covariance-form update had a 49% error at sd 1e3 and a negative variance at 1e4."""
    z1, z2, noise = 0.3, -0.2, 0.01
    obs = {"z1": torch.tensor([[z1]], dtype=DOUBLE), "z2": torch.tensor([[z2]], dtype=DOUBLE)}
    result = msp.exact(two_sensor_net(prior_sd)).run(obs)
    variance = 1 / (1 / prior_sd**2 + 2 / noise)
    # z ~ N(0, s0^2 1 1^T + noise I): determinant and quadratic form by Sherman-Morrison.
    determinant = noise * (noise + 2 * prior_sd**2)
    quadratic = (z1**2 + z2**2 - prior_sd**2 * (z1 + z2) ** 2 / (noise + 2 * prior_sd**2)) / noise
    log_evidence = -0.5 * (quadratic + math.log(determinant) + 2 * math.log(2 * math.pi))
    assert abs(float(result.cov("x")[0, 0, 0]) - variance) <= 1e-9 * variance
    assert abs(float(result.mean("x")[0, 0]) - variance * (z1 + z2) / noise) <= 1e-9 * variance * 10
    assert abs(float(result.log_evidence) - log_evidence) <= 1e-9 * abs(log_evidence)


def brute_force(mean, cov, latent, observed, value, present):
    """Textbook conditioning in numpy on the present observed rows (well-conditioned inputs only)."""
    seen = [o for o, p in zip(observed, present) if p]
    residual = value[[i for i, p in enumerate(present) if p]] - mean[seen]
    s_oo, s_ao = cov[np.ix_(seen, seen)], cov[np.ix_(latent, seen)]
    gain = s_ao @ np.linalg.inv(s_oo) if seen else np.zeros((len(latent), 0))
    post_mean = mean[latent] + gain @ residual
    post_cov = cov[np.ix_(latent, latent)] - gain @ s_ao.T
    log_likelihood = -0.5 * (residual @ np.linalg.solve(s_oo, residual) + np.linalg.slogdet(2 * np.pi * s_oo)[1]) \
        if seen else 0.0
    return post_mean, post_cov, log_likelihood


@pytest.mark.parametrize("present", [(True, True, True), (True, False, True), (False, False, False)])
def test_block_kernels_match_brute_force_conditioning(present):
    """A random 5-node block (lower-triangular M, carried Gaussian, full noise) with shared covariances."""
    rng = np.random.default_rng(7)
    num, num_prev, particles = 5, 3, 4
    M = np.tril(rng.normal(size=(num, num)), -1)
    C, G = rng.normal(size=(num, num_prev)), np.tril(rng.normal(size=(num, num))) + 2 * np.eye(num)
    root = rng.normal(size=(num_prev, num_prev)) + 2 * np.eye(num_prev)
    prev_cov = root @ root.T
    prev_mean, c = rng.normal(size=(particles, num_prev)), rng.normal(size=(particles, num))
    latent, observed, value = [0, 2], [1, 3, 4], rng.normal(size=3)
    t = {k: torch.tensor(v) for k, v in dict(M=M, C=C, G=G, m=prev_mean, c=c, V=prev_cov).items()}
    mean = block_mean(t["M"], t["C"], t["c"], t["m"])
    factor = block_factor(t["M"], t["C"], t["G"], psd_factor(t["V"]))       # shared by the 4 "particles"
    posterior = condition_factor(mean, factor, latent, observed, torch.tensor(value), torch.tensor(present))
    inverse = np.linalg.inv(np.eye(num) - M)
    joint_cov = inverse @ (C @ prev_cov @ C.T + G @ G.T) @ inverse.T
    for p in range(particles):
        joint_mean = inverse @ (C @ prev_mean[p] + c[p])
        ref_mean, ref_cov, ref_ll = brute_force(joint_mean, joint_cov, latent, observed, value, present)
        np.testing.assert_allclose(posterior.mean[p].numpy(), ref_mean, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(posterior.cov.numpy(), ref_cov, rtol=1e-10, atol=1e-10)
        assert abs(float(posterior.log_likelihood[p]) - ref_ll) < 1e-10 * max(1.0, abs(ref_ll))
    assert posterior.cov.shape == (2, 2)   # the covariance stays shared: factored once, not per particle


# ---- long runs: rank-deficient process noise under a prior sd of 1e6 ---------------------------
DT = 0.1
TRANSITION = np.array([[1.0, DT], [0.0, 1.0]])
KICK = np.array([DT**2 / 2, DT])          # rank-1 process noise 0.5 * kick kick^T (piecewise-constant acceleration)


def constant_velocity_system():
    """The block y = (x (2), z (1)): x = F x_prev + e (rank 1), z = x[0] + N(0, 0.1^2)."""
    M = torch.zeros(3, 3, dtype=DOUBLE)
    M[2, 0] = 1.0
    C = torch.zeros(3, 2, dtype=DOUBLE)
    C[:2] = torch.tensor(TRANSITION)
    G = torch.zeros(3, 3, dtype=DOUBLE)
    G[:2, 0] = torch.tensor(KICK) * math.sqrt(0.5)
    G[2, 2] = 0.1
    prior = torch.diag(torch.tensor([1e6, 1e6, 0.1], dtype=DOUBLE))
    return M, C, G, prior


def run_kernels(z):
    """The Kalman bank's recursion on the kernels directly: filtered means and covariances per frame."""
    M, C, G, prior = constant_velocity_system()
    present = torch.ones(1, dtype=torch.bool)
    mean = block_mean(M, C, torch.zeros(3, dtype=DOUBLE))
    posterior = condition_factor(mean, block_factor(M, C, prior), [0, 1], [2], z[0], present)
    means, covs = [posterior.mean], [posterior.cov]
    for t in range(1, len(z)):
        mean = block_mean(M, C, torch.zeros(3, dtype=DOUBLE), posterior.mean)
        factor = block_factor(M, C, G, psd_factor(posterior.cov))
        posterior = condition_factor(mean, factor, [0, 1], [2], z[t], present)
        means.append(posterior.mean)
        covs.append(posterior.cov)
    return torch.stack(means), torch.stack(covs)


def mpmath_kalman(z, frames, digits=60):
    """The same filter in 60-digit arithmetic (covariance form is exact enough at that precision)."""
    mpmath.mp.dps = digits
    F = mpmath.matrix(TRANSITION.tolist())
    kick = mpmath.matrix([[mpmath.mpf(DT) ** 2 / 2], [mpmath.mpf(DT)]])
    Q, H, R = kick * kick.T * mpmath.mpf("0.5"), mpmath.matrix([[1, 0]]), mpmath.mpf("0.01")
    m, P, out = mpmath.matrix([[0], [0]]), mpmath.eye(2) * mpmath.mpf(10) ** 12, []
    for t in range(frames):
        if t:
            m, P = F * m, F * P * F.T + Q
        S = (H * P * H.T)[0] + R
        K = P * H.T / S
        m = m + K * (mpmath.mpf(float(z[t, 0])) - (H * m)[0])
        P = P - K * K.T * S
        out.append((np.array([float(v) for v in m]), np.array([[float(P[i, j]) for j in range(2)] for i in range(2)])))
    return out


def observations(frames, seed=0):
    rng = np.random.default_rng(seed)
    return torch.tensor(np.cumsum(rng.normal(size=(frames, 1)), 0) * 0.1)


def test_kernels_match_a_60_digit_filter_under_a_prior_sd_of_1e6():
    z = observations(40)
    means, covs = run_kernels(z)
    for t, (ref_mean, ref_cov) in enumerate(mpmath_kalman(z, 40)):
        np.testing.assert_allclose(means[t].numpy(), ref_mean, rtol=1e-9, atol=1e-9 * np.abs(ref_mean).max())
        np.testing.assert_allclose(covs[t].numpy(), ref_cov, rtol=1e-9, atol=1e-9 * np.abs(ref_cov).max())


def assert_psd(covs):
    assert bool((covs == covs.transpose(-1, -2)).all()), "covariances must be exactly symmetric"
    eigen = torch.linalg.eigvalsh(covs)
    assert bool((eigen[..., 0] >= -1e-12 * eigen[..., -1].abs()).all()), float(eigen[..., 0].min())


def test_covariances_stay_psd_over_10000_frames_of_rank_deficient_noise():
    _, covs = run_kernels(observations(10_000))
    assert_psd(covs)
    assert bool(torch.isfinite(covs).all())


@pytest.mark.slow
def test_the_kalman_bank_stays_psd_over_10000_frames():
    net = msp.DBN("cv-rank1")
    net.node("x", msp.Real(2), init=cpd.LinearGaussian([], np.zeros(2), 1e6),
             cpd=cpd.LinearGaussian([TRANSITION], np.zeros(2), cov=0.5 * np.outer(KICK, KICK), given=["x[t-1]"]))
    net.node("z", msp.Real(1), cpd=cpd.LinearGaussian([np.array([[1.0, 0.0]])], np.zeros(1), 0.1, given=["x"]),
             observed=True)
    z = observations(10_000)
    result = msp.exact(net).run({"z": z})
    assert_psd(result.cov("x"))
    _, covs = run_kernels(z)
    # The bank is now its own batched numpy implementation of the same square-root algorithm (issue 13), so
    # the two agree to rounding accumulated over 10,000 frames (measured 2.6e-10), not bit for bit: held to
    # issue 18's precision bar, 1e-9.
    torch.testing.assert_close(result.cov("x"), covs, rtol=1e-9, atol=0)


def test_psd_factor_of_a_singular_covariance_is_exact():
    vector = torch.tensor([[1.0], [2.0], [-1.0]], dtype=DOUBLE)
    singular = vector @ vector.T
    factor = psd_factor(singular)
    torch.testing.assert_close(factor @ factor.T, singular, rtol=0, atol=1e-14)


def test_gradients_flow_through_the_square_root_update():
    """msp.fit differentiates the log-evidence through these kernels."""
    scale = torch.tensor(0.3, dtype=DOUBLE, requires_grad=True)
    M = torch.zeros(2, 2, dtype=DOUBLE)
    M[1, 0] = 1.0
    G = torch.diag(torch.stack([scale, torch.tensor(0.1, dtype=DOUBLE)]))
    posterior = condition_factor(block_mean(M, None, torch.zeros(2, dtype=DOUBLE)), block_factor(M, None, G), [0],
                                 [1], torch.tensor([0.5], dtype=DOUBLE), torch.ones(1, dtype=torch.bool))
    posterior.log_likelihood.backward()
    variance = scale.detach() ** 2 + 0.01   # d/ds log N(0.5; 0, s^2 + 0.01)
    expected = (-1 / variance + 0.25 / variance**2) * scale.detach()
    assert abs(float(scale.grad) - float(expected)) < 1e-12


@pytest.mark.parametrize("prior_sd", [0.02, 1e2, 1e4, 1e6])
def test_the_planned_kernel_block_keeps_full_precision_under_a_broad_prior(prior_sd):
    """The default engine's block (``inference/fused_block.py``) conditions in square-root form too: with one
    goal the Rao-Blackwellised filter is exact, so it must equal the Kalman bank whatever the prior's spread
    (the covariance-form update was off by 1.4e-8 at sd 1e2, 1.7e-5 at 1e4 and 144% / 0.059 nats at 1e6)."""
    from motorsim_ppl.inference.fused import FusedEngine
    from motorsim_ppl.models import demonstrators, reaching

    layout = demonstrators.layout(5)
    clip = demonstrators.human_reach(layout, goal=0, seed=0)
    net = reaching.build(layout[:1], sigma_0=prior_sd)
    exact = msp.exact(net).run(clip.observations)
    smc = msp.compile(net, particles=4, seed=0, rao_blackwellize=True)
    assert isinstance(smc.engine, FusedEngine)
    result = smc.run(clip.observations)
    cov, reference = result.cov("x").double(), exact.cov("x").double()
    assert float((cov - reference).abs().max()) <= 1e-9 * float(reference.abs().max())
    assert abs(float(result.log_evidence - exact.log_evidence)) <= 1e-9 * abs(float(exact.log_evidence))
