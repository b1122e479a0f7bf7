"""Observed nodes read by other nodes, on the planned optimal-proposal and Rao-Blackwellised kernels.

``compiler/fused_observed.py``: a discrete observed node read at ``[t-1]`` (``h_t | h_{t-1}, o_{t-1}``) gets its
value, a draw from its CPD where missing; a real observed node read at ``[t-1]`` (``y_t | x_t, y_{t-1}``) is
"pinned" in the Gaussian block (``GaussianBlock.pin``): its slot is the value where observed, and where missing
the block's posterior of it (the optimal proposal draws it with the latents). The model below has both, over a
3-state chain that steers a real one (its offset, and with ``per_mode`` its weight: a "varying" block). The
reference enumerates the chain's 3^T paths, each with a Kalman filter on ``(x_t, y_t)`` (``y`` exact where
seen), the missing ``o`` marginalised in the transition it steers. As in ``test_fused_observed.py``: ``B``
streams filter copies of one clip, each gives its summed error, ``|mean| <= K_SIGMA * sd / sqrt(B)`` at a
fixed seed. The commit that planned these records the figure of a block that keeps a missing ``y`` at its
posterior mean instead of drawing it (what Rao-Blackwellisation of the slot alone would do).
"""
from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.inference.fused import FusedEngine

K_SIGMA = 4.0
STREAMS = 16
FRAMES = 8
AFTER = np.array([[[0.8, 0.1, 0.1], [0.2, 0.7, 0.1]],      # (h[t-1], o[t-1], h): the last observation steers
                  [[0.15, 0.7, 0.15], [0.1, 0.2, 0.7]],
                  [[0.1, 0.2, 0.7], [0.6, 0.2, 0.2]]])
INITIAL, EMISSION = np.array([0.5, 0.3, 0.2]), np.array([[0.8, 0.2], [0.4, 0.6], [0.1, 0.9]])
OFFSET = np.array([-1.0, 0.0, 1.0])
SHARED, PER_MODE = np.array([0.9, 0.9, 0.9]), np.array([0.9, 0.4, -0.6])
STATE_SCALE, OBSERVATION_SCALE = 0.3, 0.5


def steered_chain(feedback: bool, per_mode: bool, fitted: bool = False) -> msp.DBN:
    """``h`` steered by the last ``o``; ``x_t = a[h] x_{t-1} + c[h] + N(0, 0.3^2)``;
    ``y_t = x_t (+ 0.5 y_{t-1}) + N(0, 0.5^2)`` (``feedback``). ``fitted``: the emission table, the state noise
    and the feedback weight are ``msp.Param`` at the same values (``test_fused_gradient_observed_parents.py``)."""
    def param(value, **options):
        return msp.Param(value, **options) if fitted else value

    gains = PER_MODE if per_mode else SHARED
    net = msp.DBN("steered-chain")
    net.node("h", msp.Discrete(3), init=cpd.Table(INITIAL), cpd=cpd.Table(AFTER, given=["h[t-1]", "o[t-1]"]))
    net.node("o", msp.Discrete(2), cpd=cpd.Table(param(EMISSION), given=["h"]), observed=True)
    net.node("x", msp.Real(1), init=cpd.LinearGaussian([], OFFSET[:, None], 1.0, given=["h"]),
             cpd=cpd.LinearGaussian([gains[:, None, None]], OFFSET[:, None], param(STATE_SCALE, positive=True),
                                    given=["x[t-1]", "h"]))
    step = (cpd.LinearGaussian([[[1.0]], param(np.array([[0.5]]))], [0.0], OBSERVATION_SCALE, given=["x", "y[t-1]"])
            if feedback else cpd.Gaussian(OBSERVATION_SCALE, given=["x"]))
    net.node("y", msp.Real(1), init=cpd.Gaussian(OBSERVATION_SCALE, given=["x"]), cpd=step, observed=True)
    return net


