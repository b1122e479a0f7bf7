"""One person's live filter: the online ``init`` / ``step`` API fed one pointer position per frame.

``LiveModel`` holds what every connection shares (the declared network, its
targets and labels, the compiled sampler); ``Session`` is one connection's
filter state and posterior history, stepped one frame at a time, with the
0.7-for-5-frames rule (``msp.recognize``) applied to the history after each
frame. A bad frame raises ``ModelError`` and leaves the state as it was.

Shapes: a frame is ``(D,)`` metres (``None`` / ``NaN`` coordinates are missing,
per dimension); the posterior over goals ``(K,)``, over intentions ``(J,)``.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..errors import ModelError
from ..readout.recognition import recognize


@dataclass
class LiveModel:
    """The model a live page runs: ``net`` with its targets ``(K, D)`` and goal labels."""

    net: object
    targets: np.ndarray
    labels: list
    intentions: list | None = None          # names of the intention node's values, when the model has one
    goal_node: str = "i"
    intention_node: str = "j"
    observed_node: str = "z"
    start: tuple = (0.0, 0.0)
    fps: float = 25.0
    particles: int = 500
    seed: int = 0
    threshold: float = 0.7
    hold: int = 5
    options: dict = field(default_factory=dict)   # msp.compile options (e.g. rao_blackwellize=True)
    smc: object = field(default=None, repr=False)

    def __post_init__(self):
        import motorsim_ppl as msp

        if self.smc is None:
            self.smc = msp.compile(self.net, particles=self.particles, seed=self.seed, **self.options)

    @property
    def dim(self) -> int:
        return int(self.targets.shape[1])

    def config(self) -> dict:
        """What the page needs to draw: targets, labels, the start, world bounds (metres), the rule."""
        points = np.vstack([self.targets, np.asarray(self.start)[None]])
        low, high = points.min(0), points.max(0)
        margin = 0.25 * float(max(high - low)) + 0.05
        return {"type": "config", "targets": self.targets.tolist(), "labels": list(self.labels),
                "intentions": self.intentions, "start": list(map(float, self.start)), "fps": self.fps,
                "bounds": [float(low[0] - margin), float(high[0] + margin), float(low[1] - margin),
                           float(high[1] + margin)],
                "threshold": self.threshold, "hold": self.hold, "method": self.smc.method,
                "particles": self.particles}


def reaching_model(targets=None, labels=None, particles: int = 500, seed: int = 0, options=None) -> LiveModel:
    """The paper's reaching model over ``targets`` (default: 5 on an arc, ``demonstrators.layout(5)``)."""
    from ..models import demonstrators, reaching

    targets = demonstrators.layout(5) if targets is None else np.asarray(targets, dtype=np.float64)
    labels = labels or [f"goal {k}" for k in range(len(targets))]
    return LiveModel(reaching.build(targets), targets, labels, particles=particles, seed=seed,
                     fps=1.0 / reaching.DEFAULTS["dt"], options=dict(options or {}))


def intentions_model(targets=None, sequences=None, particles: int = 1000, seed: int = 0, options=None) -> LiveModel:
    """The intention hierarchy (``models/intentions.py``): distal intentions over sequences of reaches."""
    from ..models import demonstrators, intentions

    targets = demonstrators.layout(5) if targets is None else np.asarray(targets, dtype=np.float64)
    sequences = sequences or {"pour": [0, 2], "drink": [0, 1], "stack": [4, 3]}
    net = intentions.build(targets, sequences=sequences)
    return LiveModel(net, targets, [f"goal {k}" for k in range(len(targets))], intentions=list(sequences),
                     particles=particles, seed=seed, options=dict(options or {}))


