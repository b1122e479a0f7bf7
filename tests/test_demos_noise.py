"""models.demos: robust per-frame noise (outlier mixture), per-phase variance, learned warp prior, cross-validation."""
import numpy as np
import pytest
import torch
from demo_recordings import human_like_recordings

import motorsim_ppl as msp
from motorsim_ppl.models import demo_selection, demonstrators, demos


def reaches(count, seed=0):
    """Human-like reaches to 2 targets (``demo_recordings``): ``(recordings, labels)``."""
    return human_like_recordings(count, seed)[1:]


def first_frame_posterior(net, z0):
    """Closed form of ``E[e_0 | z_0]`` and ``p(o_0 = outlier | z_0)`` from the declared CPDs.

    At frame 0 ``z_0 = g_j(s_w(0)) + e_0 + n_0 + floor`` with ``e_0 ~ N(0, a^2)``, ``n_0 | r, o ~ N(0, b_ro^2)``:
    each configuration ``(i, j, w, r, o)`` is a Gaussian ``N(z_0; g, a^2 + b_ro^2 + floor^2)``, and the posterior
    mean of ``e_0`` is its Kalman update ``a^2 / S (z_0 - g)`` averaged over the configurations' posterior
    (first coordinate; the noise is diagonal, so the coordinates' likelihoods multiply).
    """
    prior_j = net.nodes["j"].init.full_table([2]).detach().numpy()              # (K, J): p(j | i)
    prior_w = net.nodes["w"].init.full_table([]).detach().numpy()               # (W,)
    prior_r = net.nodes["r"].init.full_table([]).detach().numpy()               # (R,)
    error = float(net.nodes["e"].init.scale.detach().reshape(-1)[0])
    floor = float(net.nodes["z"].cpd.scale.detach().reshape(-1)[0])
    bias = net.nodes["z"].cpd.bias.detach().numpy()[:, :, 0]                    # (J, W, D): the template at k = 0
    outlier = "o" in net.nodes
    prior_o = net.nodes["o"].init.full_table([]).detach().numpy() if outlier else np.ones(1)
    sensor = net.nodes["n"].cpd.scale.detach().numpy().reshape(len(prior_r), len(prior_o), -1)[..., 0]   # (R, O)
    total = error**2 + sensor**2 + floor**2                                     # (R, O)
    weight = (0.5 * prior_j.T[:, None, None, None, :] * prior_w[None, :, None, None, None]
              * prior_r[None, None, :, None, None] * prior_o[None, None, None, :, None])   # (J, W, R, O, K)
    residual = z0 - bias[:, :, None, None, None, :]                             # (J, W, R, O, K, D)
    variance = total[..., None, None]
    weight = weight * np.prod(np.exp(-0.5 * residual**2 / variance) / np.sqrt(variance), -1)
    weight = weight / weight.sum()
    mean = float((weight * error**2 / total[..., None] * residual[..., 0]).sum())
    return mean, (float(weight[:, :, :, 1].sum()) if outlier else 0.0)


@pytest.mark.stat
def test_outlier_mixture_down_weights_an_outlier_frame_against_its_closed_form():
    recordings, labels = reaches(6)
    spike = np.array([[recordings[0][0, 0] + 0.6, recordings[0][0, 1]]])   # far outside the first frame's noise
    gaussian = demos.build(recordings, labels, dt=1 / 25, speeds=3, onsets=1)
    robust = demos.build(recordings, labels, dt=1 / 25, speeds=3, onsets=1, outliers=0.05, outlier_scale=30.0)
    z = {"z": torch.as_tensor(spike)}
    # Gaussian noise: the exact bank equals the closed form.
    exact_mean = float(msp.exact(gaussian).run(z).mean("e")[0, 0])
    gaussian_mean, _ = first_frame_posterior(gaussian, spike[0])
    assert exact_mean == pytest.approx(gaussian_mean, rel=1e-9)
    # The outlier mixture (Rao-Blackwellised SMC, 20 seeds): within 4 Monte Carlo standard errors of its closed form.
    robust_mean, robust_outlier = first_frame_posterior(robust, spike[0])
    runs = [msp.compile(robust, particles=2000, seed=s).run(z) for s in range(20)]
    means = np.array([float(r.mean("e")[0, 0]) for r in runs])
    outliers = np.array([float(r.marginal("o")[0, 1]) for r in runs])
    for estimate, truth in ((means, robust_mean), (outliers, robust_outlier)):
        assert abs(estimate.mean() - truth) < 4 * estimate.std(ddof=1) / np.sqrt(len(estimate)) + 1e-6
    # The frame is read as an outlier, so it moves the tracking error far less than under Gaussian noise.
    assert robust_outlier > 0.9
    assert abs(robust_mean) < 0.1 * abs(gaussian_mean)


