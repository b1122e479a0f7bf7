"""The paper's reaching task (Dindo, Zambuto & Pezzulo 2011, §3), with human-like inverse models.

Targets on a table act as goals. Each goal-directed action ``i`` couples an
inverse model (a controller toward target ``g_i``) with a forward model
(kinematic integration). The paper's inverse model is a potential field::

    c            ~ p(c)                                   context
    i            ~ p(i | c)                               contextual induction, then persists
    u_t | x, i   ~ N(gain (g_i - x_{t-1}), sigma_i^2)     inverse model
    x_t | x, u   ~ N(x_{t-1} + dt u_t, sigma_f^2)         forward model
    z_t | x_t    ~ N(x_t, sigma_o^2)                      observation

with ``x_0 ~ N(x0, sigma_0^2)`` and ``z_0 ~ N(x_0, sigma_o^2)``. A potential field
moves fastest at the start; human reaches have bell-shaped speed profiles
(Flash & Hogan 1985). ``inverse=`` swaps the inverse model for a human-like
one (``models/inverse.py``): ``"second_order"`` (a damped spring on the
velocity command, node ``u`` then reads ``u[t-1]``) or ``"minimum_jerk"``
(Hoff & Arbib's time-to-go controller, with velocity ``v``, acceleration ``a``,
a latent ``duration`` and ``onset`` and a frame clock ``phase``). All three keep
the real nodes linear-Gaussian given the discrete ones, so ``msp.exact`` and
Rao-Blackwellised SMC apply.

>>> import numpy as np, motorsim_ppl as msp
>>> from motorsim_ppl.models import reaching
>>> net = reaching.build(np.array([[0.3, 0.3], [-0.3, 0.3]]))
>>> sorted(net.nodes)
['c', 'i', 'u', 'x', 'z']
>>> sorted(reaching.build(np.array([[0.3, 0.3], [-0.3, 0.3]]), inverse="second_order").nodes)
['c', 'i', 'u', 'x', 'z']
"""
from __future__ import annotations

import numpy as np

from .. import cpd
from ..errors import ModelError
from ..graph import DBN, Discrete
from .inverse import INVERSE_MODELS, Hand, inverse_model

DEFAULTS = dict(gain=1.0, sigma_i=0.3, sigma_f=0.005, sigma_o=0.01, x0=(0.0, 0.0), sigma_0=0.02, dt=0.04)


def build(targets, gain=1.0, sigma_i=0.3, sigma_f=0.005, sigma_o=0.01, x0=None, sigma_0=0.02, dt=0.04,
          context_prior=None, action_prior=None, stay=None, inverse="potential", name: str = "reaching") -> DBN:
    """The reaching DBN with nodes ``c, i, u, x, z`` (and the inverse model's own nodes).

    Parameters
    ----------
    targets : ``(K, D)`` goal positions, one inverse-forward pair each.
    context_prior : ``p(c)``, shape ``(C,)``; default a single context.
    action_prior : ``p(i | c)``, shape ``(C, K)`` or ``(K,)``; default uniform.
    x0 : where the hand starts, shape ``(D,)`` or a scalar; ``None``: the origin.
    stay : ``None`` (the goal persists, as in the paper) or a probability: the goal
        then follows ``cpd.Sticky(stay)``, the explicit switching transition that
        §2.3 rejects as too costly (the baseline for novelty detection).
    inverse : ``"potential"`` (the paper's; ``gain`` and ``sigma_i`` are its
        parameters), ``"second_order"``, ``"minimum_jerk"`` (their fitted defaults,
        ``models/inverse.py``) or an ``inverse.SecondOrder(...)`` /
        ``inverse.MinimumJerk(...)`` / ``inverse.Potential(...)`` with parameters of its own.
    """
    targets = np.asarray(targets, dtype=np.float64)
    if targets.ndim != 2 or targets.shape[0] < 1:
        raise ModelError(f"reaching.build: targets must have shape (num_targets, dim), got {targets.shape}")
    num_targets, dim = targets.shape
    context_prior = np.ones(1) if context_prior is None else np.asarray(context_prior, dtype=np.float64)
    num_contexts = context_prior.shape[0]
    if action_prior is None:
        action_prior = np.full((num_contexts, num_targets), 1.0 / num_targets)
    action_prior = np.asarray(action_prior, dtype=np.float64)
    if action_prior.ndim == 1:
        action_prior = np.broadcast_to(action_prior, (num_contexts, num_targets)).copy()
    hand = Hand(targets, start_position(x0, dim), sigma_0, sigma_f, sigma_o, dt)
    controller = inverse_model(inverse, gain=gain, sigma_i=sigma_i)
    net = DBN(name)
    net.node("c", Discrete(num_contexts), init=cpd.Table(context_prior))
    net.node("i", Discrete(num_targets), init=cpd.Table(action_prior, given=["c"]),
             cpd=cpd.Persist() if stay is None else cpd.Sticky(stay))
    controller.declare(net, hand, action="i")
    return net


def start_position(x0, dim: int) -> np.ndarray:
    """``x0`` as a ``(dim,)`` array (the origin for ``None``), or ``ModelError`` naming the mismatch."""
    x0 = np.zeros(dim) if x0 is None else np.asarray(x0, dtype=np.float64)
    try:
        return np.broadcast_to(x0, (dim,)).copy()
    except ValueError:
        raise ModelError(f"reaching.build: x0 has shape {x0.shape} but the targets are {dim}-d; pass x0 with "
                         f"shape ({dim},) or a scalar") from None


__all__ = ["DEFAULTS", "INVERSE_MODELS", "build", "start_position"]
