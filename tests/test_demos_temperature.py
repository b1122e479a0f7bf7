"""models.demos: the noise scale (the kernel classifier's temperature), the tracking share, and scoring the
cross-validation at one share of the movement."""
import numpy as np
import pytest
import torch
from demo_recordings import human_like_recordings

import motorsim_ppl as msp
from motorsim_ppl.models import demo_selection, demos


def reaches(count, seed=0):
    """Human-like reaches to 2 targets (``demo_recordings``): ``(recordings, labels)``."""
    return human_like_recordings(count, seed)[1:]


def noise_stds(net):
    """Stationary tracking error std, sensor std (base level) and the observation floor of a built net."""
    return (float(net.nodes["e"].init.scale.detach().reshape(-1)[0]),
            float(net.nodes["n"].cpd.scale.detach().reshape(-1)[0]),
            float(net.nodes["z"].cpd.scale.detach().reshape(-1)[0]))


def test_noise_scale_multiplies_every_noise_std_and_tracking_share_splits_the_variance():
    recordings, labels = reaches(6)
    plain = noise_stds(demos.build(recordings, labels, dt=1 / 25, robust=False))
    hot = noise_stds(demos.build(recordings, labels, dt=1 / 25, robust=False, noise_scale=2.0))
    assert np.allclose(hot, 2.0 * np.array(plain), rtol=1e-12)
    assert plain[0] == pytest.approx(plain[1], rel=1e-12)          # the default: half and half
    error, sensor, floor = noise_stds(demos.build(recordings, labels, dt=1 / 25, robust=False, tracking_share=0.9))
    assert error**2 / (error**2 + sensor**2) == pytest.approx(0.9, rel=1e-12)
    assert error**2 + sensor**2 == pytest.approx(plain[0] ** 2 + plain[1] ** 2, rel=1e-12) and floor == plain[2]


def log_odds(net, recording, frame):
    """``log p(i = 0 | z_0:frame) - log p(i = 1 | z_0:frame)`` by exact filtering."""
    marginal = msp.exact(net).run({"z": torch.as_tensor(recording)}).marginal("i").numpy()
    return float(np.log(marginal[frame, 0]) - np.log(marginal[frame, 1]))


def test_a_lower_noise_scale_sharpens_the_posterior_on_new_reaches():
    train, labels = reaches(8)
    test, truth = reaches(6, seed=5)
    cold = demos.build(train, labels, dt=1 / 25, robust=False, noise_scale=0.5)
    warm = demos.build(train, labels, dt=1 / 25, robust=False, noise_scale=2.0)
    for recording, action in zip(test, truth):
        frame = len(recording) // 3
        sign = 1.0 if action == 0 else -1.0
        cold_odds, warm_odds = sign * log_odds(cold, recording, frame), sign * log_odds(warm, recording, frame)
        # Both recognise the reach at a third; the cold model with the larger margin (a lower temperature).
        assert warm_odds > 0 and cold_odds > 2.0 * warm_odds


def test_a_high_tracking_share_explains_a_sustained_offset_away():
    train, labels = reaches(8)
    recording = reaches(1, seed=7)[0][0]
    shifted = recording + 0.02                       # a constant offset of the whole reach (2 cm)

    def cost(share):
        net = demos.build(train, labels, dt=1 / 25, robust=False, tracking_share=share)
        evidence = [float(torch.as_tensor(msp.exact(net).run({"z": torch.as_tensor(z)}).log_evidence).sum())
                    for z in (recording, shifted)]
        return evidence[0] - evidence[1]

    smooth, white = cost(0.9), cost(0.1)
    # The same total variance; the offset costs far less when most of it is smooth tracking error.
    assert 0 < smooth < 0.5 * white


@pytest.mark.parametrize("options, words", [
    ({"noise_scale": 0.0}, "noise_scale=0.0; give a finite number > 0"),
    ({"noise_scale": float("inf")}, "noise_scale=inf"),
    ({"noise_scale": True}, "noise_scale=True"),
    ({"tracking_share": 1.0}, r"tracking_share=1.0; give the share of the residual variance .* in \(0, 1\)"),
    ({"tracking_share": 0}, "tracking_share=0;"),
    ({"tracking_share": "half"}, "tracking_share='half'"),
])
def test_bad_temperature_options_are_model_errors(options, words):
    recordings, labels = reaches(4)
    with pytest.raises(msp.ModelError, match=words):
        demos.build(recordings, labels, dt=1 / 25, **options)


def test_score_share_chooses_by_the_accuracy_at_that_share():
    accuracy = np.array([[0.9, 0.9, 0.7], [0.6, 0.6, 0.9], [0.5, 0.8, 0.9]])
    log_score = np.array([[-0.1, -0.1, -0.1], [-0.5, -0.5, -0.2], [-0.5, -0.5, -0.3]])
    assert demo_selection.best_setting(accuracy, log_score) == 0          # the mean over the shares
    assert demo_selection.best_setting(accuracy, log_score, 2) == 2       # 0.9 at the last share; ties: the mean
    recordings, labels = reaches(8)
    grid = {"noise_scale": [0.5, 4.0]}
    by_mean = demos.cross_validate(recordings, labels, dt=1 / 25, grid=grid, folds=2, shares=(0.2, 1.0))
    at_first = demos.cross_validate(recordings, labels, dt=1 / 25, grid=grid, folds=2, shares=(0.2, 1.0),
                                    score_share=0.2)
    assert np.array_equal(by_mean.accuracy, at_first.accuracy)
    assert at_first.best == at_first.settings[demo_selection.best_setting(at_first.accuracy, at_first.log_score, 0)]


@pytest.mark.parametrize("score_share", [0.25, "0.3", True])
def test_a_score_share_outside_the_shares_is_a_model_error(score_share):
    recordings, labels = reaches(4)
    with pytest.raises(msp.ModelError, match="score_share=.* is not one of shares"):
        demos.cross_validate(recordings, labels, dt=1 / 25, grid={"speeds": [1]}, folds=2, score_share=score_share)