def test_outlier_mixture_is_refused_by_the_exact_bank_with_the_way_out():
    recordings, labels = reaches(4)
    net = demos.build(recordings, labels, dt=1 / 25, outliers=0.05)
    assert net.nodes["o"].space.card == 2
    with pytest.raises(msp.ModelError, match="'o' changes over time at random.*approximate=True"):
        msp.exact(net)


def test_phase_variance_is_the_aligned_spread_at_each_phase():
    frames = np.linspace(0.0, 1.0, 41)[:, None]
    bump = np.where((frames > 0.4) & (frames < 0.6), 0.1, 0.0)
    warps = demos.warp_grid(1, 1, 1.0, 0.0)
    template, length, best, _ = demos.learn_template([frames + bump, frames - bump], warps, 41)
    variance = demos.phase_variance([frames + bump, frames - bump], template, length, warps, best)
    assert np.allclose(template, frames) and np.allclose(variance, bump**2, atol=1e-12)


def test_variance_widens_the_observation_noise_where_demonstrations_disagree():
    recordings, labels = reaches(6)
    plain = demos.build(recordings, labels, dt=1 / 25)
    wide = demos.build(recordings, labels, dt=1 / 25, variance=0.5)
    floor = float(plain.nodes["z"].cpd.scale.reshape(-1)[0])
    clock = wide.nodes["k"].space.card
    scale = wide.nodes["z"].cpd.scale.detach().numpy().reshape(2, len(wide.warps), clock, -1)[..., 0]   # (J, W, L)
    length = float(np.median([len(r) for r, y in zip(recordings, labels) if y == 0]))   # template 0's recordings
    spread = demos._at_phase(wide.template_variance[0], demos.phases(clock, length, wide.warps)).mean(-1)
    assert np.allclose(scale[0], np.sqrt(floor**2 + 0.5 * spread), rtol=1e-12)
    assert scale.max() > 3 * floor                                              # the movement's spread counts


def test_learned_warp_prior_counts_the_chosen_warps():
    assert np.allclose(demos.warp_prior(np.array([0, 0, 2]), 4, 1.0), [3 / 7, 1 / 7, 2 / 7, 1 / 7])
    recordings, labels = reaches(6)
    net = demos.build(recordings, labels, dt=1 / 25, warp_prior_count=0.5)
    table = net.nodes["w"].init.full_table([2]).detach().numpy()
    assert table.shape == (2, len(net.warps)) and np.allclose(table.sum(-1), 1.0)
    assert not np.allclose(table, 1.0 / len(net.warps))


@pytest.mark.parametrize("options, words", [
    ({"variance": -1.0}, "variance=-1.0; give a finite number >= 0"),
    ({"variance": float("nan")}, "variance=nan"),
    ({"warp_prior_count": -0.5}, "warp_prior_count=-0.5"),
    ({"warp_prior_count": "learned"}, "warp_prior_count='learned'"),
    ({"outliers": 1.0}, r"outliers=1.0; give the per-frame outlier probability in \[0, 1\)"),
    ({"outliers": True}, "outliers=True"),
    ({"outliers": 0.1, "outlier_scale": 0.5}, "outlier_scale=0.5; give how many times wider"),
])
def test_bad_noise_options_are_model_errors(options, words):
    recordings, labels = reaches(4)
    with pytest.raises(msp.ModelError, match=words):
        demos.build(recordings, labels, dt=1 / 25, **options)


