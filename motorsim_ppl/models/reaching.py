"""The paper's reaching task (Dindo, Zambuto & Pezzulo 2011, §3).

Targets on a table act as attractors. Each goal-directed action ``i`` couples
an inverse model (a potential field toward target ``g_i``) with a forward model
(kinematic integration)::

    c            ~ p(c)                                   context
    i            ~ p(i | c)                               contextual induction, then persists
    u_t | x, i   ~ N(gain (g_i - x_{t-1}), sigma_i^2)     inverse model
    x_t | x, u   ~ N(x_{t-1} + dt u_t, sigma_f^2)         forward model
    z_t | x_t    ~ N(x_t, sigma_o^2)                      observation

with ``x_0 ~ N(x0, sigma_0^2)`` and ``z_0 ~ N(x_0, sigma_o^2)``.

>>> import numpy as np, motorsim_ppl as msp
>>> from motorsim_ppl.models import reaching
>>> net = reaching.build(np.array([[0.3, 0.3], [-0.3, 0.3]]))
>>> sorted(net.nodes)
['c', 'i', 'u', 'x', 'z']
"""
from __future__ import annotations

import numpy as np

from .. import cpd
from ..errors import ModelError
from ..graph import DBN, Discrete, Real

DEFAULTS = dict(gain=1.0, sigma_i=0.3, sigma_f=0.005, sigma_o=0.01, x0=(0.0, 0.0), sigma_0=0.02, dt=0.04)


def build(targets, gain=1.0, sigma_i=0.3, sigma_f=0.005, sigma_o=0.01, x0=None, sigma_0=0.02, dt=0.04,
          context_prior=None, action_prior=None, stay=None, name: str = "reaching") -> DBN:
    """The reaching DBN with nodes ``c, i, u, x, z``.

    Parameters
    ----------
    targets : ``(K, D)`` goal positions, one inverse-forward pair each.
    context_prior : ``p(c)``, shape ``(C,)``; default a single context.
    action_prior : ``p(i | c)``, shape ``(C, K)`` or ``(K,)``; default uniform.
    x0 : where the hand starts, shape ``(D,)`` or a scalar; ``None``: the origin.
    stay : ``None`` (the goal persists, as in the paper) or a probability: the goal
        then follows ``cpd.Sticky(stay)``, the explicit switching transition that
        §2.3 rejects as too costly (the baseline for novelty detection).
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
    x0 = np.zeros(dim) if x0 is None else np.asarray(x0, dtype=np.float64)
    try:
        x0 = np.broadcast_to(x0, (dim,)).copy()
    except ValueError:
        raise ModelError(f"reaching.build: x0 has shape {x0.shape} but the targets are {dim}-d; pass x0 with "
                         f"shape ({dim},) or a scalar") from None
    net = DBN(name)
    net.node("c", Discrete(num_contexts), init=cpd.Table(context_prior))
    net.node("i", Discrete(num_targets), init=cpd.Table(action_prior, given=["c"]),
             cpd=cpd.Persist() if stay is None else cpd.Sticky(stay))
    net.node("u", Real(dim), cpd=cpd.Attractor(targets, gain=gain, scale=sigma_i, given=["x[t-1]", "i"]))
    net.node("x", Real(dim), init=cpd.LinearGaussian([], bias=x0, scale=sigma_0),
             cpd=cpd.Kinematic(dt, sigma_f, given=["x[t-1]", "u"]))
    net.node("z", Real(dim), cpd=cpd.Gaussian(sigma_o, given=["x"]), observed=True)
    return net
