"""Human-like inverse models (issue 14): the controllers' maths, exactness against numpy, recognition.

Exactness: the Kalman bank on the declared DBN against ``tests/linear_oracle.py``,
a numpy Kalman bank on the same model re-derived by hand as a state-space model,
at 1e-10. Recognition: on human-like reaches (``demonstrators.clip_set``, seeds
disjoint from the training clips the defaults were fitted on), the exact goal
posterior's argmax one third and half way into the movement.
"""
from __future__ import annotations

import functools
import math

import linear_oracle
import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl.models import controllers, demonstrators, inverse, reaching

TARGETS = demonstrators.layout(3)
PARAMS = dict(sigma_f=0.005, sigma_o=0.01, sigma_0=0.02, dt=0.04)


def test_minimum_jerk_step_follows_flash_hogan_from_rest():
    """Chaining the one-frame map from rest reproduces ``10 tau^3 - 15 tau^4 + 6 tau^5`` (any onset)."""
    dt, duration, onset = 0.04, 1.03, 0.05
    state, path = np.zeros(3), [0.0]
    for k in range(1, 40):
        state = controllers.minimum_jerk_step((k - 1) * dt - onset, duration, dt) @ np.r_[state, 1.0]
        path.append(state[0])
    expected = demonstrators.minimum_jerk((np.arange(40) * dt - onset) / duration)
    assert np.abs(np.array(path) - expected).max() < 1e-12


def test_minimum_jerk_step_is_hoff_arbib_feedback():
    """Over a short step the acceleration changes by ``h * jerk`` with Hoff & Arbib's time-to-go gains."""
    p, v, a, g, time_to_go, h = 0.1, 0.3, -0.2, 0.4, 0.5, 1e-5
    jerk = -60 / time_to_go**3 * (p - g) - 36 / time_to_go**2 * v - 9 / time_to_go * a
    step = controllers.minimum_jerk_step(0.0, time_to_go, h) @ np.array([p, v, a, g])
    assert step[2] == pytest.approx(a + h * jerk, rel=1e-6)
    assert step[0] == pytest.approx(p + h * v, rel=1e-6)


def test_second_order_is_critically_damped_by_default_formula():
    assert controllers.critically_damped(3.0) == (9.0, 6.0)
    with pytest.raises(msp.ModelError, match="frequency"):
        controllers.critically_damped(-1.0)


def test_second_order_exact_bank_matches_numpy_kalman_bank():
    rng = np.random.default_rng(3)
    clip = demonstrators.human_reach(TARGETS, 1, frames=30, seed=rng)
    controller = inverse.SecondOrder(stiffness=9.0, damping=4.0, sigma_u=0.07, sigma_start=0.02)
    net = reaching.build(TARGETS, inverse=controller, x0=(0.01, -0.02), **PARAMS)
    result = msp.exact(net).run({"z": clip.z.double()})
    F, b, Q, m0, P0 = linear_oracle.second_order(TARGETS, 30, 9.0, 4.0, 0.07, PARAMS["sigma_f"], 0.02,
                                                 np.array([0.01, -0.02]), PARAMS["sigma_0"], PARAMS["dt"])
    H = np.concatenate([np.eye(2), np.zeros((2, 2))], 1)
    increments = linear_oracle.increments(clip.z.double().numpy()[None], F, b, Q, m0, P0, H,
                                          PARAMS["sigma_o"]**2 * np.eye(2))
    log_prior = np.full(3, -math.log(3))
    expected = linear_oracle.posterior(increments, log_prior, [0, 1, 2])[0]
    assert np.abs(result.marginal("i").numpy() - expected).max() < 1e-10
    evidence = np.logaddexp.reduce(increments[0].sum(0) + log_prior)
    assert abs(float(result.log_evidence) - evidence) < 1e-8


@pytest.mark.parametrize("bad, match", [
    (dict(inverse="bogus"), "inverse must be one of"),
    (dict(inverse=inverse.SecondOrder(stiffness=-1.0)), "stiffness"),
    (dict(inverse=inverse.MinimumJerk(sigma_v=math.nan)), "sigma_v"),
    (dict(inverse=inverse.MinimumJerk(onsets=(-0.1, 0.0))), "onsets"),
])
def test_bad_inverse_models_raise_model_error(bad, match):
    with pytest.raises(msp.ModelError, match=match):
        reaching.build(TARGETS, **bad)


# ---- recognition on human-like reaches ---------------------------------------------------------------

EVALUATION_SEED = 7      # the defaults were fitted on seed 2024 (benchmarks/inverse.py --fit)


@functools.cache
def evaluation_clips(count: int):
    targets, clips = demonstrators.clip_set(5, count, False, EVALUATION_SEED)
    return targets, clips, torch.stack([clip.z for clip in clips])


