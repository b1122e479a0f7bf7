"""The examples run with tiny arguments and print what they promise."""
import importlib.util
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def load(name: str):
    spec = importlib.util.spec_from_file_location(f"example_{name}", EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_custom_dbn_matches_exact(capsys):
    assert load("custom_dbn").main(["--particles", "200", "--frames", "15"]) == 0
    printed = capsys.readouterr().out
    assert "exact: p(s_T" in printed and printed.count("mean TV to exact") == 3
    assert "SMC exact_bank" in printed      # the default on a static regime: the exact bank
    # The Rao-Blackwellised filter of a static regime is exact up to float rounding.
    last = [line for line in printed.splitlines() if "rao_blackwell" in line][0]
    assert float(last.rsplit(" ", 1)[-1]) < 1e-3


def test_custom_dbn_switching_has_no_exact_engine(capsys):
    assert load("custom_dbn").main(["--particles", "100", "--frames", "10", "--stay", "0.9"]) == 0
    printed = capsys.readouterr().out
    assert "no exact engine" in printed and "'s'" in printed and "SMC bootstrap" in printed


@pytest.mark.parametrize("plot", [False, True])
def test_reaching_example(tmp_path, capsys, plot):
    argv = ["--targets", "3", "--particles", "100", "--frames", "20", "--goal", "1"]
    if plot:
        argv += ["--plot", str(tmp_path / "reach.png")]
    assert load("reaching").main(argv) == 0
    printed = capsys.readouterr().out
    assert "exact:" in printed and "mean TV(SMC, exact)" in printed
    assert (tmp_path / "reach.png").exists() == plot


def test_learn_from_demos_example(capsys):
    assert load("learn_from_demos").main(["--targets", "2", "--train", "4", "--test", "1", "--steps", "1",
                                  "--particles", "16"]) == 0
    assert "recognised correctly" in capsys.readouterr().out