def enumerated(o: np.ndarray, y: np.ndarray, feedback: bool, per_mode: bool):
    """Exact filtering marginals of ``h`` ``(T, 3)``, means of ``x`` ``(T,)`` and the log-evidence."""
    gains = PER_MODE if per_mode else SHARED
    paths = np.array(list(itertools.product(range(3), repeat=len(o))))          # (N, T)
    q, r = STATE_SCALE ** 2, OBSERVATION_SCALE ** 2
    log_w = np.log(INITIAL[paths[:, 0]])
    mean = np.stack([OFFSET[paths[:, 0]], OFFSET[paths[:, 0]]], 1)             # (N, 2): (x_0, y_0)
    cov = np.broadcast_to(np.array([[1.0, 1.0], [1.0, 1.0 + r]]), (len(paths), 2, 2)).copy()
    marginals, means = [], []
    for t in range(len(o)):
        h = paths[:, t]
        if t:
            previous = paths[:, t - 1]
            steer = AFTER[previous, o[t - 1]] if o[t - 1] >= 0 else np.einsum(
                "no,noh->nh", EMISSION[previous], AFTER[previous])
            log_w = log_w + np.log(steer[np.arange(len(paths)), h])
            a = gains[h]
            F = np.zeros((len(paths), 2, 2))
            F[:, 0, 0], F[:, 1, 0], F[:, 1, 1] = a, a, 0.5 if feedback else 0.0
            mean = np.einsum("nij,nj->ni", F, mean) + OFFSET[h][:, None]
            cov = F @ cov @ np.swapaxes(F, 1, 2) + np.array([[q, q], [q, q + r]])
        if o[t] >= 0:
            log_w = log_w + np.log(EMISSION[h, o[t]])
        if not math.isnan(y[t]):   # condition on y_t (H = [0, 1], no extra noise)
            variance = cov[:, 1, 1]
            log_w = log_w - 0.5 * (np.log(2 * math.pi * variance) + (y[t] - mean[:, 1]) ** 2 / variance)
            gain = cov[:, :, 1] / variance[:, None]
            mean = mean + gain * (y[t] - mean[:, 1])[:, None]
            cov = cov - gain[:, :, None] * cov[:, None, 1, :]
        weights = np.exp(log_w - log_w.max())
        weights /= weights.sum()
        marginals.append(np.bincount(h, weights, minlength=3))
        means.append(float(weights @ mean[:, 0]))
    top = log_w.max()
    return np.array(marginals), np.array(means), float(top + np.log(np.exp(log_w - top).sum()))


def bias_sigmas(per_stream: torch.Tensor) -> float:
    d = per_stream.double()
    return float(d.mean().abs() / (d.std() / math.sqrt(d.numel())))


def clip(net):
    values = msp.simulate(net, FRAMES, seed=11, dtype=torch.float64)
    o, y = values["o"].clone(), values["y"].clone()
    o[4] = -1                   # missing: h_5 reads a draw of o_4
    y[[1, 3, 5]] = math.nan     # and y_2, y_4, y_6 one of y_1, y_3, y_5
    return o, y


def assert_planned(smc) -> None:
    assert isinstance(smc.engine, FusedEngine) and "per-node" not in repr(smc), repr(smc)


CASES = [  # (feedback of y, per-mode weights, compile options)
    (True, False, dict(proposal="optimal")),
    (True, False, dict(proposal="optimal", qmc=False)),
    (True, True, dict(proposal="optimal", qmc=False)),
    (False, False, dict(rao_blackwellize=True)),
    (False, True, dict(rao_blackwellize=True)),
]


@pytest.mark.parametrize("feedback, per_mode, options", CASES)
def test_observed_parents_run_planned_and_match_the_enumerated_filter(feedback, per_mode, options):
    net = steered_chain(feedback, per_mode)
    o, y = clip(net)
    marginals, means, log_evidence = enumerated(o.numpy(), y[:, 0].numpy(), feedback, per_mode)
    smc = msp.compile(net, particles=1000, seed=0, **options)
    assert_planned(smc)
    result = smc.run({"o": o.expand(STREAMS, -1), "y": y.expand(STREAMS, *y.shape)})
    for value in range(3):
        error = (result.marginal("h")[..., value] - torch.as_tensor(marginals[:, value])).sum(1)
        assert bias_sigmas(error) < K_SIGMA, (value, error)
    error = (result.mean("x")[..., 0] - torch.as_tensor(means)).sum(1)
    assert bias_sigmas(error) < K_SIGMA, error
    assert bias_sigmas(result.log_evidence - log_evidence) < K_SIGMA, result.log_evidence - log_evidence
    for frame in range(1, FRAMES):   # (at frame 0 every stream's mean is the same: the posterior's, no draw)
        assert bias_sigmas(result.mean("x")[:, frame, 0] - float(means[frame])) < K_SIGMA, frame


def test_a_pinned_observation_is_the_value_in_its_slot_and_drawn_where_missing():
    """Where ``y`` is observed every particle's slot holds it exactly; where it is missing, the particles spread."""
    net = steered_chain(True, False)
    o, y = clip(net)
    smc = msp.compile(net, particles=200, seed=1, proposal="optimal", dtype=torch.float64)
    state = smc.init()
    for t in range(FRAMES):
        state = smc.step(state, {"o": o[t], "y": y[t]})
        slot = state.particles.values["y"] if "y" in state.particles.values else None
        if slot is None:
            break
        if math.isnan(float(y[t, 0])):
            assert float(slot.std()) > 0.05, t
        else:
            assert bool((slot == y[t, 0]).all()), t


@pytest.mark.parametrize("feedback, per_mode, options", CASES[:2] + CASES[3:4])
def test_online_steps_give_the_bits_of_a_run(feedback, per_mode, options):
    net = steered_chain(feedback, per_mode)
    o, y = clip(net)
    smc = msp.compile(net, particles=100, seed=2, **options)
    state = smc.init()
    for t in range(FRAMES):
        state = smc.step(state, {"o": o[t], "y": y[t]})
    assert float(state.log_evidence) == float(smc.run({"o": o, "y": y}).log_evidence)


