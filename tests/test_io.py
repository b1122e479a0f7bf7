"""``msp.io``: CSV, NumPy and C3D recordings round-trip; bad files get one clear ModelError."""
from __future__ import annotations

import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl.io import Recording
from motorsim_ppl.models import demonstrators

pytest.importorskip("ezc3d", reason="C3D needs ezc3d (pip install 'motorsim-ppl[io]')")


def marker_clip(seed=0, frames=40):
    """Two 3-D markers from a human-like reach, with markers dropped in some frames."""
    clip = demonstrators.human_reach(demonstrators.layout(5), 2, frames=frames, seed=seed)
    hand = np.column_stack([clip.path, np.full(frames, 0.05)])
    elbow = hand * 0.5 + np.array([0.0, -0.2, 0.1])
    z = np.column_stack([hand, elbow])
    dropped = {"hand": [5, 6, 7, 30], "elbow": [12, 13]}
    z[dropped["hand"], 0:3] = np.nan
    z[dropped["elbow"], 3:6] = np.nan
    names = [f"{m}_{a}" for m in ("hand", "elbow") for a in "xyz"]
    return Recording(torch.tensor(z), 25.0, "m", names), dropped


@pytest.mark.parametrize("suffix", [".csv", ".npz", ".c3d"])
def test_round_trip_equal_with_dropped_markers_nan_in_exactly_their_frames(tmp_path, suffix):
    recording, dropped = marker_clip()
    path = msp.io.save(recording, tmp_path / f"clip{suffix}")
    loaded = msp.io.load(path)
    assert loaded.names == recording.names and loaded.fps == 25.0 and loaded.units == "m"
    missing = torch.isnan(loaded.z)
    assert torch.equal(missing, torch.isnan(recording.z))
    for offset, marker in enumerate(("hand", "elbow")):
        frames = missing[:, 3 * offset:3 * offset + 3].all(1).nonzero().flatten().tolist()
        assert frames == dropped[marker]
    present = ~missing
    assert float((loaded.z[present] - recording.z[present]).abs().max()) < 1e-6   # metres


def test_two_dimensional_clip_round_trips_through_c3d(tmp_path):
    clip = demonstrators.human_reach(demonstrators.layout(5), 1, seed=3)
    recording = Recording(clip.z.double(), 25.0, "m", ["hand_x", "hand_y"])
    loaded = msp.io.load(msp.io.save(recording, tmp_path / "reach.c3d"))
    assert loaded.names == ["hand_x", "hand_y"]
    assert float((loaded.z - recording.z).abs().max()) < 1e-6


def test_marker_and_column_selection(tmp_path):
    recording, _ = marker_clip()
    path = msp.io.save(recording, tmp_path / "clip.c3d")
    hand = msp.io.load(path, markers="hand")
    assert hand.names == ["hand_x", "hand_y", "hand_z"]
    planar = msp.io.load(path, markers=["hand"], columns=["hand_x", "hand_y"])
    assert planar.z.shape == (40, 2)
    torch.testing.assert_close(planar.z, recording.z[:, :2], atol=1e-6, rtol=0, equal_nan=True)
    with pytest.raises(msp.ModelError, match=r"unknown marker\(s\) \['wrist'\].*\['hand', 'elbow'\]"):
        msp.io.load(path, markers="wrist")
    with pytest.raises(msp.ModelError, match="unknown column 'hand_w'"):
        msp.io.load(path, columns=["hand_w"])


