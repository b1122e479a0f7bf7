"""msp.compare and `motorsim compare`: exact-vs-SMC figures, files and exit codes."""
from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl.cli import main
from motorsim_ppl.experiments.compare import frame_errors, intention_hmm
from motorsim_ppl.models import demonstrators, reaching


@pytest.fixture(scope="module")
def hmm_problem():
    net = intention_hmm()
    sample = msp.simulate(net, 20, seed=3)
    observations = sample["o"].clone()
    observations[::5] = -1
    return net, {"o": observations}


def test_frame_errors_on_known_marginals():
    exact = torch.tensor([[math.nan, math.nan], [0.5, 0.5], [1.0, 0.0]], dtype=torch.float64)
    estimate = torch.tensor([[0.3, 0.7], [0.5, 0.5], [0.75, 0.25]], dtype=torch.float64)
    tv, kl = frame_errors(exact, estimate, kl_floor=1e-10)
    assert math.isnan(tv[0]) and math.isnan(kl[0])
    np.testing.assert_allclose(tv[1:], [0.0, 0.25])
    np.testing.assert_allclose(kl[1:], [0.0, -math.log(0.75)])
    # No particle on a value the exact answer gives mass: KL is finite through the floor.
    _, kl = frame_errors(torch.tensor([[0.5, 0.5]]), torch.tensor([[1.0, 0.0]]), kl_floor=1e-10)
    np.testing.assert_allclose(kl, [0.5 * math.log(0.5) + 0.5 * math.log(0.5 / 1e-10)])


def test_compare_rows_table_and_files(hmm_problem, tmp_path):
    net, observations = hmm_problem
    result = msp.compare(net, observations, methods=["bootstrap", "optimal"], particles=[20, 200], seeds=[0, 1])
    assert result.exact_method == "discrete_forward"
    assert len(result.runs) == 2 * 2 * 2          # particles x seeds x nodes (j, a); optimal skipped
    assert "optimal" in result.skipped
    for row in result.runs:
        assert 0.0 <= row["mean_tv"] <= row["max_tv"] <= 1.0 and row["mean_kl"] >= 0.0 and row["wall_time_s"] > 0
    table = result.table()
    assert "bootstrap" in table and "skipped optimal" in table and "discrete_forward" in table
    paths = result.save(tmp_path)
    with paths["csv"].open() as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == len(result.runs) and set(rows[0]) >= {"method", "particles", "mean_tv", "mean_kl",
                                                               "log_evidence_error", "wall_time_s"}
    record = json.loads(paths["json"].read_text())
    assert len(record["traces"]) == len(result.runs) and len(record["traces"][0]["tv"]) == 20
    assert paths["png"].stat().st_size > 10_000


@pytest.mark.stat
def test_errors_shrink_with_particles(hmm_problem):
    """Mean TV falls like P^-1/2: 50x the particles must at least halve it (expected: /7)."""
    net, observations = hmm_problem
    summary = msp.compare(net, observations, methods=["bootstrap"], particles=[20, 1000], seeds=3).summary()
    by_particles = {}
    for row in summary:
        by_particles.setdefault(row["particles"], []).append(row["mean_tv"])
    assert np.mean(by_particles[1000]) < 0.5 * np.mean(by_particles[20])


def test_compare_on_the_reaching_model_uses_the_kalman_bank():
    targets = demonstrators.layout(2)
    clip = demonstrators.human_reach(targets, 1, frames=12, seed=0)
    result = msp.compare(reaching.build(targets), clip.observations, methods=["rao_blackwell"], particles=[8],
                         seeds=1)
    assert result.exact_method == "kalman_bank"
    assert [row["node"] for row in result.runs] == ["i"]        # the one-valued context is left out
    assert result.runs[0]["mean_tv"] < 0.05


def test_compare_runs_the_optimal_proposal_with_and_without_sqmc():
    targets = demonstrators.layout(5)
    clip = demonstrators.human_reach(targets, 3, seed=2)
    result = msp.compare(reaching.build(targets), clip.observations, methods=["optimal", "optimal_iid"],
                         particles=[500], seeds=2)
    tv = {m: np.mean([r["mean_tv"] for r in result.runs if r["method"] == m]) for m in ("optimal", "optimal_iid")}
    assert set(tv) == {"optimal", "optimal_iid"} and tv["optimal"] < tv["optimal_iid"] < 0.1


def test_compare_refuses_models_without_an_exact_engine(fn_chain):
    net = fn_chain
    with pytest.raises(msp.ModelError, match="'h'"):
        msp.compare(net, {"o": np.array([0, 1])})


@pytest.mark.parametrize("options, fragment", [(dict(methods=["greedy"]), "unknown method"),
                                                (dict(particles=[0]), "positive integers"),
                                                (dict(seeds=0), "seeds")])
def test_compare_rejects_bad_arguments(hmm_problem, options, fragment):
    net, observations = hmm_problem
    with pytest.raises(msp.ModelError, match=fragment):
        msp.compare(net, observations, **options)


