"""The problems ``motorsim compare`` runs on: a built-in model or a saved spec, with observations.

A problem is a declared DBN and ``{observed node: (T, ...) tensor}``: simulated from the model (a share of frames
made missing: NaN for real nodes, -1 for discrete ones), a human-like reach for the reaching task, or read from a
``.npz`` / ``.json`` file.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import torch

from ..errors import ModelError
from ..graph.dbn import DBN
from ..graph.spaces import Discrete


def load_problem(args) -> tuple[DBN, dict]:
    """The DBN and observations the command line asks for."""
    from ..models import demonstrators, reaching

    if args.spec is not None:
        if not Path(args.spec).is_file():
            raise ModelError(f"--spec: no such file {args.spec!r}")
        net = DBN.load(args.spec)
    elif args.model in ("reaching", "switching"):
        targets = demonstrators.layout(args.targets)
        net = reaching.build(targets, stay=0.98 if args.model == "switching" else None)
        if args.observations is None:
            clip = demonstrators.human_reach(targets, args.seed % args.targets, frames=args.frames, seed=args.seed)
            return net, {"z": _with_missing(clip.z.double(), args.missing, args.seed)}
    else:
        net = intention_hmm()
    if args.observations is not None:
        return net, read_observations(args.observations)
    return net, simulated_observations(net, args.frames, args.missing, args.seed)


def intention_hmm() -> DBN:
    """A small discrete hierarchy: a persistent intention (2) selects a switching action (3) seen noisily (4)."""
    from .. import cpd

    net = DBN("intention-hmm")
    net.node("j", Discrete(2), init=cpd.Table([0.5, 0.5]))
    net.node("a", Discrete(3), init=cpd.Table([[0.6, 0.3, 0.1], [0.1, 0.3, 0.6]], given=["j"]),
             cpd=cpd.Table([[[0.8, 0.15, 0.05], [0.1, 0.8, 0.1], [0.1, 0.1, 0.8]],
                            [[0.8, 0.1, 0.1], [0.1, 0.8, 0.1], [0.05, 0.15, 0.8]]], given=["j", "a[t-1]"]))
    net.node("o", Discrete(4), cpd=cpd.Table([[0.7, 0.2, 0.05, 0.05], [0.1, 0.4, 0.4, 0.1],
                                              [0.05, 0.05, 0.2, 0.7]], given=["a"]), observed=True)
    return net


def _with_missing(values: torch.Tensor, fraction: float, seed: int) -> torch.Tensor:
    missing = torch.tensor(np.random.default_rng(seed + 1).random(values.shape[0]) < fraction)
    values = values.clone()
    values[missing] = math.nan if values.is_floating_point() else -1
    return values


def simulated_observations(net: DBN, frames: int, missing: float, seed: int) -> dict:
    """Observed nodes of one ancestral sample of ``net``, a fraction ``missing`` of frames blanked."""
    from ..graph.simulate import simulate

    sample = simulate(net, frames, seed=seed, dtype=torch.float64)
    return {n: _with_missing(sample[n], missing, seed) for n in net.validate().observed}


def read_observations(path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"--observations: no such file {str(path)!r}")
    if path.suffix == ".npz":
        with np.load(path) as data:
            return {k: torch.as_tensor(data[k]) for k in data.files}
    if path.suffix == ".json":
        return {k: torch.as_tensor(v) for k, v in json.loads(path.read_text()).items()}
    raise ModelError(f"--observations: expected a .npz or .json file, got {str(path)!r}")
