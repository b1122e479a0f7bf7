"""``motorsim reproduce`` (issue 9): a tiny end-to-end run, its records, and regenerating a figure from them."""
import json

import numpy as np
import pytest

from motorsim_ppl.cli import main
from motorsim_ppl.experiments import reproduce, sweep

TINY = ["--clips", "2", "--particles", "100", "--workers", "0", "--seed", "3"]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    assert main(["reproduce", "--quick", "--out", str(out), *TINY]) == 0
    return out, json.loads((out / "results.json").read_text())


def test_writes_results_figures_and_report(tiny_run):
    out, results = tiny_run
    for name in results["figures"]:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and (out / name).stat().st_size > 10_000
    assert len(results["figures"]) >= 2
    report = (out / "report.md").read_text()
    assert "## Response times at threshold 0.7" in report and "5% of the total number of models" in report
    for name in sweep.PAPER_CONDITIONS:
        assert f"| {name} |" in report


def test_results_cover_the_four_conditions(tiny_run):
    _, results = tiny_run
    conditions = results["conditions"]
    assert {(conditions[n]["num_targets"], conditions[n]["switch"]) for n in sweep.PAPER_CONDITIONS} == \
        {(2, False), (2, True), (5, False), (5, True)}
    for name in sweep.PAPER_CONDITIONS:
        entry = conditions[name]
        assert len(entry["clips"]) == 2
        for method in reproduce.PAPER_METHODS:
            record = entry["methods"][method]
            assert set(record["response_frames"]) == {"0.5", "0.6", "0.7", "0.8", "0.9"}
            for frames, ms in zip(record["response_frames"]["0.7"], record["response_ms"]["0.7"]):
                assert (frames is None and ms is None) or ms == pytest.approx(40.0 * frames)
        smc = entry["methods"]["smc"]
        assert len(smc["active_fraction"]) == entry["frames"] and 0 < smc["active_fraction_at_20"] <= 1
        assert set(entry["smc_minus_ideal"]) == {"0.5", "0.6", "0.7", "0.8", "0.9"}
    grid = conditions["grid/no-switch"]
    assert grid["num_targets"] == 121 and grid["methods"]["bootstrap"]["active_fraction_at_20"] is not None


def test_parameters_are_recorded(tiny_run):
    _, results = tiny_run
    parameters = results["parameters"]
    assert parameters["settings"]["clips"] == 2 and parameters["settings"]["particles"] == 100
    assert parameters["settings"]["seed"] == 3 and parameters["settings"]["quick"] is True
    assert parameters["reaching_model"]["sigma_i"] == 0.3 and "KLNovelty" in parameters["novelty"]["detector"]
    assert results["run"]["command"] and results["run"]["wall_time_s"] > 0
    clip = results["conditions"]["complex/switch"]["clips"][1]
    assert clip["seed"] == [3, sweep.condition("complex/switch").code, 1] and clip["switch_frame"] is not None


def test_figure_two_regenerates_from_the_record(tiny_run):
    """Re-running the recorded task from its recorded seed and settings gives the plotted posterior bit for bit."""
    _, results = tiny_run
    settings, data = results["parameters"]["settings"], results["figure2"]
    task = sweep.Task(data["condition"], "smc", settings["particles"], settings["seed"], settings["clips"],
                      tuple(settings["thresholds"]), settings["hold"], keep_posteriors=True)
    again = sweep.run_task(task)["posterior"][data["clip"]]
    assert np.array_equal(again, np.array(data["smc_posterior"], dtype=np.float32))


@pytest.mark.parametrize("argv", [["--clips", "0"], ["--particles", "-5"], ["--clips", "many"]])
def test_bad_arguments_exit_2(argv, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["reproduce", *argv])
    assert exit_info.value.code == 2
    assert "reproduce" in capsys.readouterr().err


def test_quick_and_default_settings():
    assert reproduce.Settings().particles == 500 and reproduce.Settings().clips == 30
    assert reproduce.QUICK.quick and reproduce.QUICK.clips < 30


def test_human_like_condition_beside_the_papers(tiny_run):
    """Issue 14: every paper condition again under the second-order inverse model, SMC and its exact observer."""
    out, results = tiny_run
    assert results["parameters"]["settings"]["inverse"] == "second_order"
    for name in sweep.PAPER_CONDITIONS:
        entry = results["conditions"][f"{name} (second_order)"]
        assert entry["inverse"] == "second_order" and set(entry["methods"]) == {"smc", "ideal"}
        assert entry["methods"]["ideal"]["engine"] in ("kalman_bank", "switch_time_bank")
    report = (out / "report.md").read_text()
    assert "## Human-like inverse model (second_order)" in report
    assert "| complex/no-switch | ideal |" in report
