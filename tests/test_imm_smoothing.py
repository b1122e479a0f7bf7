"""RTS smoothing for the IMM filter (Kim's backward pass, ``inference/imm_bank.imm_smooth``).

Three checks: where the IMM is exact (modes that never switch) its smoother is the Kalman bank's
RTS smoother to 1e-10; an independent plain-loop numpy IMM + Kim smoother
(``tests/linear_oracle.imm_kim_reference``) gives the same numbers to 1e-10; and against the
exact smoother by enumeration of every mode path (``linear_oracle.switching_smoother``) it is
within the IMM's known approximation, and much closer than the filter is.
"""
from __future__ import annotations

import math

import linear_oracle
import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl.compiler.exact import imm_approximate
from motorsim_ppl.models import demonstrators, manoeuvring, reaching

STAY = 0.9
PARAMS = dict(rate=0.5, dt=0.5, process=0.05, sensor=0.5)


def manoeuvres(frames: int, seed: int, missing: tuple = ()) -> torch.Tensor:
    y = msp.simulate(manoeuvring.build(stay=STAY, **PARAMS), frames, seed=seed, dtype=torch.float64)["y"].clone()
    y[list(missing)] = math.nan
    return y


def oracle_inputs():
    modes = manoeuvring.transitions(PARAMS["rate"], PARAMS["dt"])
    H = np.concatenate([np.eye(2), np.zeros((2, 2))], 1)
    return (modes, PARAMS["process"] ** 2 * np.eye(4), np.array([0.0, 0.0, 5.0, 0.0]), np.eye(4), H,
            PARAMS["sensor"] ** 2 * np.eye(2), np.full(3, 1 / 3), STAY * np.eye(3) + (1 - STAY) / 3)


def total_variation(p, q):
    return 0.5 * np.abs(np.asarray(p) - np.asarray(q)).sum(-1)


def test_imm_smoother_equals_the_bank_rts_smoother_where_the_imm_is_exact():
    targets = demonstrators.layout(4)
    clip = demonstrators.human_reach(targets, 0, frames=40, seed=0, switch_to=3, switch_at=0.4, duration=0.9)
    z = clip.z.double().clone()
    z[torch.tensor(np.random.default_rng(0).random(40) < 0.2)] = math.nan
    bank = msp.exact(reaching.build(targets)).smooth({"z": z})
    # stay=1.0 never switches: msp.exact would pick the bank, so build the IMM explicitly.
    imm = imm_approximate(reaching.build(targets, stay=1.0)).smooth({"z": z})
    assert imm.method == "imm_approximate_smoothed"
    torch.testing.assert_close(imm.marginal("i"), bank.marginal("i"), rtol=0, atol=1e-10)
    for name in ("x", "u"):
        torch.testing.assert_close(imm.mean(name), bank.mean(name), rtol=0, atol=1e-10, equal_nan=True)
        torch.testing.assert_close(imm.cov(name), bank.cov(name), rtol=0, atol=1e-10, equal_nan=True)
    # The smoothed goal of a static model is its final filtering posterior at every frame.
    final = imm.marginal("i")[-1].expand(40, -1)
    torch.testing.assert_close(imm.marginal("i"), final, rtol=0, atol=1e-10)


@pytest.mark.parametrize("backward", ["expectation_correction", "kim"])
def test_imm_smoother_equals_a_plain_numpy_imm_and_backward_pass(backward):
    y = manoeuvres(12, seed=3, missing=(4, 5))
    filtered, smoothed, mean, cov = linear_oracle.imm_kim_reference(
        y.numpy(), *oracle_inputs(), correct=backward == "expectation_correction")
    engine = msp.exact(manoeuvring.build(stay=STAY, **PARAMS), approximate=True)
    result = engine.smooth({"y": y}, backward=backward)
    assert result.method == "imm_approximate_smoothed"
    np.testing.assert_allclose(engine.run({"y": y}).marginal("m").numpy(), filtered, rtol=0, atol=1e-10)
    np.testing.assert_allclose(result.marginal("m").numpy(), smoothed, rtol=0, atol=1e-10)
    total = np.einsum("tk,tkn->tn", smoothed, mean)
    centred = mean - total[:, None]
    total_cov = np.einsum("tk,tknm->tnm", smoothed, cov + centred[..., None] * centred[..., None, :])
    np.testing.assert_allclose(result.mean("x").numpy(), total, rtol=0, atol=1e-10)
    np.testing.assert_allclose(result.cov("x").numpy(), total_cov, rtol=0, atol=1e-10)
    assert float(result.log_evidence) == float(engine.run({"y": y}).log_evidence)


