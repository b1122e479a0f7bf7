"""Inverse models of the reaching task, each declaring the nodes between the goal and the hand.

Every inverse model ``declare``s, into a DBN or a hierarchy layer's scope, the
control ``u``, the hand ``x`` (forward model ``x_t = x_{t-1} + dt u_t + N(0, sigma_f^2)``,
the paper's ``Kinematic``), the observation ``z`` and any state of its own,
given the action node (``i`` in ``reaching.build``). The maths of the
controllers is in ``models/controllers.py``.

* ``Potential(gain, sigma_i)``: the paper's ``u ~ N(gain (g_i - x_{t-1}), sigma_i^2)``.
* ``SecondOrder(stiffness, damping, sigma_u)``: ``u`` is a velocity that a damped
  spring accelerates, ``u_t ~ N(u_{t-1} + dt (K_p (g_i - x_{t-1}) - K_d u_{t-1}), sigma_u^2)``.
* ``MinimumJerk(durations, onsets, sigma_u, sigma_v, sigma_a)``: Hoff & Arbib's
  time-to-go law; velocity ``v`` and acceleration ``a`` are state nodes, the
  movement ``duration`` and ``onset`` static latents on small grids, and a
  clock ``phase`` counts frames. Its weights are indexed by
  ``(i, duration, onset, phase)`` (mode-indexed ``LinearGaussian``).

Default parameters were fitted to training clips of ``demonstrators.human_reach``
(seeds disjoint from every evaluation; ``benchmarks/inverse.py --fit``): the
value on each grid that maximises ``sum_clips log p(z | true goal)``.

Shapes: targets ``(K, D)``; every real node ``(D,)`` per particle.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .. import cpd
from ..errors import ModelError
from ..graph import Discrete, Real
from .controllers import minimum_jerk_table

INVERSE_MODELS = ("potential", "second_order", "minimum_jerk")


@dataclass(frozen=True)
class Hand:
    """What every inverse model shares: targets ``(K, D)``, start ``x0`` ``(D,)``, noise and frame time."""

    targets: np.ndarray
    x0: np.ndarray
    sigma_0: float
    sigma_f: float
    sigma_o: float
    dt: float

    @property
    def dim(self) -> int:
        return self.targets.shape[1]

    def declare_forward(self, scope, control: str = "u"):
        """``x`` (forward model of the control) and the observation ``z``."""
        scope.node("x", Real(self.dim), init=cpd.LinearGaussian([], bias=self.x0, scale=self.sigma_0),
                   cpd=cpd.Kinematic(self.dt, self.sigma_f, given=["x[t-1]", control]))
        scope.node("z", Real(self.dim), cpd=cpd.Gaussian(self.sigma_o, given=["x"]), observed=True)


@dataclass(frozen=True)
class Potential:
    """The paper's potential field (``cpd.Attractor``)."""

    gain: float = 1.0
    sigma_i: float = 0.3
    name = "potential"

    def declare(self, scope, hand: Hand, action: str):
        scope.node("u", Real(hand.dim), cpd=cpd.Attractor(hand.targets, gain=self.gain, scale=self.sigma_i,
                                                          given=["x[t-1]", action]))
        hand.declare_forward(scope)

    def mean_path(self, hand: Hand, goal: int, frames: int) -> np.ndarray:
        """The noise-free hand path toward ``targets[goal]`` ``(frames, D)``: ``x_t = x + dt gain (g - x)``."""
        path = [hand.x0]
        for _ in range(1, frames):
            path.append(path[-1] + hand.dt * self.gain * (hand.targets[goal] - path[-1]))
        return np.stack(path)


