"""``motorsim demo``: writes its figure and summary, exit codes 0 / 1 / 2."""
import json
import subprocess
import sys

import pytest

import motorsim_ppl as msp
from motorsim_ppl.cli import main
from motorsim_ppl.experiments import demo

TINY = ["--particles", "60", "--frames", "14", "--targets", "3"]


@pytest.mark.parametrize("extra", [[], ["--switch", "--proposal", "bootstrap"], ["--proposal", "optimal"]])
def test_demo_writes_figure_and_summary(tmp_path, capsys, extra):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--seed", "1", *TINY, *extra]) == 0
    printed = capsys.readouterr().out
    assert (out / "demo.png").stat().st_size > 10_000
    assert (out / "demo.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 14 and summary["particles"] == 60 and summary["targets"] == 3
    assert (summary["switch_frame"] is not None) == ("--switch" in extra)
    assert "smc:" in printed and "exact:" in printed and printed.count("\n") >= 14
    for decision in summary["smc_decisions"]:
        assert f"goal {decision['goal']} at frame {decision['frame']}, {decision['ms']:.0f} ms" in printed


def test_demo_clip_is_reproducible():
    _, first = demo.make_clip(5, True, seed=4, frames=None)
    _, second = demo.make_clip(5, True, seed=4, frames=None)
    assert first.z.shape == (50, 2) and first.switch_frame is not None
    assert bool((first.z == second.z).all()) and first.final_goal != int(first.goal[0])


@pytest.mark.parametrize("argv", [
    ["demo", "--targets", "1"],
    ["demo", "--targets", "many"],
    ["demo", "--particles", "0"],
    ["demo", "--proposal", "magic"],
    ["demo", "--frames", "1"],
])
def test_bad_arguments_exit_2(argv, capsys):
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    assert "error" in capsys.readouterr().err


def test_model_error_exits_1(tmp_path, monkeypatch, capsys):
    def broken(*args, **kwargs):
        raise msp.ModelError("reaching.build: targets must have shape (num_targets, dim)")

    monkeypatch.setattr(demo.reaching, "build", broken)
    assert main(["demo", "--out", str(tmp_path), *TINY]) == 1
    assert "targets must have shape" in capsys.readouterr().err


def test_unwritable_output_exits_1(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    assert main(["demo", "--out", str(blocker / "sub"), *TINY]) == 1
    assert "cannot create output folder" in capsys.readouterr().err


def test_console_entry_point_rejects_bad_arguments():
    done = subprocess.run([sys.executable, "-m", "motorsim_ppl.cli", "demo", "--targets", "0"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "--targets" in done.stderr


def test_switch_demo_says_whether_smc_followed_the_final_goal(tmp_path, capsys):
    from types import SimpleNamespace

    from motorsim_ppl.experiments.demo import final_verdict
    from motorsim_ppl.models import demonstrators

    assert main(["demo", "--out", str(tmp_path), "--switch", "--targets", "2", "--particles", "200",
                 "--proposal", "bootstrap"]) == 0
    out = capsys.readouterr().out
    assert "SMC followed the switch" in out or "SMC MISSED the final goal" in out or "SMC never decided" in out
    clip = demonstrators.human_reach(demonstrators.layout(2), 0, switch_to=1, frames=40, seed=1)
    stuck = SimpleNamespace(decisions=[SimpleNamespace(action=0, frame=12)])
    assert final_verdict(clip, stuck).startswith("SMC MISSED the final goal 1")
    assert final_verdict(clip, SimpleNamespace(decisions=[])).startswith("SMC never decided")
    moved = SimpleNamespace(decisions=[SimpleNamespace(action=0, frame=12), SimpleNamespace(action=1, frame=30)])
    assert final_verdict(clip, moved).startswith("SMC followed the switch")