def load_model(source: str | None, particles: int = 500, seed: int = 0, options=None) -> LiveModel:
    """``None`` / ``"reaching"``, ``"intentions"``, a targets ``.csv`` or a saved DBN spec ``.json``.

    ``options``: passed to ``msp.compile`` (``{}``: the engine it picks, the exact bank where it fits).
    """
    from ..io import load_targets

    if source in (None, "reaching"):
        return reaching_model(particles=particles, seed=seed, options=options)
    if source == "intentions":
        return intentions_model(particles=max(particles, 1000), seed=seed, options=options)
    path = Path(source)
    if not path.is_file():
        raise ModelError(f"--model {source!r}: not 'reaching', 'intentions', a targets .csv or a DBN spec .json")
    if path.suffix.lower() == ".csv":
        targets, labels = load_targets(path)
        return reaching_model(targets, labels, particles=particles, seed=seed, options=options)
    return spec_model(path, particles=particles, seed=seed, options=options)


def spec_model(path, particles: int = 500, seed: int = 0, options=None) -> LiveModel:
    """A saved DBN spec: its targets are read from the ``Attractor`` CPD of its inverse model."""
    from ..graph import DBN
    from ..graph.cpd_real import Attractor

    net = DBN.load(path)
    attractors = [node.cpd for node in net.nodes.values() if isinstance(node.cpd, Attractor)]
    if not attractors:
        raise ModelError(f"{path}: the live page draws targets from an Attractor CPD, and this model has none")
    targets = np.asarray(attractors[0].targets, dtype=np.float64)
    intentions = None
    if "j" in net.nodes and hasattr(net.nodes["j"].space, "card"):
        intentions = [f"j={k}" for k in range(net.nodes["j"].space.card)]
    return LiveModel(net, targets, [f"goal {k}" for k in range(len(targets))], intentions=intentions,
                     particles=particles, seed=seed, options=dict(options or {}))


class Session:
    """One connection's filter: ``step(z)`` -> the frame's posteriors and the decision so far."""

    def __init__(self, model: LiveModel):
        self.model = model
        self.reset()

    def reset(self) -> None:
        self.state = self.model.smc.init()
        self.history: list = []
        self.intention_history: list = []
        self.decision = None

    def _frame(self, z) -> torch.Tensor:
        dim = self.model.dim
        if not isinstance(z, (list, tuple)) or len(z) != dim:
            raise ModelError(f"frame {len(self.history)}: z must be a list of {dim} numbers (metres; null for a "
                             f"missing coordinate), got {z!r}")
        values = []
        for value in z:
            if value is None:
                values.append(math.nan)
            elif isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
                values.append(float(value))
            else:
                raise ModelError(f"frame {len(self.history)}: coordinate {value!r} is not a finite number or null")
        return torch.tensor(values, dtype=torch.float64)

    def step(self, z) -> dict:
        """Filter one frame; the reply the page shows. A bad frame raises ``ModelError``; the state stays."""
        frame = self._frame(z)
        begin = time.perf_counter()
        state = self.model.smc.step(self.state, {self.model.observed_node: frame})
        marginals = state.summary["marginal"]
        goal = marginals[self.model.goal_node].double().reshape(-1).tolist()
        intention = None
        if self.model.intentions is not None and self.model.intention_node in marginals:
            intention = marginals[self.model.intention_node].double().reshape(-1).tolist()
        self.state = state
        self.history.append(goal)
        if intention is not None:
            self.intention_history.append(intention)
        if self.decision is None:
            recognition = recognize(np.asarray(self.history), threshold=self.model.threshold, hold=self.model.hold,
                                    fps=self.model.fps)
            if recognition.decided:
                first = recognition.first
                self.decision = {"goal": int(first.action), "label": self.model.labels[first.action],
                                 "frame": int(first.frame), "ms": 1000.0 * first.frame / self.model.fps}
        step_ms = 1000.0 * (time.perf_counter() - begin)
        return {"type": "posterior", "frame": len(self.history) - 1, "goal": goal, "intention": intention,
                "decision": self.decision, "step_ms": step_ms}