# -- a real observed node read at [t] by a latent one: conditioned on inside the block ------------------------
A_X, B_W, C_Y = 0.9, 0.8, 0.6
SCALES = np.array([0.4, 0.5, 0.3, 0.5])   # x, y, w, v


def read_in_slice(fitted: bool = False) -> msp.DBN:
    """``x_t = 0.9 x_{t-1} + e``, ``y_t = x_t + e`` (observed), ``w_t = 0.8 w_{t-1} + 0.6 y_t + e`` (reads the
    observation in its own slice), ``v_t = w_t + e`` (observed). ``fitted``: ``w``'s weight on ``y`` (in both
    slices), its noise and ``y``'s are ``msp.Param`` (at the same values)."""
    weight = msp.Param(np.array([[C_Y]])) if fitted else np.array([[C_Y]])
    w_scale, y_scale = (msp.Param(float(SCALES[i]), positive=True) if fitted else SCALES[i] for i in (2, 1))
    net = msp.DBN("read-in-slice")
    net.node("x", msp.Real(1), init=cpd.LinearGaussian([], [0.0], 1.0),
             cpd=cpd.LinearGaussian([[[A_X]]], [0.0], SCALES[0], given=["x[t-1]"]))
    net.node("y", msp.Real(1), cpd=cpd.Gaussian(y_scale, given=["x"]), observed=True)
    net.node("w", msp.Real(1), init=cpd.LinearGaussian([weight], [0.0], 1.0, given=["y"]),
             cpd=cpd.LinearGaussian([[[B_W]], weight], [0.0], w_scale, given=["w[t-1]", "y"]))
    net.node("v", msp.Real(1), cpd=cpd.Gaussian(SCALES[3], given=["w"]), observed=True)
    return net


def kalman_in_slice(y: np.ndarray, v: np.ndarray):
    """Filtering means of ``x`` and ``w`` ``(T, 2)`` and the log-evidence, on the state ``(x, y, w, v)``."""
    wiring = np.eye(4) - np.array([[0, 0, 0, 0], [1, 0, 0, 0], [0, C_Y, 0, 0], [0, 0, 1, 0]], dtype=float)
    solve = np.linalg.inv(wiring)
    F = solve @ np.diag([A_X, 0.0, B_W, 0.0])
    Q = solve @ np.diag(SCALES ** 2) @ solve.T
    mean, cov = np.zeros(4), solve @ np.diag([1.0, SCALES[1] ** 2, 1.0, SCALES[3] ** 2]) @ solve.T
    means, log_evidence = [], 0.0
    for t in range(len(y)):
        if t:
            mean, cov = F @ mean, F @ cov @ F.T + Q
        seen = [i for i, value in ((1, y[t]), (3, v[t])) if not math.isnan(value)]
        if seen:
            z = np.array([y[t], v[t]])[[0 if i == 1 else 1 for i in seen]]
            S = cov[np.ix_(seen, seen)]
            residual = z - mean[seen]
            log_evidence += -0.5 * (np.linalg.slogdet(2 * math.pi * S)[1] + residual @ np.linalg.solve(S, residual))
            gain = cov[:, seen] @ np.linalg.inv(S)
            mean, cov = mean + gain @ residual, cov - gain @ cov[seen]
        means.append(mean[[0, 2]])
    return np.array(means), log_evidence


@pytest.mark.parametrize("options", [dict(proposal="optimal", qmc=False),
                                     dict(rao_blackwellize=True, dtype=torch.float64)])
def test_an_observation_read_in_its_own_slice_is_conditioned_on_in_the_block(options):
    net = read_in_slice()
    values = msp.simulate(net, 10, seed=12, dtype=torch.float64)
    y, v = values["y"].clone(), values["v"].clone()
    y[3], v[5] = math.nan, math.nan
    means, log_evidence = kalman_in_slice(y[:, 0].numpy(), v[:, 0].numpy())
    smc = msp.compile(net, particles=500, seed=0, **options)
    assert_planned(smc)
    result = smc.run({"y": y.expand(STREAMS, *y.shape), "v": v.expand(STREAMS, *v.shape)})
    for column, name in enumerate(("x", "w")):
        error = (result.mean(name)[..., 0] - torch.as_tensor(means[:, column])).sum(1)
        if options.get("rao_blackwellize"):   # Kalman means: exact up to round-off
            assert float(error.abs().max()) < 1e-10, error
        else:
            assert bias_sigmas(error) < K_SIGMA, (name, error)
    evidence = result.log_evidence - log_evidence
    if options.get("rao_blackwellize"):
        assert float(evidence.abs().max()) < 1e-10, evidence
    else:
        assert bias_sigmas(evidence) < K_SIGMA, evidence