def test_an_unknown_backward_pass_is_a_model_error():
    engine = msp.exact(manoeuvring.build(stay=STAY, **PARAMS), approximate=True)
    with pytest.raises(msp.ModelError, match="backward must be one of"):
        engine.smooth({"y": manoeuvres(3, seed=0)}, backward="rts")


@pytest.fixture(scope="module")
def enumerated():
    y = manoeuvres(8, seed=3, missing=(5,))
    return y, linear_oracle.switching_smoother(y.numpy(), *oracle_inputs())


def test_imm_smoother_is_within_its_known_approximation_of_enumerated_smoothing(enumerated):
    """Against the exact smoother (all 3^8 mode paths), seed 3, 8 frames, frame 5 missing. Measured:
    TV of the smoothed mode marginal max 0.107, mean 0.035 (expectation correction); Kim's max 0.353,
    mean 0.082; the filter read as a smoother max 0.904, mean 0.321. Position error of the smoothed mean:
    0.14 (correction), 0.69 (Kim), 0.49 (filter), against a sensor sd of 0.5. The bounds sit ~40% above the measured
    correction's figures: the IMM merge has no analytic error bound to derive them from."""
    y, (marginal, mean, _) = enumerated
    engine = msp.exact(manoeuvring.build(stay=STAY, **PARAMS), approximate=True)
    corrected, kim = engine.smooth({"y": y}), engine.smooth({"y": y}, backward="kim")
    filtered = engine.run({"y": y})
    corrected_error = total_variation(corrected.marginal("m").numpy(), marginal)
    kim_error = total_variation(kim.marginal("m").numpy(), marginal)
    filtered_error = total_variation(filtered.marginal("m").numpy(), marginal)
    assert corrected_error.max() < 0.15 and corrected_error.mean() < 0.05
    assert corrected_error.mean() < kim_error.mean() / 2 < filtered_error.mean() / 6
    position = np.abs(corrected.mean("x").numpy()[:, :2] - mean[:, :2]).max()
    assert position < 0.25 < np.abs(kim.mean("x").numpy()[:, :2] - mean[:, :2]).max()


def test_compare_smooth_runs_against_the_imm_smoother(tmp_path):
    import json

    from motorsim_ppl.cli import main

    targets = demonstrators.layout(2)
    clip = demonstrators.human_reach(targets, 0, frames=20, seed=1, switch_to=1, switch_at=0.4, duration=0.9)
    net = reaching.build(targets, stay=0.95)
    result = msp.compare(net, {"z": clip.z}, methods=["rao_blackwell"], particles=[400], seeds=2, reference="imm",
                         smooth=True)
    assert result.smoothed and result.reference_kind == "imm"
    # The reference is the IMM's smoother, not its filter: the particle smoother sits closer to it.
    filtering = msp.compare(net, {"z": clip.z}, methods=["rao_blackwell"], particles=[400], seeds=2,
                            reference=msp.exact(net, approximate=True).smooth({"z": clip.z}), smooth=False)
    assert result.summary()[0]["mean_tv"] < 0.05 < filtering.summary()[0]["mean_tv"]
    assert main(["compare", "--model", "switching", "--smooth", "--methods", "rao_blackwell", "--particles", "50",
                 "--seeds", "1", "--frames", "12", "--out", str(tmp_path), "--no-plot"]) == 0
    record = json.loads((tmp_path / "compare.json").read_text())
    assert record["reference"]["smoothed"] is True
