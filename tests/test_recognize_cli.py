"""``motorsim recognize``: the example recording gives the right goal and frame; bad input is exit 2, one line."""
from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl.cli import main
from motorsim_ppl.models import demonstrators, reaching

pytest.importorskip("ezc3d", reason="C3D needs ezc3d (pip install 'motorsim-ppl[io]')")

DATA = Path(__file__).resolve().parent.parent / "examples" / "data"


def _make_data():
    spec = importlib.util.spec_from_file_location("make_data", DATA / "make_data.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def expected_decision():
    """The decision computed in memory from the demonstrator itself (not from the files)."""
    module = _make_data()
    targets = demonstrators.layout(5)
    clip = demonstrators.human_reach(targets, module.GOAL, frames=module.FRAMES, seed=module.SEED)
    z = clip.z.double().clone()
    z[module.DROPPED] = float("nan")
    posterior = msp.exact(reaching.build(targets)).run({"z": z}).marginal("i")
    return module.GOAL, msp.recognize(posterior)


def test_example_files_are_what_the_script_writes(tmp_path):
    _make_data().make(tmp_path)
    for name in ("reach.csv", "targets.csv", "truth.json"):
        assert (tmp_path / name).read_text() == (DATA / name).read_text(), f"regenerate examples/data ({name})"
    shipped, fresh = msp.io.load(DATA / "reach.c3d"), msp.io.load(tmp_path / "reach.c3d")
    torch.testing.assert_close(shipped.z, fresh.z, equal_nan=True)


def test_recognize_example_csv_prints_right_goal_and_frame(tmp_path, capsys):
    goal, recognition = expected_decision()
    assert recognition.winner == goal
    code = main(["recognize", str(DATA / "reach.csv"), "--targets", str(DATA / "targets.csv"), "--out", str(tmp_path)])
    printed = capsys.readouterr().out
    assert code == 0
    assert f"(index {goal}) at frame {recognition.frame} " in printed
    document = json.loads((tmp_path / "posterior.json").read_text())     # strict JSON: NaN would not parse as null
    assert document["decision"] == {"goal": goal, "label": "left", "frame": recognition.frame,
                                    "ms": 40.0 * recognition.frame}
    assert len(document["posterior"]) == 38 and all(abs(sum(row) - 1) < 1e-9 for row in document["posterior"])
    assert (tmp_path / "posterior.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_recognize_c3d_with_marker_columns_and_smc(tmp_path, capsys):
    goal, recognition = expected_decision()
    code = main(["recognize", str(DATA / "reach.c3d"), "--targets", str(DATA / "targets.csv"), "--columns",
                 "hand_x,hand_y", "--engine", "smc", "--particles", "2000", "--out", str(tmp_path), "--no-plot"])
    printed = capsys.readouterr().out
    assert code == 0 and f"(index {goal})" in printed
    frame = json.loads((tmp_path / "posterior.json").read_text())["decision"]["frame"]
    assert abs(frame - recognition.frame) <= 2     # SMC at 2,000 particles vs exact


def test_recognize_with_a_saved_model_spec_and_nan_as_null(tmp_path, capsys):
    targets = demonstrators.layout(5)
    spec = reaching.build(targets).save(tmp_path / "model.json")
    recording = msp.io.Recording(torch.full((8, 2), float("nan"), dtype=torch.float64), 25.0, "m", ["x", "y"])
    recording.z[0] = 0.0
    path = msp.io.save(recording, tmp_path / "still.npz")
    code = main(["recognize", str(path), "--model", str(spec), "--out", str(tmp_path / "out")])
    assert code == 3 and "undecided" in capsys.readouterr().out
    text = (tmp_path / "out" / "posterior.json").read_text()
    assert "NaN" not in text and json.loads(text)["decision"] is None


@pytest.mark.parametrize("setup, fragment", [
    (lambda d: (d / "empty.csv").write_text(""), "the file is empty"),
    (lambda d: (d / "empty.csv").write_text("time,x,y\n0,1,2\n0,1,2\n"), "not strictly increasing at frame 1"),
    (lambda d: (d / "empty.csv").write_text("x,y,w\n1,2,3\n"), "has 3 columns"),
    (lambda d: (d / "empty.csv").write_text("x,y\n1,2\n1,2,3\n"), "line 3 has 3 fields"),
])
def test_bad_recordings_exit_2_with_one_line(tmp_path, setup, fragment):
    setup(tmp_path)
    done = subprocess.run([sys.executable, "-m", "motorsim_ppl.cli", "recognize", str(tmp_path / "empty.csv"),
                           "--targets", str(DATA / "targets.csv"), "--out", str(tmp_path / "out")],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("motorsim recognize: error:") and fragment in lines[0]
    assert "Traceback" not in done.stderr


def test_bad_arguments_exit_2(tmp_path, capsys):
    assert main(["recognize", str(DATA / "reach.csv"), "--targets", str(tmp_path / "none.csv")]) == 2
    assert "no such targets file" in capsys.readouterr().err
    assert main(["recognize", str(tmp_path / "none.csv"), "--targets", str(DATA / "targets.csv")]) == 2
    (tmp_path / "model.json").write_text("{not json")
    assert main(["recognize", str(DATA / "reach.csv"), "--model", str(tmp_path / "model.json")]) == 2
    assert "not a DBN spec" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:       # argparse: neither --model nor --targets
        main(["recognize", str(DATA / "reach.csv")])
    assert exit_info.value.code == 2
    np.save(tmp_path / "raw.npy", np.zeros((5, 2)))
    assert main(["recognize", str(tmp_path / "raw.npy"), "--targets", str(DATA / "targets.csv"),
                 "--node", "zz", "--out", str(tmp_path)]) == 2


def test_recognize_at_another_frame_rate_builds_the_model_at_that_rate(tmp_path, capsys):
    code = main(["recognize", str(DATA / "reach.csv"), "--targets", str(DATA / "targets.csv"), "--fps", "50",
                 "--out", str(tmp_path), "--no-plot"])
    document = json.loads((tmp_path / "posterior.json").read_text())
    # 38 frames at 25 fps resampled to 75 at 50; the model steps at dt = 20 ms. Its noise scales are per frame
    # (fitted at 25 fps), so the decision may differ: the default rate is the model's own.
    assert code in (0, 3) and document["fps"] == 50.0 and document["frames"] == 75
    assert main(["recognize", str(DATA / "reach.csv"), "--targets", str(DATA / "targets.csv"), "--fps", "0"]) == 2