def right_at(posterior, clips, fraction: float) -> float:
    """Share of clips whose posterior argmax is the goal ``fraction`` into the movement."""
    hits = []
    for b, clip in enumerate(clips):
        frame = min(posterior.shape[1] - 1, round((clip.info["onset"] + fraction * clip.info["duration"]) * 25))
        hits.append(int(posterior[b, frame].argmax()) == clip.final_goal)
    return float(np.mean(hits))


@pytest.mark.slow
@pytest.mark.parametrize("name", ["second_order", "minimum_jerk"])
def test_human_like_inverse_recognises_early(name):
    """Issue 14: right goal at one third of the movement in >= 70% of 150 reaches, at half in >= 97%.

    Measured (benchmarks/inverse.py): second order 0.81 / 0.98, minimum jerk 0.83 / 1.00, the paper's
    potential field 0.73 / 0.97 on the same clips.
    """
    targets, clips, z = evaluation_clips(150)
    posterior = exact_engine(reaching.build(targets, inverse=name)).run({"z": z}).marginal("i")
    assert right_at(posterior, clips, 1 / 3) >= 0.70
    assert right_at(posterior, clips, 1 / 2) >= 0.97


def test_minimum_jerk_beats_the_potential_field_early():
    """On 25 evaluation reaches the minimum-jerk posterior is right one third in at least as often as the
    paper's model, and more confident in the true goal on average there (the point of a human-like model)."""
    targets, clips, z = evaluation_clips(25)
    human = exact_engine(reaching.build(targets, inverse="minimum_jerk")).run({"z": z}).marginal("i")
    paper = msp.exact(reaching.build(targets)).run({"z": z}).marginal("i")
    assert right_at(human, clips, 1 / 3) >= right_at(paper, clips, 1 / 3)
    frames = [min(z.shape[1] - 1, round((c.info["onset"] + c.info["duration"] / 3) * 25)) for c in clips]
    truth = [c.final_goal for c in clips]
    confidence = [float(p[b, f, g]) for b, (f, g) in enumerate(zip(frames, truth)) for p in (human, paper)]
    assert np.mean(confidence[0::2]) > np.mean(confidence[1::2])


def exact_engine(net):
    """``msp.exact``; for the frame clock of ``minimum_jerk`` (a deterministic counter) the Kalman bank directly."""
    from motorsim_ppl.compiler.exact import KalmanBank

    try:
        return msp.exact(net)
    except msp.ModelError:
        return KalmanBank(net)


def test_minimum_jerk_exact_bank_matches_numpy_kalman_bank():
    """Goal x duration x onset configurations, the clock past its cap: the bank equals numpy's at 1e-10."""
    clip = demonstrators.human_reach(TARGETS, 2, frames=40, seed=4)
    controller = inverse.MinimumJerk(durations=(0.5, 0.9), onsets=(0.0, 0.06), sigma_u=0.03, sigma_v=0.02,
                                     sigma_a=0.2, sigma_start=0.01)
    assert controller.clock_frames(PARAMS["dt"]) < 40            # the clock saturates inside the clip
    net = reaching.build(TARGETS, inverse=controller, **PARAMS)
    result = exact_engine(net).run({"z": clip.z.double()})
    F, b, Q, m0, P0, goals = linear_oracle.minimum_jerk(TARGETS, 40, (0.5, 0.9), (0.0, 0.06), 0.03, 0.02, 0.2,
                                                        PARAMS["sigma_f"], 0.01, np.zeros(2), PARAMS["sigma_0"],
                                                        PARAMS["dt"])
    H = np.concatenate([np.eye(2), np.zeros((2, 4))], 1)
    increments = linear_oracle.increments(clip.z.double().numpy()[None], F, b, Q, m0, P0, H,
                                          PARAMS["sigma_o"]**2 * np.eye(2))
    log_prior = np.full(len(goals), -math.log(len(goals)))
    expected = linear_oracle.posterior(increments, log_prior, goals)[0]
    assert np.abs(result.marginal("i").numpy() - expected).max() < 1e-10
    assert abs(float(result.log_evidence) - np.logaddexp.reduce(increments[0].sum(0) + log_prior)) < 1e-8


def test_minimum_jerk_clock_saturates_at_rest():
    """The clock's last value serves every later frame, so its map must be rest for every grid movement."""
    controller = inverse.MinimumJerk(durations=(0.5, 0.9), onsets=(0.0, 0.06))
    frames = controller.clock_frames(0.04)
    last = controllers.minimum_jerk_table(controller.durations, controller.onsets, frames, 0.04)[:, :, -1]
    rest = np.zeros((3, 4))
    rest[0, 0] = 1.0
    assert np.array_equal(last, np.broadcast_to(rest, last.shape))
