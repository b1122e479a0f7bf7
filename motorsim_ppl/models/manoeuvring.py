"""A manoeuvring target: switching linear dynamics with mode-indexed ``LinearGaussian`` weights.

The classic benchmark of the interacting-multiple-model filter (Blom &
Bar-Shalom 1988): a target in the plane with state ``x = (p_x, p_y, v_x, v_y)``
moves in one of three modes -- straight on, a coordinated turn left, a
coordinated turn right -- and a sensor measures its position::

    m_t          ~ Persist (static mode) or Sticky(stay) (manoeuvres)
    x_t | x, m   ~ N(F[m] x_{t-1}, q^2)                  F[m]: constant velocity or turn at +-rate
    y_t | x_t    ~ N(H x_t, r^2)                         H: the position

``F`` has shape ``(3, 4, 4)``: one weight matrix per mode, indexed by the
discrete parent ``m`` (``cpd.LinearGaussian(F, ..., given=["x[t-1]", "m"])``).

>>> from motorsim_ppl.models import manoeuvring
>>> sorted(manoeuvring.build().nodes)
['m', 'x', 'y']

Shapes: observations ``y`` ``(T, 2)``; ``marginal("m")`` ``(T, 3)``.
"""
from __future__ import annotations

import numpy as np

from .. import cpd
from ..errors import ModelError
from ..graph import DBN, Discrete, Real

MODES = ("straight", "left", "right")


def transitions(rate: float, dt: float) -> np.ndarray:
    """``(3, 4, 4)``: constant velocity, and the exact coordinated turn at ``+rate`` and ``-rate`` rad/s."""
    out = []
    for omega in (0.0, rate, -rate):
        if omega == 0.0:
            drift, rotate = dt * np.eye(2), np.eye(2)
        else:
            s, c = np.sin(omega * dt), np.cos(omega * dt)
            drift = np.array([[s, c - 1], [1 - c, s]]) / omega
            rotate = np.array([[c, -s], [s, c]])
        out.append(np.block([[np.eye(2), drift], [np.zeros((2, 2)), rotate]]))
    return np.stack(out)


def build(rate: float = 0.5, dt: float = 0.5, process: float = 0.05, sensor: float = 0.5, stay: float | None = None,
          start=(0.0, 0.0, 5.0, 0.0), start_scale=(1.0, 1.0, 1.0, 1.0), name: str = "manoeuvring") -> DBN:
    """The 3-mode target; ``stay=None``: the mode is static (exact Kalman bank), else ``Sticky(stay)`` (IMM, SMC).

    ``rate`` turn rate (rad/s), ``dt`` frame time (s), ``process`` the state noise
    scale, ``sensor`` the position noise scale, ``start``/``start_scale`` the
    prior of ``x_0``.
    """
    if not (rate > 0 and dt > 0 and process > 0 and sensor > 0):
        raise ModelError(f"manoeuvring.build: rate, dt, process and sensor must be positive, got "
                         f"{rate!r}, {dt!r}, {process!r}, {sensor!r}")
    net = DBN(name)
    net.node("m", Discrete(3), init=cpd.Table(np.full(3, 1 / 3)),
             cpd=cpd.Persist() if stay is None else cpd.Sticky(stay))
    net.node("x", Real(4), init=cpd.LinearGaussian([], bias=np.asarray(start, float), scale=np.asarray(start_scale)),
             cpd=cpd.LinearGaussian([transitions(rate, dt)], bias=np.zeros(4), scale=process, given=["x[t-1]", "m"]))
    position = np.concatenate([np.eye(2), np.zeros((2, 2))], 1)
    net.node("y", Real(2), cpd=cpd.LinearGaussian([position], bias=np.zeros(2), scale=sensor, given=["x"]),
             observed=True)
    return net


__all__ = ["MODES", "build", "transitions"]