def test_cross_validation_picks_by_held_out_accuracy_on_the_training_recordings():
    recordings, labels = reaches(8)
    chosen = demos.cross_validate(recordings, labels, dt=1 / 25, grid={"speeds": [1, 3], "onsets": [1]}, folds=2)
    assert chosen.accuracy.shape == (2, 5) and chosen.settings == [{"speeds": 1, "onsets": 1},
                                                                   {"speeds": 3, "onsets": 1}]
    key = [(-round(a.mean(), 12), -score.mean()) for a, score in zip(chosen.accuracy, chosen.log_score)]
    assert chosen.best == chosen.settings[key.index(min(key))] and chosen.accuracy[:, -1].min() > 0.5
    assert chosen.log_score.shape == (2, 5) and (chosen.log_score <= 1e-12).all()
    folds = demo_selection.stratified_folds(np.array([0, 1] * 4), 2, 0)
    assert sorted(np.concatenate(folds).tolist()) == list(range(8))
    assert all(len(f) == 4 and np.bincount(np.array([0, 1] * 4)[f]).tolist() == [2, 2] for f in folds)


@pytest.mark.parametrize("options, words", [
    ({"grid": {}}, "grid must map each build argument"),
    ({"grid": {"speeds": []}}, "non-empty list"),
    ({"grid": [1, 2]}, "dict of lists or a non-empty list of keyword dicts"),
    ({"grid": {"speeds": [1]}, "folds": 1}, "folds=1; give an integer from 2 to 3"),
    ({"grid": {"speeds": [1]}, "folds": 4}, "folds=4"),
    ({"grid": {"speeds": [1]}, "shares": (0.0, 0.5)}, r"shares=\(0.0, 0.5\); give shares of the recording in \(0, 1\]"),
    ({"grid": {"colour": [1]}, "folds": 2}, "setting {'colour': 1} is not a demos.build argument"),
])
def test_bad_cross_validation_arguments_are_model_errors(options, words):
    recordings, labels = reaches(6)
    with pytest.raises(msp.ModelError, match=words):
        demos.cross_validate(recordings, labels, dt=1 / 25, **options)


def test_a_one_recording_template_takes_its_noise_from_the_nearest_other_recording():
    profile = demonstrators.minimum_jerk(np.linspace(0, 1, 40))[:, None]
    warps = demos.warp_grid(1, 1, 1.0, 0.0)
    fitted = demos.action_templates([profile, profile + 0.05], 2, warps, 40)
    # Each template fits its own recording exactly; the other recording is 0.05 away at every frame.
    assert [round(f[3], 12) for f in fitted] == [0.05, 0.05]
    assert demos.learn_template([profile], warps, 40)[3] < 1e-12


def test_new_options_round_trip_through_a_file(tmp_path):
    recordings, labels = reaches(4)
    net = demos.build(recordings, labels, dt=1 / 25, speeds=3, onsets=1, variance=0.3, warp_prior_count=1.0,
                      outliers=0.05)
    loaded = demos.load(demos.save(net, tmp_path / "model.json"))
    assert sorted(loaded.nodes) == sorted(net.nodes) and "o" in loaded.nodes
    z = {"z": torch.as_tensor(recordings[0])}
    assert torch.allclose(msp.compile(net, particles=64, seed=0).run(z).marginal("i"),
                          msp.compile(loaded, particles=64, seed=0).run(z).marginal("i"))


def test_cli_fit_cross_validates_and_takes_the_noise_options(tmp_path, capsys):
    from motorsim_ppl.cli import main as cli

    recordings, labels = reaches(4)   # 2 per action: 2 folds, 24 settings
    np.savez(tmp_path / "demos.npz", *recordings)
    (tmp_path / "labels.txt").write_text("\n".join(map(str, labels)))
    common = ["fit", str(tmp_path / "demos.npz"), "--labels", str(tmp_path / "labels.txt"), "--steps", "0",
              "--fps", "25"]
    assert cli(common + ["--out", str(tmp_path / "a.json"), "--cross-validate", "--points", "16"]) == 0
    assert "cross-validation chose templates=" in capsys.readouterr().out
    assert cli(common + ["--out", str(tmp_path / "b.json"), "--variance", "0.3", "--warp-prior-count", "1",
                         "--outliers", "0.05"]) == 0
    assert "o" in demos.load(tmp_path / "b.json").nodes
    assert cli(common + ["--outliers", "2"]) == 1
    assert "outliers=2.0; give the per-frame outlier probability" in capsys.readouterr().err
