"""``motorsim fit DEMOS --labels LABELS --out model.json``: an internal model per action, from recordings.

DEMOS is a ``.npz`` file (one array ``(T_k, D)`` per recording, in key order, or a
single ``(B, T, D)`` array NaN-padded) or a folder of ``.csv``/``.npy`` files (one
recording each, in name order; CSV with a header row). LABELS is a text file
with one label per line, in the same order. The command builds
``models.demos.build`` (templates, warps, noise levels), refines it with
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


def run(args) -> int:
    from ..learning import fit
    from ..models import demos

    recordings, labels = read_recordings(args.demos), read_labels(args.labels)
    net = demos.build(recordings, labels, dt=1.0 / args.fps, templates=args.templates)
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

