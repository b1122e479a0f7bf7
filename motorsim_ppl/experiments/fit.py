"""``motorsim fit DEMOS --labels LABELS --out model.json``: an internal model per action, from recordings.

DEMOS is a ``.npz`` file (one array ``(T_k, D)`` per recording, in key order, or a
single ``(B, T, D)`` array NaN-padded) or a folder of ``.csv``/``.npy`` files (one
recording each, in name order; CSV with a header row). LABELS is a text file
with one label per line, in the same order. The command builds
``models.demos.build`` (templates, warps, noise levels; ``--cross-validate`` picks
the settings by cross-validation on the recordings), refines it with
``msp.fit`` for ``--steps`` steps (0: none) and writes the network as JSON with
its ``labels`` (``DBN.load`` reads it back; ``models.demos.load`` restores the labels).

Exit status: 0 written, 1 bad input (the message names the file and the fix).
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from ..errors import ModelError


def add_parser(subparsers) -> argparse.ArgumentParser:
    parser = subparsers.add_parser("fit", help="learn one internal model per action from labelled recordings",
                                   description=__doc__.split("\n\n")[0])
    parser.add_argument("demos", metavar="DEMOS", help=".npz file or folder of .csv/.npy recordings")
    parser.add_argument("--labels", required=True, metavar="LABELS", help="text file, one label per recording")
    parser.add_argument("--out", default="model.json", help="where to write the model (JSON; default model.json)")
    parser.add_argument("--fps", type=float, default=30.0, help="frames per second of the recordings (default 30)")
    parser.add_argument("--templates", type=int, default=1, help="templates (styles) per action (default 1)")
    parser.add_argument("--points", type=int, default=32, help="template resolution over the phase (default 32)")
    parser.add_argument("--gain", type=float, default=None, help="inverse-model gain, 1/s (default 0.2 / dt)")
    parser.add_argument("--variance", type=float, default=0.0,
                        help="weight of the learned per-phase variance in the observation noise (default 0: none)")
    parser.add_argument("--warp-prior-count", type=float, default=None,
                        help="learn p(w | template) from the recordings' warps with this pseudo-count (default: "
                             "uniform)")
    parser.add_argument("--outliers", type=float, default=0.0,
                        help="per-frame outlier probability (robust noise; SMC or IMM only; default 0: none)")
    parser.add_argument("--cross-validate", action="store_true",
                        help="choose templates, gain, variance and warp prior by 5-fold cross-validation on these "
                             "recordings (demos.cross_validate, grid demo_selection.DEFAULT_GRID)")
    parser.add_argument("--steps", type=int, default=30, help="msp.fit refinement steps; 0 skips (default 30)")
    parser.add_argument("--particles", type=int, default=200, help="particles where no exact engine applies")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--progress", action="store_true", help="show a progress bar while fitting")
    parser.set_defaults(func=run)
    return parser


def read_recordings(path) -> list:
    """Recordings ``(T_k, D)`` from a ``.npz`` file or a folder of ``.csv``/``.npy`` files."""
    path = Path(path)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix in (".csv", ".npy"))
        if not files:
            raise ModelError(f"DEMOS folder {str(path)!r} holds no .csv or .npy recordings")
        return [np.load(p) if p.suffix == ".npy" else np.genfromtxt(p, delimiter=",", skip_header=1) for p in files]
    if not path.exists():
        raise ModelError(f"DEMOS {str(path)!r} does not exist; give a .npz file or a folder of recordings")
    if path.suffix != ".npz":
        raise ModelError(f"DEMOS {str(path)!r}: expected a .npz file or a folder of .csv/.npy files")
    with np.load(path) as archive:
        arrays = [archive[k] for k in archive.files]
    if len(arrays) == 1 and arrays[0].ndim == 3:
        return [a[~np.isnan(a).all(-1)] for a in arrays[0]]
    return arrays


def read_labels(path) -> list:
    path = Path(path)
    if not path.exists():
        raise ModelError(f"LABELS {str(path)!r} does not exist; give a text file with one label per line")
    labels = [line.strip() for line in path.read_text().splitlines() if line.strip()]
    # Integer labels stay integers so the model's labels read as the user wrote them.
    return [int(v) for v in labels] if all(v.lstrip("-").isdigit() for v in labels) else labels


def build(args, recordings: list, labels: list):
    """``demos.build`` with the command's options, or with the settings cross-validation picks."""
    from ..models import demo_selection, demos

    options = dict(templates=args.templates, points=args.points, gain=args.gain, variance=args.variance,
                   warp_prior_count=args.warp_prior_count, outliers=args.outliers)
    if args.cross_validate:
        grid = {**{k: [v] for k, v in options.items()}, **demo_selection.DEFAULT_GRID}
        _, index, _ = demos.check_recordings(recordings, labels)
        folds = int(min(5, np.bincount(index).min()))   # 5, or fewer where an action has fewer recordings
        chosen = demos.cross_validate(recordings, labels, dt=1.0 / args.fps, grid=grid, folds=folds,
                                      progress=args.progress)
        options = chosen.best
        print("cross-validation chose " + ", ".join(f"{k}={options[k]}" for k in demo_selection.DEFAULT_GRID) +
              f" (held-out accuracy {chosen.accuracy[chosen.settings.index(options)].mean():.3f} averaged over "
              f"{len(chosen.shares)} shares)")
    return demos.build(recordings, labels, dt=1.0 / args.fps, **options)


def run(args) -> int:
    from ..learning import fit
    from ..models import demos

    recordings, labels = read_recordings(args.demos), read_labels(args.labels)
    net = build(args, recordings, labels)
    if args.steps > 0:
        _, index, _ = demos.check_recordings(recordings, labels)
        learned = fit(net, [{"z": r} for r in recordings], labels={"i": index}, steps=args.steps,
                      particles=args.particles, seed=args.seed, progress=args.progress)
        print(f"fit: log-evidence per frame {learned.history[0] / learned.frames:.4f} -> "
              f"{learned.log_evidence_per_frame:.4f} in {len(learned.history)} steps ({learned.engine})")
        net = demos.with_metadata(learned.net, net)
    out = demos.save(net, args.out)
    print(f"wrote {out} ({len(net.labels)} actions: {', '.join(map(str, net.labels))})")
    return 0

