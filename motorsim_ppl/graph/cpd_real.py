"""Real-valued CPD families: linear-Gaussian given their discrete parents.

``linear_form`` returns the weights, bias and noise scale of each family, so the
exact engines, the optimal proposal and Rao-Blackwellisation can be derived from
the declaration (see ``inference/gaussian.py``). Shapes as in ``graph/cpd.py``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..errors import ModelError
from .cpd_base import CPD, gaussian_log_prob, take_rows
from .cpd_base import as_tensor as _tensor
from .cpd_base import check_scale as _check_scale
from .cpd_base import copy_with as _copy_with
from .spaces import Discrete, Real


@dataclass
class LinearForm:
    """``child = sum_p weights[p] @ parent_p + bias + scale * eps``.

    ``weights`` maps the index of a real parent in ``given`` to a matrix
    ``S + (D, D_p)`` (broadcastable); ``bias`` and ``scale`` are ``S + (D,)``.
    """

    weights: dict
    bias: torch.Tensor
    scale: torch.Tensor


class RealCPD(CPD):
    child_space = Real

    def mean_scale(self, parents) -> tuple[torch.Tensor, torch.Tensor]:
        raise NotImplementedError

    def linear_form(self, parents) -> LinearForm:
        raise NotImplementedError

    def sample(self, parents, generator, shape=()):
        mean, scale = self.mean_scale(parents)
        if shape:
            mean = mean.expand(*shape, mean.shape[-1])
        noise = torch.randn(mean.shape, generator=generator, dtype=mean.dtype, device=mean.device)
        return mean + scale * noise

    def log_prob(self, value, parents):
        mean, scale = self.mean_scale(parents)
        return gaussian_log_prob(value, mean, scale)

    def distribution(self, parents):
        mean, scale = self.mean_scale(parents)
        return torch.distributions.Independent(torch.distributions.Normal(mean, scale.expand_as(mean)), 1)

    def _check_real_parent(self, ref, space, dim=None):
        if not isinstance(space, Real):
            raise ModelError(f"node {self.node!r}: {self.family} parent {str(ref)!r} must be Real, got {space}")
        if dim is not None and space.dim != dim:
            raise ModelError(f"node {self.node!r}: {self.family} parent {str(ref)!r} has dim {space.dim}, "
                             f"expected {dim}")

    def _floats(self, dtype, device, names):
        return {n: getattr(self, n).to(dtype=dtype, device=device) for n in names}


class Gaussian(RealCPD):
    """``N(parent, scale^2)``: mean is the single real parent (same dim)."""

    family = "Gaussian"

    def __init__(self, scale, given=()):
        super().__init__(given)
        self.scale = scale

    def bind(self, node, space, init=None):
        super().bind(node, space, init)
        if len(self.parents) != 1:
            raise ModelError(f"node {node!r}: Gaussian needs exactly one real parent (its mean), got "
                             f"{[str(p) for p in self.parents]}; use LinearGaussian for several")
        self.scale = _tensor(self.scale, "Gaussian scale", node)
        _check_scale(self.scale, node, "Gaussian")
        if self.scale.dim() > 1 or (self.scale.dim() == 1 and self.scale.shape[0] not in (1, space.dim)):
            raise ModelError(f"node {node!r}: Gaussian scale has shape {tuple(self.scale.shape)}; "
                             f"expected a scalar or shape ({space.dim},)")
        return self

    def check_parents(self, parent_spaces):
        self._check_real_parent(self.parents[0], parent_spaces[0], self.space.dim)

    def mean_scale(self, parents):
        return parents[0], self.scale.expand(self.space.dim)

    def linear_form(self, parents):
        eye = torch.eye(self.space.dim, dtype=self.scale.dtype, device=self.scale.device)
        zeros = torch.zeros(self.space.dim, dtype=self.scale.dtype, device=self.scale.device)
        return LinearForm({0: eye}, zeros, self.scale.expand(self.space.dim))

    def cast(self, dtype, device=None):
        return _copy_with(self, **self._floats(dtype, device, ["scale"]))

    def to_spec(self):
        return {**super().to_spec(), "scale": self.scale.tolist()}


class LinearGaussian(RealCPD):
    """``N(sum_p W_p parent_p + bias, scale^2)``.

    ``weights``: one entry per *real* parent in ``given`` order, each a scalar, a
    ``(D,)`` diagonal or a ``(D, D_p)`` matrix. ``bias`` is ``(D,)`` or, with
    discrete parents, ``(*discrete_cards, D)``; ``scale`` is a scalar, ``(D,)``,
    ``(*discrete_cards,)`` or ``(*discrete_cards, D)``.
    """

    family = "LinearGaussian"

    def __init__(self, weights=(), bias=0.0, scale=1.0, given=()):
        super().__init__(given)
        self.weights, self.bias, self.scale = weights, bias, scale

    def bind(self, node, space, init=None):
        super().bind(node, space, init)
        self.weights = [_tensor(w, "LinearGaussian weight", node) for w in self.weights]
        self.bias = _tensor(self.bias, "LinearGaussian bias", node)
        self.scale = _tensor(self.scale, "LinearGaussian scale", node)
        _check_scale(self.scale, node, "LinearGaussian")
        if not bool(torch.isfinite(self.bias).all()) or not all(bool(torch.isfinite(w).all()) for w in self.weights):
            raise ModelError(f"node {node!r}: LinearGaussian weights and bias must be finite")
        return self

    def check_parents(self, parent_spaces):
        real = [(r, s) for r, s in zip(self.parents, parent_spaces) if isinstance(s, Real)]
        discrete = [s.card for s in parent_spaces if isinstance(s, Discrete)]
        node, dim = self.node, self.space.dim
        if len(real) != len(self.weights):
            raise ModelError(f"node {node!r}: LinearGaussian has {len(self.weights)} weights but "
                             f"{len(real)} real parents {[str(r) for r, _ in real]}; give one weight per real parent")
        matrices = []
        for (ref, space), w in zip(real, self.weights):
            if w.dim() == 0:
                if space.dim != dim:
                    raise ModelError(f"node {node!r}: scalar weight for parent {str(ref)!r} needs dim {dim}, "
                                     f"parent has {space.dim}; give a ({dim}, {space.dim}) matrix")
                w = w * torch.eye(dim, dtype=w.dtype)
            elif w.dim() == 1:
                if w.shape[0] != dim or space.dim != dim:
                    raise ModelError(f"node {node!r}: diagonal weight for parent {str(ref)!r} has shape "
                                     f"{tuple(w.shape)}; expected ({dim},) with a parent of dim {dim}")
                w = torch.diag(w)
            elif tuple(w.shape) != (dim, space.dim):
                raise ModelError(f"node {node!r}: weight for parent {str(ref)!r} has shape {tuple(w.shape)}, "
                                 f"expected ({dim}, {space.dim})")
            matrices.append(w)
        self.weights = matrices
        cards = tuple(discrete)
        if tuple(self.bias.shape) not in ((), (dim,), (*cards, dim)):
            raise ModelError(f"node {node!r}: LinearGaussian bias has shape {tuple(self.bias.shape)}, expected "
                             f"({dim},) or {(*cards, dim)} (indexed by discrete parents)")
        if tuple(self.scale.shape) not in ((), (dim,), cards, (*cards, dim)):
            raise ModelError(f"node {node!r}: LinearGaussian scale has shape {tuple(self.scale.shape)}, expected "
                             f"(), ({dim},), {cards} or {(*cards, dim)}")
        self._real_index = [i for i, s in enumerate(parent_spaces) if isinstance(s, Real)]
        self._discrete_index = [i for i, s in enumerate(parent_spaces) if isinstance(s, Discrete)]
        # Normalise to (*cards, D) so indexing by the discrete parents is uniform.
        self._spec_bias, self._spec_scale = self.bias, self.scale
        self.bias = self.bias.expand(*cards, dim).clone() if self.bias.dim() <= 1 else self.bias
        scale = self.scale
        if cards and tuple(scale.shape) == cards:
            scale = scale.unsqueeze(-1)
        self.scale = scale.expand(*cards, dim).clone()

    @property
    def real_index(self) -> list[int]:
        """Positions in ``given`` of the real parents (one weight matrix each, in order)."""
        return self._real_index

    @property
    def discrete_index(self) -> list[int]:
        """Positions in ``given`` of the discrete parents that index ``bias`` and ``scale``."""
        return self._discrete_index

    def _indexed(self, table, parents):
        if not self._discrete_index:
            return table
        return table[tuple(parents[i].long() for i in self._discrete_index)]

    def linear_form(self, parents):
        bias = self._indexed(self.bias, parents)
        scale = self._indexed(self.scale, parents)
        return LinearForm(dict(zip(self._real_index, self.weights)), bias, scale)

    def mean_scale(self, parents):
        form = self.linear_form(parents)
        mean = form.bias
        for i, w in form.weights.items():
            mean = mean + (w @ parents[i].unsqueeze(-1)).squeeze(-1)
        return mean, form.scale

    def cast(self, dtype, device=None):
        return _copy_with(self, weights=[w.to(dtype=dtype, device=device) for w in self.weights],
                          **self._floats(dtype, device, ["bias", "scale"]))

    def to_spec(self):
        bias = getattr(self, "_spec_bias", self.bias)
        scale = getattr(self, "_spec_scale", self.scale)
        return {**super().to_spec(), "weights": [w.tolist() for w in self.weights], "bias": bias.tolist(),
                "scale": scale.tolist()}


class Attractor(RealCPD):
    """Inverse model of a potential field: ``u ~ N(gain_i (targets[i] - x), scale_i^2)``.

    ``given=[x[t-1], i]``; ``targets`` ``(K, D)``; ``gain`` scalar or ``(K,)``;
    ``scale`` scalar, ``(K,)`` or ``(K, D)`` (the paper's sigma_i, eq. of §3).
    """

    family = "Attractor"

    def __init__(self, targets, gain=1.0, scale=1.0, given=()):
        super().__init__(given)
        self.targets, self.gain, self.scale = targets, gain, scale

    def bind(self, node, space, init=None):
        super().bind(node, space, init)
        if len(self.parents) != 2:
            raise ModelError(f"node {node!r}: Attractor needs given=[state, action] (e.g. ['x[t-1]', 'i']), "
                             f"got {[str(p) for p in self.parents]}")
        self.targets = _tensor(self.targets, "Attractor targets", node)
        if self.targets.dim() != 2 or self.targets.shape[1] != space.dim:
            raise ModelError(f"node {node!r}: Attractor targets have shape {tuple(self.targets.shape)}, "
                             f"expected (num_targets, {space.dim})")
        if not bool(torch.isfinite(self.targets).all()):
            raise ModelError(f"node {node!r}: Attractor targets must be finite")
        k = self.targets.shape[0]
        self.gain = _tensor(self.gain, "Attractor gain", node)
        self.scale = _tensor(self.scale, "Attractor scale", node)
        _check_scale(self.scale, node, "Attractor")
        if not bool(torch.isfinite(self.gain).all()):
            raise ModelError(f"node {node!r}: Attractor gain must be finite")
        if tuple(self.gain.shape) not in ((), (k,)):
            raise ModelError(f"node {node!r}: Attractor gain has shape {tuple(self.gain.shape)}, "
                             f"expected () or ({k},)")
        if tuple(self.scale.shape) not in ((), (k,), (k, space.dim)):
            raise ModelError(f"node {node!r}: Attractor scale has shape {tuple(self.scale.shape)}, "
                             f"expected (), ({k},) or ({k}, {space.dim})")
        return self

    def check_parents(self, parent_spaces):
        self._check_real_parent(self.parents[0], parent_spaces[0], self.space.dim)
        action = parent_spaces[1]
        if not isinstance(action, Discrete) or action.card != self.targets.shape[0]:
            raise ModelError(f"node {self.node!r}: Attractor action parent {str(self.parents[1])!r} must be "
                             f"Discrete({self.targets.shape[0]}) (one value per target), got {action}")

    def _per_action(self, action):
        gain = take_rows(self.gain, action).unsqueeze(-1) if self.gain.dim() else self.gain
        scale = self.scale
        if scale.dim() == 1:
            scale = take_rows(scale, action).unsqueeze(-1)
        elif scale.dim() == 2:
            scale = take_rows(scale, action)
        return gain, scale

    def mean_scale(self, parents):
        state, action = parents[0], parents[1].long()
        gain, scale = self._per_action(action)
        mean = gain * (take_rows(self.targets, action) - state)
        return mean, scale.expand_as(mean) if scale.dim() else scale.expand(mean.shape)

    def linear_form(self, parents):
        action = parents[1].long()
        gain, scale = self._per_action(action)
        dim = self.space.dim
        eye = torch.eye(dim, dtype=self.targets.dtype, device=self.targets.device)
        # A shared gain and scale give weights without particle dims: the Gaussian
        # kernels then factor once for all particles instead of once per particle.
        weight = -gain.unsqueeze(-1) * eye
        bias = gain * take_rows(self.targets, action)
        return LinearForm({0: weight}, bias, scale.expand(*scale.shape[:-1], dim) if scale.dim() else
                          scale.expand(dim))

    def cast(self, dtype, device=None):
        return _copy_with(self, **self._floats(dtype, device, ["targets", "gain", "scale"]))

    def to_spec(self):
        return {**super().to_spec(), "targets": self.targets.tolist(), "gain": self.gain.tolist(),
                "scale": self.scale.tolist()}


class Kinematic(RealCPD):
    """Forward model: ``x_t ~ N(x_{t-1} + dt * u_t, scale^2)``; ``given=[x[t-1], u]``."""

    family = "Kinematic"

    def __init__(self, dt, scale, given=()):
        super().__init__(given)
        self.dt, self.scale = dt, scale

    def bind(self, node, space, init=None):
        super().bind(node, space, init)
        if len(self.parents) != 2:
            raise ModelError(f"node {node!r}: Kinematic needs given=[state, control] (e.g. ['x[t-1]', 'u']), "
                             f"got {[str(p) for p in self.parents]}")
        self.dt = float(self.dt)
        if not math.isfinite(self.dt) or self.dt <= 0:
            raise ModelError(f"node {node!r}: Kinematic dt must be a positive number of seconds, got {self.dt!r}")
        self.scale = _tensor(self.scale, "Kinematic scale", node)
        _check_scale(self.scale, node, "Kinematic")
        if tuple(self.scale.shape) not in ((), (space.dim,)):
            raise ModelError(f"node {node!r}: Kinematic scale has shape {tuple(self.scale.shape)}, "
                             f"expected () or ({space.dim},)")
        return self

    def check_parents(self, parent_spaces):
        for ref, space in zip(self.parents, parent_spaces):
            self._check_real_parent(ref, space, self.space.dim)

    def mean_scale(self, parents):
        mean = parents[0] + self.dt * parents[1]
        return mean, self.scale.expand(mean.shape)

    def linear_form(self, parents):
        dim = self.space.dim
        eye = torch.eye(dim, dtype=self.scale.dtype, device=self.scale.device)
        zeros = torch.zeros(dim, dtype=self.scale.dtype, device=self.scale.device)
        return LinearForm({0: eye, 1: self.dt * eye}, zeros, self.scale.expand(dim))

    def cast(self, dtype, device=None):
        return _copy_with(self, **self._floats(dtype, device, ["scale"]))

    def to_spec(self):
        return {**super().to_spec(), "dt": self.dt, "scale": self.scale.tolist()}


