"""models.demos: templates learned from recordings, time warps, the DBN it declares, files and the CLI."""
import numpy as np
import pytest
import torch
from demo_recordings import human_like_recordings as reaches

import motorsim_ppl as msp
from motorsim_ppl.cli import main as cli
from motorsim_ppl.models import demonstrators, demos


def test_build_learns_one_template_per_action_ending_at_its_target():
    layout, recordings, labels = reaches(12)
    net = demos.build(recordings, ["left" if y else "right" for y in labels], dt=1 / 25)
    assert net.labels == ["left", "right"] and net.nodes["i"].space.card == 2
    assert net.templates.shape == (2, 32, 2)
    # Label "left" is goal 1, "right" goal 0 (sorted labels): each template starts at rest and ends at its target.
    for action, goal in ((0, 1), (1, 0)):
        assert np.linalg.norm(net.templates[action, -1] - layout[goal]) < 0.03
        assert np.linalg.norm(net.templates[action, 0]) < 0.03
    smc = msp.compile(net, particles=64, seed=0)
    marginal = smc.run({"z": torch.as_tensor(recordings[0])}).marginal("i")
    assert tuple(marginal.shape) == (len(recordings[0]), 2) and float(marginal[-1, 1]) > 0.9   # goal 0 = "right"


def test_time_warp_explains_a_slower_later_demonstration():
    profile = demonstrators.minimum_jerk(np.linspace(0, 1, 40))[:, None]
    warps = demos.warp_grid(5, 3, 1.25, 0.15)
    template, length, best, _ = demos.learn_template([profile, profile], warps, 32)
    slow = demonstrators.minimum_jerk((np.arange(50) - 6) / (1.25 * 39))[:, None]
    s = demos.phases(50, length, warps)
    errors = ((demos._at_phase(template, s) - slow[None]) ** 2).sum((-1, -2))
    rate, shift = warps[int(np.argmin(errors))]
    assert rate == pytest.approx(1.25) and shift == pytest.approx(0.15)
    assert errors.min() < 1e-3 * errors[len(warps) // 2]   # the unwarped template does not explain it


def test_templates_per_action_split_styles():
    layout, recordings, labels = reaches(12, targets=2)
    net = demos.build(recordings, labels, dt=1 / 25, templates=2)
    assert net.nodes["j"].space.card == 4 and net.nodes["i"].space.card == 2


def test_model_saves_with_its_labels(tmp_path):
    _, recordings, labels = reaches(6)
    net = demos.build(recordings, [f"a{y}" for y in labels], dt=1 / 25)
    path = demos.save(net, tmp_path / "model.json")
    loaded = demos.load(path)
    assert loaded.labels == ["a0", "a1"] and isinstance(msp.DBN.load(path), msp.DBN)
    z = {"z": torch.as_tensor(recordings[1])}
    assert torch.allclose(msp.compile(net, particles=32, seed=0).run(z).marginal("i"),
                          msp.compile(loaded, particles=32, seed=0).run(z).marginal("i"))


@pytest.mark.parametrize("recordings, labels, words", [
    ([np.zeros((5, 2)), np.zeros((6, 3))], [0, 1], "recording 1 has dimension 3"),
    ([np.zeros((5, 2)), np.full((6, 2), np.nan)], [0, 1], "recording 1 has 0 observed frames"),
    ([np.zeros((5, 2)), np.zeros((6, 2))], [0], "1 labels for 2 recordings"),
    ([np.zeros((5, 2)), np.zeros((6, 2))], [0, 0], "recognition needs two actions"),
    ([], [], "non-empty list"),
])
def test_bad_recordings_are_model_errors(recordings, labels, words):
    with pytest.raises(msp.ModelError, match=words):
        demos.build(recordings, labels, dt=1 / 25)


def test_cli_fit_writes_a_model(tmp_path, capsys):
    _, recordings, labels = reaches(4)
    np.savez(tmp_path / "demos.npz", *recordings)
    (tmp_path / "labels.txt").write_text("\n".join(map(str, labels)))
    out = tmp_path / "model.json"
    assert cli(["fit", str(tmp_path / "demos.npz"), "--labels", str(tmp_path / "labels.txt"), "--out", str(out),
                "--steps", "1", "--particles", "16", "--fps", "25"]) == 0
    assert demos.load(out).labels == [0, 1] and "wrote" in capsys.readouterr().out
    assert cli(["fit", str(tmp_path / "missing.npz"), "--labels", str(tmp_path / "labels.txt")]) == 1
    assert "does not exist" in capsys.readouterr().err
