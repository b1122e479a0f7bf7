"""filterpy's Kalman filter and IMM tests, declared as motorsim-ppl DBNs (references: filterpy itself).

Sources: rlabbe/filterpy ``filterpy/kalman/tests/test_kf.py`` (``test_procedural_batch_filter``:
a constant-velocity filter with missing measurements, ``batch_filter(zs, update_first=False)``;
its list-of-matrices form drives the varying-parameter case) and
``filterpy/kalman/tests/test_imm.py::test_imm`` (Crassidis, *Optimal Estimation of Dynamic
Systems*, example 4.6: a constant-acceleration model with process noise against the same model
without any, mixed by an IMM with transition [[0.97, 0.03], [0.03, 0.97]]).

filterpy predicts before its first update (``update_first=False``); the DBN's slice 0 is
that predicted prior, ``N(F_0 x_0 + B_0 u_0, F_0 P_0 F_0^T + Q_0)``, declared directly.
Time-varying matrices are indexed by a discrete input ``k_t = t``; the control by a real input.
"""
import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl import cpd

filterpy_kalman = pytest.importorskip("filterpy.kalman")
from filterpy.common import Q_discrete_white_noise  # noqa: E402

DOUBLE = torch.float64


def test_procedural_batch_filter_with_missing_measurements():
    F, H = np.array([[1.0, 1.0], [0.0, 1.0]]), np.array([[1.0, 0.0]])
    x0, P0, R, Q = np.array([2.0, 0.0]), np.eye(2) * 1000.0, np.eye(1) * 5, Q_discrete_white_noise(2, 1.0, 0.0001)
    zs = [13.0, None, 1.0, 2.0] * 10
    n = len(zs)
    means, covs, _, _ = filterpy_kalman.batch_filter(x0, P0, zs, [F] * n, [Q] * n, [H] * n, [R] * n)
    net = msp.DBN("filterpy-cv")
    net.node("x", msp.Real(2), init=cpd.LinearGaussian([], F @ x0, cov=F @ P0 @ F.T + Q),
             cpd=cpd.LinearGaussian([F], np.zeros(2), cov=Q, given=["x[t-1]"]))
    net.node("z", msp.Real(1), cpd=cpd.LinearGaussian([H], np.zeros(1), cov=R, given=["x"]), observed=True)
    z = torch.tensor([[np.nan if v is None else v] for v in zs], dtype=DOUBLE)
    result = msp.exact(net).run({"z": z})
    np.testing.assert_allclose(result.mean("x").numpy(), means.reshape(len(zs), 2), rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(result.cov("x").numpy(), covs, rtol=1e-8, atol=1e-8)


def varying_case(frames=25, seed=0):
    """Per-step F_t, Q_t, H_t, R_t, B_t and controls u_t, as filterpy's list-of-matrices batch_filter takes."""
    rng = np.random.default_rng(seed)
    Fs = np.array([[[1.0, 0.1 + 0.05 * t % 0.3], [0.0, 0.9 + 0.01 * t % 0.2]] for t in range(frames)])
    Qs = np.array([Q_discrete_white_noise(2, 0.1 + 0.01 * t, 0.5 + 0.1 * (t % 3)) for t in range(frames)])
    Hs = rng.normal(size=(frames, 1, 2))
    Rs = np.exp(rng.normal(size=(frames, 1, 1)))
    Bs = rng.normal(size=(frames, 2, 1))
    us = rng.normal(size=(frames, 1))
    zs = np.cumsum(rng.normal(size=(frames, 1)), 0)
    return Fs, Qs, Hs, Rs, Bs, us, zs


@pytest.mark.parametrize("control", [False, True])
def test_varying_parameter_batch_filter(control):
    Fs, Qs, Hs, Rs, Bs, us, zs = varying_case()
    frames = len(zs)
    x0, P0 = np.array([0.5, -1.0]), np.diag([3.0, 2.0])
    Bs_used, us_used = (Bs, us) if control else (np.zeros_like(Bs), np.zeros_like(us))
    means, covs, _, _ = filterpy_kalman.batch_filter(x0, P0, list(zs), list(Fs), list(Qs), list(Hs), list(Rs),
                                                     Bs=list(Bs_used), us=list(us_used))
    net = msp.DBN("filterpy-varying")
    net.node("k", msp.Discrete(frames), input=True)      # the time index: picks F_t, Q_t, H_t, R_t
    net.node("u", msp.Real(1), input=True)               # the control
    prior_mean = Fs[0] @ x0 + Bs_used[0] @ us_used[0]
    net.node("x", msp.Real(2), init=cpd.LinearGaussian([], prior_mean, cov=Fs[0] @ P0 @ Fs[0].T + Qs[0]),
             cpd=cpd.LinearGaussian([Fs, Bs_used], np.zeros((frames, 2)), cov=Qs, given=["x[t-1]", "u", "k"]))
    net.node("z", msp.Real(1), cpd=cpd.LinearGaussian([Hs], np.zeros((frames, 1)), cov=Rs, given=["x", "k"]),
             observed=True)
    result = msp.exact(net).run({"z": torch.tensor(zs), "u": torch.tensor(us), "k": torch.arange(frames)})
    np.testing.assert_allclose(result.mean("x").numpy(), means.reshape(frames, 2), rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(result.cov("x").numpy(), covs, rtol=1e-8, atol=1e-10)


# ---- IMM: Crassidis example 4.6 ---------------------------------------------------------------
def crassidis_case(frames, seed=0):
    dt, r = 1.0, 1.0
    dt2 = dt**2 / 2
    phi_sim = np.array([[1, dt, 0, 0], [0, 1, 0, 0], [0, 0, 1, dt], [0, 0, 0, 1]])
    gam = np.array([[dt2, 0], [dt, 0], [0, dt2], [0, dt]])
    x, truth = np.array([2000, 0, 10000, -15.0]), []
    for i in range(frames):
        x = phi_sim @ x
        if i >= 400:   # the target starts to accelerate: the noisy CA model should take over
            x = x + gam @ np.array([0.075, 0.075])
        truth.append(x)
    rng = np.random.default_rng(seed)
    truth = np.array(truth)
    zs = np.stack([truth[:, 0], truth[:, 2]], 1) + rng.normal(size=(frames, 2)) * r
    F = np.array([[1, dt, dt2, 0, 0, 0], [0, 1, dt, 0, 0, 0], [0, 0, 1, 0, 0, 0],
                  [0, 0, 0, 1, dt, dt2], [0, 0, 0, 0, 1, dt], [0, 0, 0, 0, 0, 1]])
    q = np.array([[0.05, 0.125, 1 / 6], [0.125, 1 / 3, 0.5], [1 / 6, 0.5, 1]]) * 1e-3
    Q = np.zeros((6, 6))
    Q[:3, :3], Q[3:, 3:] = q, q
    H = np.array([[1, 0, 0, 0, 0, 0], [0, 0, 0, 1, 0, 0.0]])
    x0 = np.array([2000.0, 0, 0, 10000, -15, 0])
    return zs, F, np.stack([Q, np.zeros((6, 6))]), H, x0, np.eye(6) * 1e-12, np.eye(2) * r**2


def filterpy_imm(zs, F, Qs, H, x0, P0, R, trans):
    filters = []
    for Q in Qs:
        kf = filterpy_kalman.KalmanFilter(6, 2)
        kf.F, kf.Q, kf.H, kf.R, kf.x, kf.P = F, Q, H, R, x0.copy(), P0.copy()
        filters.append(kf)
    imm = filterpy_kalman.IMMEstimator(filters, np.array([0.5, 0.5]), trans)
    out = []
    for z in zs:
        imm.predict()
        imm.update(z)
        out.append((imm.mu.copy(), imm.x.copy(), imm.P.copy()))
    return out


def test_imm_constant_acceleration_with_and_without_process_noise():
    """The noiseless mode has a zero covariance (cov=0): declared directly, no stand-in."""
    frames = 450
    zs, F, Qs, H, x0, P0, R = crassidis_case(frames)
    trans = np.array([[0.97, 0.03], [0.03, 0.97]])
    reference = filterpy_imm(zs, F, Qs, H, x0, P0, R, trans)
    net = msp.DBN("crassidis-4.6")
    net.node("m", msp.Discrete(2), init=cpd.Table(np.array([0.5, 0.5]) @ trans),
             cpd=cpd.Table(trans, given=["m[t-1]"]))
    net.node("x", msp.Real(6), init=cpd.LinearGaussian([], np.stack([F @ x0] * 2), cov=F @ P0 @ F.T + Qs, given=["m"]),
             cpd=cpd.LinearGaussian([F], np.zeros(6), cov=Qs, given=["x[t-1]", "m"]))
    net.node("z", msp.Real(2), cpd=cpd.LinearGaussian([H], np.zeros(2), cov=R, given=["x"]), observed=True)
    engine = msp.exact(net, approximate=True)
    assert engine.method == "imm_approximate"
    result = engine.run({"z": torch.tensor(zs)})
    mu = np.array([r[0] for r in reference])
    np.testing.assert_allclose(result.marginal("m").numpy(), mu, rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(result.mean("x").numpy(), np.array([r[1] for r in reference]), rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(result.cov("x").numpy(), np.array([r[2] for r in reference]), rtol=1e-8, atol=1e-8)
    # The onset of the acceleration at frame 400 shifts weight to the noisy model for a while.
    assert mu[400:420, 0].mean() > 1.5 * mu[200:400, 0].mean()
