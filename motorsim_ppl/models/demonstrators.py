"""Demonstrators: clips to recognise, from the model itself and from human-like reaches.

A recognizer that only ever sees its own generative model's output is
untested: human reaches are not potential fields. ``human_reach`` follows the
minimum-jerk profile (Flash & Hogan 1985): straight paths with a single
bell-shaped speed peak of ``1.875 A / T`` at mid-movement, plus a smooth lateral
wobble, trial-to-trial variation of duration, a rest before onset, and -- for
feints -- a change of goal mid-reach by superposition of a second minimum-jerk
movement (Flash & Henis 1991). ``model_reach`` samples the reaching DBN itself.

Every function takes a ``seed`` (or a ``numpy.random.Generator``) and returns a
``Clip``: observations ``z`` ``(T, D)`` float32, the true hand path, the true goal
per frame and, for feints, the frame of the switch.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

FPS = 25.0


@dataclass
class Clip:
    """One demonstration. ``goal[t]`` is the target the hand is heading for at frame ``t``."""

    z: torch.Tensor                 # (T, D) float32 observations
    path: np.ndarray                # (T, D) true hand positions
    goal: np.ndarray                # (T,) int true goal per frame
    switch_frame: int | None = None
    onset_frame: int = 0
    end_frame: int = 0              # frame at which the (last) reach ends
    info: dict = field(default_factory=dict)

    @property
    def final_goal(self) -> int:
        return int(self.goal[-1])

    @property
    def observations(self) -> dict:
        return {"z": self.z}


def layout(num_targets: int, radius: float = 0.4, spread_degrees: float = 100.0, start=(0.0, 0.0),
           jitter: float = 0.0, seed=None) -> np.ndarray:
    """Targets on an arc in front of the start position, ``(num_targets, 2)``.

    With the defaults, 5 targets lie 0.4 m away and 25 degrees apart (about
    0.17 m between neighbours), 2 targets 100 degrees apart.
    """
    rng = np.random.default_rng(seed)
    if num_targets == 1:
        angles = np.array([90.0])
    else:
        angles = 90.0 + np.linspace(-spread_degrees / 2, spread_degrees / 2, num_targets)
    radians = np.deg2rad(angles)
    targets = np.stack([np.cos(radians), np.sin(radians)], -1) * radius + np.asarray(start)
    return targets + jitter * rng.standard_normal(targets.shape)


def minimum_jerk(tau: np.ndarray) -> np.ndarray:
    """Normalised minimum-jerk position profile ``s(tau)``, 0 before and 1 after the movement."""
    tau = np.clip(tau, 0.0, 1.0)
    return 10 * tau**3 - 15 * tau**4 + 6 * tau**5


def _wobble(times, onset, duration, direction, amplitude, rng):
    """A smooth lateral excursion that vanishes at both ends of the reach (a curved path)."""
    tau = np.clip((times - onset) / duration, 0.0, 1.0)
    normal = np.array([-direction[1], direction[0]]) if direction.shape[0] == 2 else np.zeros_like(direction)
    bend = rng.normal(0.0, amplitude) * np.sin(np.pi * tau)
    ripple = rng.normal(0.0, amplitude / 3) * np.sin(2 * np.pi * tau) * np.sin(np.pi * tau)
    return (bend + ripple)[:, None] * normal[None, :]


def human_reach(targets, goal: int, *, start=(0.0, 0.0), frames: int = 38, duration=None, onset=None,
                switch_to: int | None = None, switch_at: float | None = None, wobble: float = 0.015,
                sigma_o: float = 0.01, tremor: float = 0.002, seed=None) -> Clip:
    """A human-like reach toward ``targets[goal]``, optionally switching to ``switch_to``.

    Parameters
    ----------
    frames : clip length at 25 fps (38 frames ~ 1.5 s, the paper's clips).
    duration : movement time in seconds (default: uniform 0.9-1.2 s).
    onset : rest before movement onset in seconds (default: uniform 0.0-0.12 s).
    switch_at : fraction of the movement at which the goal changes (default:
        uniform 0.35-0.55); the new reach is superimposed on the old one.
    wobble : lateral path curvature (m); ``tremor``: small i.i.d. jitter of the
        hand (m); ``sigma_o``: measurement noise (m).
    """
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    targets = np.asarray(targets, dtype=np.float64)
    start = np.asarray(start, dtype=np.float64)
    duration = rng.uniform(0.9, 1.2) if duration is None else duration
    onset = rng.uniform(0.0, 0.12) if onset is None else onset
    times = np.arange(frames) / FPS
    first = targets[goal]
    amplitude = first - start
    direction = amplitude / max(np.linalg.norm(amplitude), 1e-9)
    path = start + minimum_jerk((times - onset) / duration)[:, None] * amplitude
    path = path + _wobble(times, onset, duration, direction, wobble, rng)
    goals = np.full(frames, goal)
    switch_frame = None
    end_time = onset + duration
    if switch_to is not None:
        switch_at = rng.uniform(0.35, 0.55) if switch_at is None else switch_at
        switch_time = onset + switch_at * duration
        # Flash & Henis (1991): the corrective movement adds a minimum-jerk shift.
        second = rng.uniform(0.8, 1.0) * duration
        shift = targets[switch_to] - first
        path = path + minimum_jerk((times - switch_time) / second)[:, None] * shift
        switch_frame = int(np.ceil(switch_time * FPS))
        goals[switch_frame:] = switch_to
        end_time = max(end_time, switch_time + second)
    path = path + tremor * rng.standard_normal(path.shape)
    z = path + sigma_o * rng.standard_normal(path.shape)
    return Clip(torch.tensor(z, dtype=torch.float32), path, goals, switch_frame,
                onset_frame=int(np.ceil(onset * FPS)), end_frame=min(frames - 1, int(np.ceil(end_time * FPS))),
                info={"duration": duration, "onset": onset, "switch_at": switch_at})


def sequence_reach(targets, goals, *, start=(0.0, 0.0), dwell: float = 0.2, frames: int | None = None,
                   wobble: float = 0.015, sigma_o: float = 0.01, tremor: float = 0.002, seed=None) -> Clip:
    """Human-like reaches through ``goals`` in order, resting ``dwell`` seconds at each.

    ``frames`` defaults to the movement plus a 0.2 s hold at the end.
    """
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    targets = np.asarray(targets, dtype=np.float64)
    position = np.asarray(start, dtype=np.float64)
    durations = [rng.uniform(0.9, 1.2) for _ in goals]
    onset = rng.uniform(0.0, 0.12)
    total = onset + sum(durations) + dwell * (len(goals) - 1) + 0.2
    frames = int(np.ceil(total * FPS)) if frames is None else frames
    times = np.arange(frames) / FPS
    path = np.repeat(position[None], frames, 0)
    labels = np.full(frames, goals[0])
    begin, ends = onset, []
    for k, (goal, duration) in enumerate(zip(goals, durations)):
        amplitude = targets[goal] - position
        direction = amplitude / max(np.linalg.norm(amplitude), 1e-9)
        path = path + minimum_jerk((times - begin) / duration)[:, None] * amplitude
        path = path + _wobble(times, begin, duration, direction, wobble, rng)
        end = begin + duration
        ends.append(min(frames - 1, int(np.ceil(end * FPS))))
        if k + 1 < len(goals):
            labels[times >= end + dwell] = goals[k + 1]
        position = targets[goal]
        begin = end + dwell
    path = path + tremor * rng.standard_normal(path.shape)
    z = path + sigma_o * rng.standard_normal(path.shape)
    return Clip(torch.tensor(z, dtype=torch.float32), path, labels, None, onset_frame=int(np.ceil(onset * FPS)),
                end_frame=ends[-1], info={"durations": durations, "segment_ends": ends, "goals": list(goals)})


def clip_set(num_targets: int, count: int, switch: bool, seed, frames: int = 55):
    """``count`` human-like reaches among ``layout(num_targets)``, feints when ``switch``: ``(targets, clips)``.

    Goals are uniform; a feint's new goal is uniform over the other targets.
    """
    rng = np.random.default_rng(seed)
    targets = layout(num_targets)
    clips = []
    for _ in range(count):
        goal = int(rng.integers(num_targets))
        other = int(rng.choice([k for k in range(num_targets) if k != goal])) if switch else None
        clips.append(human_reach(targets, goal, switch_to=other, frames=frames, seed=rng))
    return targets, clips


def model_reach(net, goal: int, frames: int = 38, seed=None) -> Clip:
    """A clip sampled from the reaching DBN itself with the goal clamped to ``goal``."""
    from ..graph.simulate import simulate

    sample = simulate(net, frames, seed=seed, clamp={"i": goal})
    z = sample["z"].float()
    return Clip(z, sample["x"].double().numpy(), np.full(frames, goal), None, end_frame=frames - 1)