def test_cli_help_lists_the_options(capsys):
    with pytest.raises(SystemExit) as stop:
        main(["compare", "--help"])
    assert stop.value.code == 0
    text = capsys.readouterr().out
    for option in ("--out", "--methods", "--particles", "--seeds", "--spec", "Exit codes"):
        assert option in text


def test_cli_writes_table_and_files(tmp_path, capsys):
    code = main(["compare", "--model", "hmm", "--frames", "12", "--particles", "10,40", "--seeds", "2",
                 "--out", str(tmp_path / "out")])
    assert code == 0
    out = capsys.readouterr().out
    assert "mean TV" in out and "bootstrap" in out
    assert {p.name for p in (tmp_path / "out").iterdir()} == {"compare.csv", "compare.json", "compare.png"}


def test_cli_with_a_saved_spec_and_observations(tmp_path, capsys):
    net = intention_hmm()
    spec = net.save(tmp_path / "net.json")
    np.savez(tmp_path / "obs.npz", o=np.array([0, 3, -1, 2, 1]))
    code = main(["compare", "--spec", str(spec), "--observations", str(tmp_path / "obs.npz"), "--particles", "10",
                 "--seeds", "1", "--no-plot", "--out", str(tmp_path / "out")])
    assert code == 0
    assert not (tmp_path / "out" / "compare.png").exists()
    assert "intention-hmm" in json.loads((tmp_path / "out" / "compare.json").read_text())["net"]


@pytest.mark.parametrize("arguments, code", [(["--particles", "0"], 2), (["--methods", "greedy"], 2),
                                             (["--spec", "no-such-file.json"], 1), (["--frames", "0"], 1),
                                             (["--observations", "x.txt", "--model", "hmm"], 1)])
def test_cli_exit_codes(tmp_path, capsys, arguments, code):
    argv = ["compare", *arguments, "--out", str(tmp_path / "out"), "--seeds", "1", "--particles", "5"]
    if "--particles" in arguments:
        argv = ["compare", *arguments, "--out", str(tmp_path / "out"), "--seeds", "1"]
    try:
        result = main(argv)
    except SystemExit as stop:
        result = stop.code
    assert result == code
    assert "error" in capsys.readouterr().err


def test_reference_kinds_are_named_in_the_table(hmm_problem):
    net, observations = hmm_problem
    exact = msp.compare(net, observations, methods=["bootstrap"], particles=[50], seeds=1)
    assert exact.reference_kind == "exact" and exact.table().startswith("reference: exact (discrete_forward)")
    given = msp.exact(net).run(observations)
    from_result = msp.compare(net, observations, methods=["bootstrap"], particles=[50], seeds=1, reference=given)
    assert from_result.reference_kind == "result" and "a given result" in from_result.table()
    assert from_result.runs[0]["mean_tv"] == pytest.approx(exact.runs[0]["mean_tv"], abs=1e-12)
    long_run = msp.compile(net, particles=20000, seed=9)
    engine = msp.compare(net, observations, methods=["bootstrap"], particles=[50], seeds=1, reference=long_run)
    assert engine.reference_kind == "engine" and "CompiledSMC" in engine.table()
    # The 20,000-particle reference is itself within Monte Carlo error of exact, so the errors agree.
    assert engine.runs[0]["mean_tv"] == pytest.approx(exact.runs[0]["mean_tv"], abs=0.03)
    with pytest.raises(msp.ModelError, match="unknown reference"):
        msp.compare(net, observations, methods=["bootstrap"], particles=[50], seeds=1, reference="oracle")
    with pytest.raises(msp.ModelError, match="reference must be"):
        msp.compare(net, observations, methods=["bootstrap"], particles=[50], seeds=1, reference=3)


def test_switching_model_compares_against_the_imm_filter():
    targets = demonstrators.layout(2)
    net = reaching.build(targets, stay=0.97)
    clip = demonstrators.human_reach(targets, 0, frames=20, seed=1, switch_to=1)
    with pytest.raises(msp.ModelError, match="approximate=True"):
        msp.compare(net, {"z": clip.z}, methods=["rao_blackwell"], particles=[50], seeds=1)
    result = msp.compare(net, {"z": clip.z}, methods=["rao_blackwell"], particles=[50], seeds=2, reference="imm")
    assert result.reference_kind == "imm" and "IMM filter (imm_approximate, approximate)" in result.table()
    assert result.summary()[0]["mean_tv"] < 0.1


def test_smoothed_comparison_against_forward_backward(hmm_problem, tmp_path):
    net, observations = hmm_problem
    result = msp.compare(net, observations, methods=["bootstrap"], particles=[100, 2000], seeds=2, smooth=True)
    assert result.smoothed and "smoothing p(n_t | obs_0:T-1)" in result.table()
    tv = {row["particles"]: row["mean_tv"] for row in result.summary() if row["node"] == "a"}
    assert tv[2000] < tv[100]
    assert main(["compare", "--model", "hmm", "--smooth", "--particles", "50", "100", "--seeds", "1",
                 "--frames", "10", "--out", str(tmp_path), "--no-plot"]) == 0
    record = json.loads((tmp_path / "compare.json").read_text())
    assert record["reference"]["smoothed"] is True and {r["particles"] for r in record["runs"]} == {50, 100}