@dataclass(frozen=True)
class SecondOrder:
    """A damped spring toward the goal on the velocity command ``u`` (1/s^2, 1/s, m/s)."""

    stiffness: float = 6.25       # (2.5 rad/s)^2
    damping: float = 3.0          # damping ratio 0.6
    sigma_u: float = 0.05
    sigma_start: float = 0.01     # m/s: the velocity at slice 0 (at rest)
    name = "second_order"

    def declare(self, scope, hand: Hand, action: str):
        _positive("SecondOrder", stiffness=self.stiffness, damping=self.damping, sigma_u=self.sigma_u,
                  sigma_start=self.sigma_start)
        dt, eye = hand.dt, np.eye(hand.dim)
        scope.node("u", Real(hand.dim), init=cpd.LinearGaussian([], bias=np.zeros(hand.dim), scale=self.sigma_start),
                   cpd=cpd.LinearGaussian([-dt * self.stiffness * eye, (1 - dt * self.damping) * eye],
                                          bias=dt * self.stiffness * hand.targets, scale=self.sigma_u,
                                          given=["x[t-1]", "u[t-1]", action]))
        hand.declare_forward(scope)

    def mean_path(self, hand: Hand, goal: int, frames: int) -> np.ndarray:
        """The noise-free hand path from rest toward ``targets[goal]`` ``(frames, D)``."""
        position, velocity, path = hand.x0, np.zeros(hand.dim), [hand.x0]
        for _ in range(1, frames):
            velocity = velocity + hand.dt * (self.stiffness * (hand.targets[goal] - position) - self.damping * velocity)
            position = position + hand.dt * velocity
            path.append(position)
        return np.stack(path)


@dataclass(frozen=True)
class MinimumJerk:
    """Hoff & Arbib's minimum-jerk controller with latent duration and onset (seconds)."""

    durations: tuple = (0.949, 1.022, 1.085, 1.154)   # training clips' duration quantiles (s)
    onsets: tuple = (0.021, 0.04, 0.071, 0.106)       # and onset quantiles (s)
    sigma_u: float = 0.01         # m/s: the velocity command over a frame
    sigma_v: float = 0.001        # m/s: the planned velocity
    sigma_a: float = 0.01         # m/s^2: the planned acceleration
    sigma_start: float = 1e-3     # velocity and acceleration at slice 0 (at rest)
    duration_prior: tuple | None = field(default=None)
    name = "minimum_jerk"

    def clock_frames(self, dt: float) -> int:
        """Frames the clock counts: the last one's map (from frame ``N - 2``) is rest for every grid movement."""
        return int(math.ceil((max(self.onsets) + max(self.durations)) / dt - 1e-9)) + 2

    def declare(self, scope, hand: Hand, action: str, clock_given=None, clock_table=None):
        """Nodes ``duration, onset, phase, u, v, a, x, z``; ``clock_given``/``clock_table`` replace the frame counter
        (the intention hierarchy restarts it when the action changes)."""
        _positive("MinimumJerk", sigma_u=self.sigma_u, sigma_v=self.sigma_v, sigma_a=self.sigma_a,
                  sigma_start=self.sigma_start, **{f"durations[{n}]": d for n, d in enumerate(self.durations)})
        if any(o < 0 for o in self.onsets):
            raise ModelError(f"MinimumJerk: onsets must be >= 0 s, got {self.onsets}")
        frames, dim = self.clock_frames(hand.dt), hand.dim
        num_durations, num_onsets = len(self.durations), len(self.onsets)
        prior = np.full(num_durations, 1 / num_durations) if self.duration_prior is None else \
            np.asarray(self.duration_prior, dtype=np.float64)
        scope.node("duration", Discrete(num_durations), init=cpd.Table(prior), cpd=cpd.Persist())
        scope.node("onset", Discrete(num_onsets), init=cpd.Table(np.full(num_onsets, 1 / num_onsets)),
                   cpd=cpd.Persist())
        tick = np.eye(frames)[np.minimum(np.arange(frames) + 1, frames - 1)]
        scope.node("phase", Discrete(frames), init=cpd.Table(np.eye(frames)[0]),
                   cpd=cpd.Table(tick if clock_table is None else clock_table, given=clock_given or ["phase[t-1]"]))
        weights, biases = self.linear_maps(hand)
        given = ["x[t-1]", "v[t-1]", "a[t-1]", action, "duration", "onset", "phase"]
        rest = np.zeros(dim)
        for row, (node, scale) in enumerate((("u", self.sigma_u), ("v", self.sigma_v), ("a", self.sigma_a))):
            init = None if node == "u" else cpd.LinearGaussian([], bias=rest, scale=self.sigma_start)
            scope.node(node, Real(dim), init=init,
                       cpd=cpd.LinearGaussian(list(weights[row]), bias=biases[row], scale=scale, given=given))
        hand.declare_forward(scope)

    def mean_path(self, hand: Hand, goal: int, frames: int, duration: int | None = None,
                  onset: int | None = None) -> np.ndarray:
        """The noise-free hand path toward ``targets[goal]`` ``(frames, D)`` for grid ``duration``/``onset``
        (indices; default the middle of each grid): the minimum-jerk path itself."""
        duration = len(self.durations) // 2 if duration is None else duration
        onset = len(self.onsets) // 2 if onset is None else onset
        table = minimum_jerk_table([self.durations[duration]], [self.onsets[onset]], frames, hand.dt)[0, 0]
        state, path = np.stack([hand.x0, np.zeros(hand.dim), np.zeros(hand.dim)]), [hand.x0]
        for k in range(1, frames):
            state = table[k] @ np.concatenate([state, hand.targets[goal][None]])
            path.append(state[0])
        return np.stack(path)

    def linear_maps(self, hand: Hand):
        """Weights ``[node][parent]`` ``(K, nd, no, N, D, D)`` and biases ``[node]`` ``(K, nd, no, N, D)``.

        Nodes ``(u, v, a)``, parents ``(x, v, a)`` at ``t - 1``; ``u`` is the mean
        velocity over the frame, ``(q(h) - x_{t-1}) / dt``.
        """
        frames, dt, dim = self.clock_frames(hand.dt), hand.dt, hand.dim
        table = minimum_jerk_table(self.durations, self.onsets, frames, dt)      # (nd, no, N, 3, 4)
        table = table.copy()
        table[..., 0, :] /= dt
        table[..., 0, 0] -= 1.0 / dt
        num_targets, eye = hand.targets.shape[0], np.eye(dim)
        shape = (num_targets, *table.shape[:3])
        weights = [[np.broadcast_to(table[None, ..., row, col, None, None] * eye, (*shape, dim, dim)).copy()
                    for col in range(3)] for row in range(3)]
        biases = [table[None, ..., row, 3, None] * hand.targets[:, None, None, None, :] for row in range(3)]
        return weights, biases


