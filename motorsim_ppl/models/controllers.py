"""Human-like inverse models as linear feedback laws: the matrices the reaching DBN declares.

Both controllers keep the inverse model linear-Gaussian given the discrete
latents, so the exact Kalman bank and Rao-Blackwellised SMC apply to them.

**Second order** (a critically damped spring toward the goal, the
infinite-horizon LQG-style policy of Qian et al. 2012). The velocity command
``u`` integrates an acceleration ``K_p (g - x) - K_d u``::

    u_t = u_{t-1} + dt (K_p (g_i - x_{t-1}) - K_d u_{t-1}) + N(0, sigma_u^2)
    x_t = x_{t-1} + dt u_t + N(0, sigma_f^2)

From rest the speed rises and falls (``K_p = w^2, K_d = 2 w``: ``|v(t)| = A w^2 t
e^{-w t}``, a skewed bell peaking at ``1/w``), unlike the potential field's
front-loaded ``A gain e^{-gain t}``.

**Minimum jerk with time-to-go** (Hoff & Arbib 1993). From the state
``(p, v, a)`` at elapsed time ``e`` of a movement of duration ``T`` starting at
``onset``, the plan is the quintic ``q(s)`` with ``q(0) = p, q'(0) = v,
q''(0) = a`` and ``q(D) = g, q'(D) = q''(D) = 0``, ``D = T - e`` the time to go;
one frame later the state is ``(q(h), q'(h), q''(h))``. That map is linear in
``(p, v, a, g)`` with coefficients that depend only on ``(e, T)`` (the
closed-loop form of Hoff & Arbib's law ``jerk = -60/D^3 (p - g) - 36/D^2 v - 9/D a``,
integrated exactly over the frame instead of by an Euler step that diverges as
``D -> 0``). Before the onset the hand rests; once ``D <= h`` the plan ends
at ``(g, 0, 0)`` and the hand holds still.

>>> import numpy as np
>>> from motorsim_ppl.models import controllers
>>> step = controllers.minimum_jerk_step(elapsed=0.0, duration=1.0, dt=1.0)  # one frame = the whole reach
>>> np.round(step, 12)[0]          # lands on the goal: p' = 0 p + 0 v + 0 a + 1 g
array([0., 0., 0., 1.])
"""
from __future__ import annotations

import numpy as np

from ..errors import ModelError


def _quintic_step(time_to_go: float, step: float) -> np.ndarray:
    """``(3, 4)``: ``(q(s), q'(s), q''(s))`` from ``(p, v, a, g)`` along the minimum-jerk plan of length ``D``."""
    D, s = time_to_go, step
    # q(s) = p + v s + a s^2 / 2 + c3 s^3 + c4 s^4 + c5 s^5; the end conditions fix c3..c5.
    ends = np.array([[D**3, D**4, D**5], [3 * D**2, 4 * D**3, 5 * D**4], [6 * D, 12 * D**2, 20 * D**3]])
    start = np.array([[1.0, D, D**2 / 2, -1.0], [0.0, 1.0, D, 0.0], [0.0, 0.0, 1.0, 0.0]])  # rows of (p, v, a, g)
    coefficients = np.linalg.solve(ends, -start)                      # (3, 4): c3..c5 from (p, v, a, g)
    basis = np.array([[1.0, s, s**2 / 2], [0.0, 1.0, s], [0.0, 0.0, 1.0]])
    powers = np.array([[s**3, s**4, s**5], [3 * s**2, 4 * s**3, 5 * s**4], [6 * s, 12 * s**2, 20 * s**3]])
    return np.concatenate([basis, np.zeros((3, 1))], 1) + powers @ coefficients


def minimum_jerk_step(elapsed: float, duration: float, dt: float) -> np.ndarray:
    """The one-frame state map ``(3, 4)`` of the minimum-jerk controller.

    ``(p, v, a)_{t} = step @ (p, v, a, g)_{t-1}`` per spatial axis, where
    ``elapsed`` is the movement time at frame ``t - 1`` (negative before the
    onset) and ``duration`` the movement time ``T``.

    Shapes: returns ``(3, 4)``, rows ``(p, v, a)``, columns ``(p, v, a, g)``.
    """
    if not (duration > 0 and dt > 0):
        raise ModelError(f"minimum_jerk_step: duration and dt must be positive, got {duration!r}, {dt!r}")
    rest = np.array([[1.0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0]])     # hold position, zero velocity/acceleration
    if elapsed + dt <= 0:
        return rest
    if elapsed < 0:
        # The movement starts inside this frame from rest: rest until the onset, then plan.
        return _plan(duration, elapsed + dt) @ np.vstack([rest, [0, 0, 0, 1.0]])
    # A time to go within rounding of zero means the movement is over (``0.96 - 0.06`` is not ``0.9``).
    return _plan(duration - elapsed, dt) if duration - elapsed > 1e-9 else rest


def _plan(time_to_go: float, step: float) -> np.ndarray:
    if time_to_go <= step:
        return np.array([[0.0, 0, 0, 1], [0, 0, 0, 0], [0, 0, 0, 0]])  # the plan ends inside the frame: at the goal
    return _quintic_step(time_to_go, step)


def minimum_jerk_table(durations, onsets, frames: int, dt: float) -> np.ndarray:
    """Per-frame maps for every (duration, onset): ``(len(durations), len(onsets), frames, 3, 4)``.

    Entry ``[d, o, k]`` maps the state at frame ``k - 1`` to frame ``k`` (``k = 0``
    is unused: slice 0 has its own prior); frame ``k - 1`` is at elapsed time
    ``(k - 1) dt - onsets[o]``.
    """
    durations, onsets = np.atleast_1d(durations).astype(float), np.atleast_1d(onsets).astype(float)
    table = np.zeros((len(durations), len(onsets), frames, 3, 4))
    for d, duration in enumerate(durations):
        for o, onset in enumerate(onsets):
            for k in range(1, frames):
                table[d, o, k] = minimum_jerk_step((k - 1) * dt - onset, duration, dt)
    table[:, :, 0] = table[:, :, 1]
    return table


def critically_damped(frequency: float, damping_ratio: float = 1.0) -> tuple[float, float]:
    """``(K_p, K_d) = (w^2, 2 zeta w)``: stiffness and damping of the second-order controller."""
    if not (frequency > 0 and damping_ratio > 0):
        raise ModelError(f"critically_damped: frequency and damping_ratio must be positive, got "
                         f"{frequency!r}, {damping_ratio!r}")
    return frequency**2, 2 * damping_ratio * frequency


__all__ = ["critically_damped", "minimum_jerk_step", "minimum_jerk_table"]