def test_units_converted_to_metres(tmp_path):
    path = tmp_path / "mm.csv"
    path.write_text("x,y\n100,200\n110,,\n".replace(",,", ","))
    recording = msp.io.load(path, units="mm", fps=25)
    np.testing.assert_allclose(recording.z.numpy(), [[0.1, 0.2], [0.11, np.nan]])
    assert recording.meta["source_units"] == "mm"
    c3d = tmp_path / "mm.c3d"
    import ezc3d
    container = ezc3d.c3d()
    container["parameters"]["POINT"]["RATE"]["value"] = [100.0]
    container["parameters"]["POINT"]["LABELS"]["value"] = ("hand",)
    container["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    points = np.ones((4, 1, 3))
    points[:3, 0] = [[400.0, 410.0, 420.0], [10.0, 20.0, 30.0], [0.0, 0.0, 0.0]]
    container["data"]["points"] = points
    container.write(str(c3d))
    loaded = msp.io.load(c3d)
    np.testing.assert_allclose(loaded.z[:, 0].numpy(), [0.4, 0.41, 0.42], atol=1e-6)
    assert loaded.fps == 100.0 and loaded.meta["source_units"] == "mm"
    with pytest.raises(msp.ModelError, match="unknown units 'furlong'"):
        msp.io.load(path, units="furlong", fps=25)


def test_resampling_to_the_model_rate_keeps_gaps(tmp_path):
    times = np.arange(0, 1.0001, 0.01)              # 100 Hz for 1 s
    x = np.sin(times)
    x[37:41] = np.nan                               # a 40 ms gap
    path = tmp_path / "fast.csv"
    path.write_text("time,x\n" + "\n".join(f"{t:.4f},{'' if np.isnan(v) else v}" for t, v in zip(times, x)))
    recording = msp.io.load(path, fps=25)
    assert recording.fps == 25.0 and recording.z.shape == (26, 1) and recording.meta["resampled"]
    grid = np.arange(26) / 25
    expected = np.sin(grid)
    expected[(grid > 0.36 + 1e-9) & (grid < 0.41 - 1e-9)] = np.nan   # 0.36 is sample 36 itself: kept
    np.testing.assert_allclose(recording.z[:, 0].numpy(), expected, atol=1e-9)
    jittered = times + np.where(np.arange(len(times)) % 2, 0.002, 0.0)
    path.write_text("t,x\n" + "\n".join(f"{t:.4f},{np.sin(t)}" for t in jittered))
    recording = msp.io.load(path, fps=25)
    np.testing.assert_allclose(recording.z[:, 0].numpy(), np.sin(grid), atol=2e-4)   # linear interpolation error


def test_csv_header_detection_and_comments(tmp_path):
    path = tmp_path / "plain.csv"
    path.write_text("# exported by a tracker\n0.1;0.2\n0.3;nan\n\n0.5;0.6\n")
    recording = msp.io.load(path, fps=25)
    assert recording.names == ["c0", "c1"] and recording.z.shape == (3, 2)
    assert bool(torch.isnan(recording.z[1, 1])) and not recording.meta["header"]
    path.write_text("frame\thand_x\thand_y\n0\t1\t2\n1\t3\t4\n")
    recording = msp.io.load(path, fps=25, columns=["hand_y"])
    assert recording.names == ["hand_y"] and recording.z[:, 0].tolist() == [2.0, 4.0]


@pytest.mark.parametrize("content, match", [
    ("", "empty"),
    ("# only a comment\n", "empty"),
    ("x,y\n", "header but no data rows"),
    ("x,y\n1,2\n3\n", "line 3 has 1 fields but the header/first row has 2"),
    ("x,y\n1,2\n3,abc\n", "line 3 has a non-numeric field 'abc'"),
    ("time,x\n0.0,1\n0.08,2\n0.04,3\n", "not strictly increasing at frame 2"),
    ("time,x\n0.0,1\n,2\n", "time stamp of frame 1 is missing"),
    ("x,y\n1,inf\n", "infinite"),
])
def test_bad_csv_files_raise_clear_model_errors(tmp_path, content, match):
    path = tmp_path / "bad.csv"
    path.write_text(content)
    with pytest.raises(msp.ModelError, match=match):
        msp.io.load(path, fps=25)


def test_bad_files_of_other_formats(tmp_path):
    with pytest.raises(msp.ModelError, match="no such file"):
        msp.io.load(tmp_path / "absent.csv")
    with pytest.raises(msp.ModelError, match="unknown recording format '.xyz'"):
        msp.io.load(tmp_path / "clip.xyz")
    (tmp_path / "junk.c3d").write_bytes(b"not a c3d file at all")
    with pytest.raises(msp.ModelError, match="junk.c3d"):
        msp.io.load(tmp_path / "junk.c3d")
    np.save(tmp_path / "cube.npy", np.zeros((2, 3, 4, 5)))
    with pytest.raises(msp.ModelError, match=r"shape \(2, 3, 4, 5\)"):
        msp.io.load(tmp_path / "cube.npy", fps=25)
    np.save(tmp_path / "frames.npy", np.zeros((10, 2)))
    assumed = msp.io.load(tmp_path / "frames.npy")          # no rate in the file: the paper's 25 fps, said so
    assert assumed.fps == 25.0 and assumed.meta["fps_assumed"]
    assert not msp.io.load(tmp_path / "frames.npy", source_fps=50).meta["fps_assumed"]
    np.savez(tmp_path / "names.npz", z=np.zeros((4, 2)), names=np.array(["a", "b", "c"]), fps=25.0)
    with pytest.raises(msp.ModelError, match="3 names for 2 columns"):
        msp.io.load(tmp_path / "names.npz")


def test_npy_markers_by_axes_and_source_rate(tmp_path):
    array = np.arange(4 * 2 * 3, dtype=float).reshape(4, 2, 3)
    np.save(tmp_path / "markers.npy", array)
    recording = msp.io.load(tmp_path / "markers.npy", source_fps=50, fps=25, markers="m1")
    assert recording.names == ["m1_x", "m1_y", "m1_z"] and recording.z.shape == (2, 3)
    np.testing.assert_allclose(recording.z.numpy(), array[::2, 1])


def test_a_loaded_recording_runs_through_the_engines(tmp_path):
    from motorsim_ppl.models import reaching

    targets = demonstrators.layout(3)
    clip = demonstrators.human_reach(targets, 2, seed=5)
    recording = Recording(clip.z.double(), 25.0, "m", ["hand_x", "hand_y"])
    loaded = msp.io.load(msp.io.save(recording, tmp_path / "reach.csv"))
    posterior = msp.exact(reaching.build(targets)).run(loaded.observations()).marginal("i")
    assert msp.recognize(posterior).winner == 2
