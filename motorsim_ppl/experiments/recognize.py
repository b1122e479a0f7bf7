"""``motorsim recognize RECORDING``: which goal does a recorded movement head for, and from which frame?

The model is a saved DBN spec (``--model model.json``) or the paper's reaching
model over the targets of a CSV (``--targets targets.csv``). The recording
(CSV, NumPy or C3D, ``msp.io.load``) is resampled to the model's frame rate and
filtered -- by the exact engine when the model has one, else by SMC -- and the
0.7-for-5-frames rule (``msp.recognize``) decides. It prints the decision,
writes ``posterior.png`` and a strict JSON of the per-frame posteriors
(``posterior.json``; ``NaN`` -> ``null``) to ``--out``.

Exit codes: 0 decided, 3 undecided, 2 bad input (one line on stderr).
"""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from ..errors import InferenceError, ModelError

EXIT_DECIDED, EXIT_UNDECIDED, EXIT_BAD_INPUT = 0, 3, 2


def add_parser(subparsers):
    parser = subparsers.add_parser(
        "recognize", help="recognise the goal of a recorded movement (CSV, NumPy, C3D)",
        description="Filter a recording with a model and apply the 0.7-for-5-frames rule; print the decision "
                    "and its frame, write posterior.png and posterior.json to --out.\n"
                    "Exit codes: 0 decided, 3 undecided, 2 bad input (one line on stderr).",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("recording", help="a .csv, .tsv, .npy, .npz or .c3d recording")
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--model", help="a DBN spec saved with DBN.save (JSON)")
    source.add_argument("--targets", help="a CSV of target positions (one row per target; optional name column): "
                                          "the paper's reaching model over them")
    parser.add_argument("--node", default=None, help="the discrete node to decide on (default: i, the goal)")
    parser.add_argument("--observe", default=None, help="the observed node the recording feeds (default: the "
                                                        "model's only real observed node)")
    parser.add_argument("--markers", default=None, help="comma-separated markers to keep (C3D / CSV)")
    parser.add_argument("--columns", default=None, help="comma-separated columns to keep, e.g. hand_x,hand_y")
    parser.add_argument("--units", default=None, help="units of the recording (mm, cm, m, ...), overriding the file")
    parser.add_argument("--fps", type=float, default=None,
                        help="the model's frame rate: the recording is resampled to it and the reaching model "
                             "steps at dt = 1 / fps (default: 25, the rate its noise scales are set for)")
    parser.add_argument("--source-fps", type=float, default=None,
                        help="the recording's rate, for files that do not say (a .npy, a CSV without time)")
    parser.add_argument("--engine", choices=("auto", "exact", "smc"), default="auto",
                        help="auto: exact when the model has an exact engine, else SMC (default)")
    parser.add_argument("--particles", type=int, default=500, help="SMC particles (default: 500)")
    parser.add_argument("--seed", type=int, default=0, help="SMC seed (default: 0)")
    parser.add_argument("--threshold", type=float, default=0.7, help="decision threshold (default: 0.7)")
    parser.add_argument("--hold", type=int, default=5, help="frames above threshold to decide (default: 5)")
    parser.add_argument("--out", default="recognize-out", help="output folder (default: recognize-out)")
    parser.add_argument("--plot", action=argparse.BooleanOptionalAction, default=True, help="write posterior.png")
    parser.set_defaults(func=run, model_error_exit=EXIT_BAD_INPUT)
    return parser


def _names(text):
    return None if text is None else [part.strip() for part in text.split(",") if part.strip()]


def load_model(args):
    """``(net, labels, fps)`` from ``--model`` or ``--targets``."""
    from ..graph import DBN
    from ..io import load_targets
    from ..models import reaching

    if args.targets is not None:
        targets, labels = load_targets(args.targets)
        fps = args.fps if args.fps is not None else 1.0 / reaching.DEFAULTS["dt"]
        if not fps > 0:
            raise ModelError(f"--fps must be positive, got {args.fps}")
        return reaching.build(targets, dt=1.0 / fps), labels, fps      # the model steps at the rate it is fed
    path = Path(args.model)
    if not path.is_file():
        raise ModelError(f"--model: no such file {str(path)!r}")
    try:
        net = DBN.load(path)
    except (json.JSONDecodeError, KeyError, TypeError, UnicodeDecodeError) as error:
        raise ModelError(f"--model {path}: not a DBN spec saved with DBN.save ({type(error).__name__}: "
                         f"{error})") from None
    if args.fps is not None and not args.fps > 0:
        raise ModelError(f"--fps must be positive, got {args.fps}")
    return net, None, args.fps or 25.0


def observed_node(net, requested):
    """The observed real node the recording feeds, and its dimension."""
    from ..graph.spaces import Real

    structure = net.validate()
    reals = [n for n in structure.observed if isinstance(net.nodes[n].space, Real)]
    if requested is not None:
        if requested not in reals:
            raise ModelError(f"--observe {requested!r} is not an observed real node of {net.name!r}; it has {reals}")
        return requested, net.nodes[requested].space.dim
    if len(reals) != 1:
        raise ModelError(f"model {net.name!r} has observed real nodes {reals}; name the one the recording feeds "
                         f"with --observe")
    return reals[0], net.nodes[reals[0]].space.dim


def decision_node(net, requested):
    from ..graph.spaces import Discrete

    structure = net.validate()
    discrete = [n for n in structure.latent if isinstance(net.nodes[n].space, Discrete)]
    name = requested or ("i" if "i" in discrete else None)
    if name not in discrete:
        raise ModelError(f"--node {name!r} is not a latent discrete node of {net.name!r}; choose one of {discrete}")
    return name, discrete


def load_recording(args, fps, dim):
    from ..io import load

    recording = load(args.recording, markers=_names(args.markers), fps=fps, units=args.units,
                     columns=_names(args.columns), source_fps=args.source_fps)
    if recording.z.shape[1] != dim:
        raise ModelError(f"{args.recording}: the recording has {recording.z.shape[1]} columns {recording.names} "
                         f"but the model observes {dim}; choose {dim} with --columns (e.g. "
                         f"--columns {','.join(recording.names[:dim])})")
    if bool(np.isnan(recording.z.numpy()).all()):
        raise ModelError(f"{args.recording}: every value is missing (NaN); nothing to recognise")
    return recording


def filter_recording(net, observations, args):
    import motorsim_ppl as msp

    if args.engine in ("auto", "exact"):
        try:
            return msp.exact(net).run(observations)
        except ModelError:
            if args.engine == "exact":
                raise
    if args.particles < 1:
        raise ModelError(f"--particles must be positive, got {args.particles}")
    return msp.compile(net, particles=args.particles, seed=args.seed).run(observations)


def _strict(value):
    """Nested lists with ``NaN`` -> ``None`` (strict JSON has no NaN)."""
    if isinstance(value, (list, tuple)):
        return [_strict(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def report(recognition, labels, fps):
    if not recognition.decided:
        return "undecided: no goal stayed above the threshold long enough"
    decision = recognition.first
    return (f"decided: {labels[decision.action]} (index {decision.action}) at frame {decision.frame} "
            f"({1000.0 * decision.frame / fps:.0f} ms)")


def write_outputs(out, args, result, recording, node, discrete, labels, recognition, fps):
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        posterior = result.marginal(node).double().numpy()
        decisions = [{"goal": int(d.action), "label": labels[d.action], "frame": int(d.frame),
                      "ms": 1000.0 * d.frame / fps} for d in recognition.decisions]
        document = {"recording": str(args.recording), "fps": fps, "frames": int(posterior.shape[0]),
                    "node": node, "labels": labels, "engine": result.method,
                    "decision": decisions[0] if decisions else None, "decisions": decisions,
                    "threshold": args.threshold, "hold": args.hold,
                    "log_evidence": _strict(float(result.log_evidence)),
                    "posterior": _strict(posterior.tolist()),
                    "marginals": {n: _strict(result.marginal(n).double().numpy().tolist()) for n in discrete
                                  if n in result.marginals}}
        json_path = out / "posterior.json"
        json_path.write_text(json.dumps(document, allow_nan=False, indent=1))
        paths = [json_path]
        if args.plot:
            paths.append(_figure(out / "posterior.png", posterior, recognition, labels, fps, args))
    except OSError as error:
        raise ModelError(f"cannot write to --out {str(out)!r}: {error}") from None
    return paths


def _figure(path, posterior, recognition, labels, fps, args):
    from .plots import new_figure, plot_posterior

    figure = new_figure((8.0, 3.6))
    ax = figure.add_subplot(1, 1, 1)
    plot_posterior(ax, posterior, threshold=args.threshold, recognition=recognition, fps=fps, labels=labels)
    ax.set_title(f"{Path(args.recording).name}: {report(recognition, labels, fps)}", fontsize=9)
    figure.savefig(path, dpi=110)
    return path


def run(args) -> int:
    import motorsim_ppl as msp

    if args.hold < 1 or not 0.0 < args.threshold < 1.0:
        raise ModelError(f"--hold must be >= 1 and --threshold in (0, 1); got {args.hold}, {args.threshold}")
    net, labels, fps = load_model(args)
    observe, dim = observed_node(net, args.observe)
    node, discrete = decision_node(net, args.node)
    recording = load_recording(args, fps, dim)
    try:
        result = filter_recording(net, {observe: recording.z}, args)
    except InferenceError as error:
        raise ModelError(f"{args.recording}: the model cannot explain the recording ({error})") from None
    card = net.nodes[node].space.card
    labels = labels if labels and len(labels) == card else [f"{node}={k}" for k in range(card)]
    recognition = msp.recognize(result.marginal(node), threshold=args.threshold, hold=args.hold, fps=fps)
    print(report(recognition, labels, fps))
    paths = write_outputs(args.out, args, result, recording, node, discrete, labels, recognition, fps)
    print("wrote " + ", ".join(str(p) for p in paths))
    return EXIT_DECIDED if recognition.decided else EXIT_UNDECIDED