def inverse_model(inverse, gain: float = 1.0, sigma_i: float = 0.3):
    """The inverse model named by ``inverse`` (a name of ``INVERSE_MODELS`` or an instance)."""
    if isinstance(inverse, (Potential, SecondOrder, MinimumJerk)):
        return inverse
    if inverse == "potential":
        return Potential(gain, sigma_i)
    if inverse == "second_order":
        return SecondOrder()
    if inverse == "minimum_jerk":
        return MinimumJerk()
    raise ModelError(f"inverse must be one of {INVERSE_MODELS} or an inverse.Potential/SecondOrder/MinimumJerk, "
                     f"got {inverse!r}")


# Novelty detection calibrated per inverse model (docs/inverse.md, "Feints"): the detector family and threshold
# chosen on training feints (seed 1) among thresholds with known false-alarm rates on the model's own reaches
# without a change (seeds 9, 12), the best recovery with at most 5% false alarms per frame.
NOVELTY = {
    "potential": ("kl", None),          # the paper's detector at its default (calibrated on this model)
    "second_order": ("surprise", 4.0),  # KL on the filtered Gaussian is blind to it; 3.1% false alarms
    "minimum_jerk": ("kl", 0.844),      # KL at this model's own 99th percentile (the default 0.43 over-fires)
}


def novelty_detector(inverse, **options):
    """A fresh novelty detector calibrated for the inverse model named by ``inverse`` (``NOVELTY``).

    The minimum-jerk detector also restarts the plan where it injects: the injected particles
    redraw ``duration`` and ``onset`` and start the ``phase`` clock at 0 (a new movement from
    here). ``options`` (``fraction=``, ``refractory=`` ...) go to the detector.
    """
    from ..inference.novelty import DETECTORS

    name = inverse if isinstance(inverse, str) else inverse_model(inverse).name
    if name not in NOVELTY:
        raise ModelError(f"novelty_detector: inverse must be one of {INVERSE_MODELS}, got {inverse!r}")
    family, threshold = NOVELTY[name]
    if name == "minimum_jerk":
        options.setdefault("actions", ("i", "duration", "onset", "phase"))
    return DETECTORS[family](threshold=threshold, **options)


def _positive(family: str, **values):
    for name, value in values.items():
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise ModelError(f"{family}: {name} must be a positive number, got {value!r}")


__all__ = ["Hand", "INVERSE_MODELS", "MinimumJerk", "NOVELTY", "Potential", "SecondOrder", "inverse_model",
           "novelty_detector"]
