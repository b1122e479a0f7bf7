"""Regenerate the example recordings in this folder (run from anywhere; writes next to this file).

A human-like minimum-jerk reach (``models/demonstrators.py``, not the model's own
dynamics) toward target 3 of 5, two markers (the hand and a 3-D wrist) with
the hand dropped for a few frames, written by the project's own writers
(``msp.io.save``): ``reach.csv`` (the hand in the plane), ``reach.c3d`` (both
markers in 3-D, millimetres as a lab file would be) and ``targets.csv``.
``truth.json`` records what was generated.

    python examples/data/make_data.py
    motorsim recognize examples/data/reach.csv --targets examples/data/targets.csv
    motorsim recognize examples/data/reach.c3d --targets examples/data/targets.csv --columns hand_x,hand_y
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

import motorsim_ppl as msp
from motorsim_ppl.io import Recording
from motorsim_ppl.models import demonstrators

HERE = Path(__file__).resolve().parent
GOAL, SEED, FRAMES = 3, 16, 38
DROPPED = [9, 10, 11]            # frames where the hand marker is lost (occluded)


def make(out: Path = HERE) -> dict:
    targets = demonstrators.layout(5)
    clip = demonstrators.human_reach(targets, GOAL, frames=FRAMES, seed=SEED)
    hand = clip.z.double().numpy().copy()
    hand[DROPPED] = np.nan
    planar = Recording(torch.tensor(hand), demonstrators.FPS, "m", ["hand_x", "hand_y"])
    msp.io.save(planar, out / "reach.csv")
    height = np.full((FRAMES, 1), 0.02)
    seen = clip.z.double().numpy()                                # the wrist is not occluded
    wrist = np.column_stack([seen, height]) + np.array([0.0, -0.05, 0.03])
    in_millimetres = 1000.0 * np.column_stack([hand, height, wrist])
    markers = Recording(torch.tensor(in_millimetres), demonstrators.FPS, "mm",
                        ["hand_x", "hand_y", "hand_z", "wrist_x", "wrist_y", "wrist_z"])
    msp.io.save(markers, out / "reach.c3d")
    msp.io.save_targets(targets, out / "targets.csv", labels=["far-right", "right", "centre", "left", "far-left"])
    truth = {"goal": GOAL, "seed": SEED, "frames": FRAMES, "fps": demonstrators.FPS, "hand_dropped": DROPPED,
             "demonstrator": "human_reach (minimum jerk)", "onset_frame": clip.onset_frame,
             "end_frame": clip.end_frame}
    (out / "truth.json").write_text(json.dumps(truth, indent=1) + "\n")
    return truth


if __name__ == "__main__":
    print(make())
