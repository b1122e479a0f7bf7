"""Real-valued CPD families: linear-Gaussian given their discrete parents.

``linear_form`` returns the weights, bias and noise of each family, so the
exact engines, the optimal proposal and Rao-Blackwellisation can be derived from
the declaration (see ``inference/gaussian.py``). Noise comes as ``scale=``
(independent; ``0`` is a deterministic node), ``cov=`` or ``scale_tril=``
(full covariance; see ``graph/noise.py``). Shapes as in ``graph/cpd.py``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..errors import ModelError
from .cpd_base import CPD, take_rows
from .cpd_base import as_tensor as _tensor
from .cpd_base import copy_with as _copy_with
from .noise import diagonal_log_prob, factor_log_prob, noise_distribution, parse_noise, sample_noise
from .spaces import Discrete, Real


@dataclass
class LinearForm:
    """``child = sum_p weights[p] @ parent_p + bias + scale * eps``.

    ``weights`` maps the index of a real parent in ``given`` to a matrix
    ``S + (D, D_p)`` (broadcastable); ``bias`` and ``scale`` are ``S + (D,)``.
    ``noise_factor`` ``S + (D, D)`` is a square root of a full noise covariance
    (``eps ~ N(0, G G^T)`` in place of ``scale * eps``); ``None``: independent noise.
    """

    weights: dict
    bias: torch.Tensor
    scale: torch.Tensor
    noise_factor: torch.Tensor | None = None


class RealCPD(CPD):
    child_space = Real
    noise_factor: torch.Tensor | None = None   # full-covariance noise, leading dims as the family's scale
    _noise_spec: dict = {}

    def mean_scale(self, parents) -> tuple[torch.Tensor, torch.Tensor]:
        raise NotImplementedError

    def linear_form(self, parents) -> LinearForm:
        raise NotImplementedError

    def factor_at(self, parents) -> torch.Tensor | None:
        """The noise factor ``S + (D, D)`` at these parents (``None``: independent noise)."""
        return self.noise_factor

    @property
    def deterministic(self) -> bool:
        """True when the node has no noise at all (``scale=0``): it is computed, never sampled."""
        if self.noise_factor is not None:
            return bool((self.noise_factor == 0).all())
        return bool((self.scale == 0).all())

    def sample(self, parents, generator, shape=()):
        mean, scale = self.mean_scale(parents)
        if shape:
            mean = mean.expand(*shape, mean.shape[-1])
        return sample_noise(mean, scale, self.factor_at(parents), generator)

    def log_prob(self, value, parents):
        mean, scale = self.mean_scale(parents)
        factor = self.factor_at(parents)
        if factor is not None:
            return factor_log_prob(value, mean, factor, self.node)
        return diagonal_log_prob(value, mean, scale)

    def distribution(self, parents):
        mean, scale = self.mean_scale(parents)
        return noise_distribution(mean, scale, self.factor_at(parents), self.node)

    def _bind_noise(self, scale, cov, scale_tril, default_scale=None):
        noise = parse_noise(self.node, self.family, self.space.dim, scale, cov, scale_tril, default_scale)
        self._noise_spec = noise.spec
        return noise

    def _noise_to_spec(self) -> dict:
        (key, value), = self._noise_spec.items()
        return {key: value.tolist()}

    def _cast_noise(self, dtype, device) -> dict:
        factor = self.noise_factor
        return {"noise_factor": None if factor is None else factor.to(dtype=dtype, device=device)}

    def _check_real_parent(self, ref, space, dim=None):
        if not isinstance(space, Real):
            raise ModelError(f"node {self.node!r}: {self.family} parent {str(ref)!r} must be Real, got {space}")
        if dim is not None and space.dim != dim:
            raise ModelError(f"node {self.node!r}: {self.family} parent {str(ref)!r} has dim {space.dim}, "
                             f"expected {dim}")

    def _floats(self, dtype, device, names):
        return {n: getattr(self, n).to(dtype=dtype, device=device) for n in names}


class Gaussian(RealCPD):
    """``N(parent, scale^2)`` (or ``N(parent, cov)``): mean is the single real parent (same dim).

    Noise: ``scale`` a scalar or ``(D,)`` (0: deterministic), or ``cov`` / ``scale_tril`` ``(D, D)``.
    """

    family = "Gaussian"

    def __init__(self, scale=None, given=(), *, cov=None, scale_tril=None):
        super().__init__(given)
        self.scale, self.cov, self.scale_tril = scale, cov, scale_tril

    def bind(self, node, space, init=None):
        super().bind(node, space, init)
        if len(self.parents) != 1:
            raise ModelError(f"node {node!r}: Gaussian needs exactly one real parent (its mean), got "
                             f"{[str(p) for p in self.parents]}; use LinearGaussian for several")
        noise = self._bind_noise(self.scale, self.cov, self.scale_tril)
        self.scale, self.noise_factor = noise.scale, noise.factor
        if self.noise_factor is not None and self.noise_factor.dim() != 2:
            raise ModelError(f"node {node!r}: Gaussian covariance has shape {tuple(self.noise_factor.shape)}; "
                             f"expected ({space.dim}, {space.dim})")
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
        return LinearForm({0: eye}, zeros, self.scale.expand(self.space.dim), self.noise_factor)

    def cast(self, dtype, device=None):
        return _copy_with(self, **self._floats(dtype, device, ["scale"]), **self._cast_noise(dtype, device))

    def to_spec(self):
        return {**super().to_spec(), **self._noise_to_spec()}


class LinearGaussian(RealCPD):
    """``N(sum_p W_p parent_p + bias, noise)``.

    ``weights``: one entry per *real* parent in ``given`` order, each a scalar, a
    ``(D,)`` diagonal, a ``(D, D_p)`` matrix or, indexed by the discrete parents
    (in ``given`` order), ``(*discrete_cards, D, D_p)`` -- a switching / mode-indexed
    linear model. ``bias`` is ``(D,)`` or ``(*discrete_cards, D)``. Noise:
    ``scale`` a scalar, ``(D,)``, ``(*discrete_cards,)`` or ``(*discrete_cards, D)``
    (0: deterministic), or ``cov`` / ``scale_tril`` ``(D, D)`` or
    ``(*discrete_cards, D, D)``. A real parent may be an input node
    (``x_t = A x_{t-1} + B u_t + noise`` with ``u`` given).
    """

    family = "LinearGaussian"

    def __init__(self, weights=(), bias=0.0, scale=None, given=(), *, cov=None, scale_tril=None):
        super().__init__(given)
        self.weights, self.bias, self.scale = weights, bias, scale
        self.cov, self.scale_tril = cov, scale_tril

    def bind(self, node, space, init=None):
        super().bind(node, space, init)
        if isinstance(self.weights, torch.Tensor) or not isinstance(self.weights, (list, tuple)):
            raise ModelError(f"node {node!r}: LinearGaussian weights must be a list with one entry per real "
                             f"parent (e.g. [A] for given=['x[t-1]']), got {type(self.weights).__name__}")
        self.weights = [_tensor(w, "LinearGaussian weight", node) for w in self.weights]
        self.bias = _tensor(self.bias, "LinearGaussian bias", node)
        noise = self._bind_noise(self.scale, self.cov, self.scale_tril, default_scale=1.0)
        self.scale, self.noise_factor = noise.scale, noise.factor
        if not bool(torch.isfinite(self.bias).all()) or not all(bool(torch.isfinite(w).all()) for w in self.weights):
            raise ModelError(f"node {node!r}: LinearGaussian weights and bias must be finite")
        return self

    def check_parents(self, parent_spaces):
        real = [(r, s) for r, s in zip(self.parents, parent_spaces) if isinstance(s, Real)]
        discrete_refs = [str(r) for r, s in zip(self.parents, parent_spaces) if isinstance(s, Discrete)]
        cards = tuple(s.card for s in parent_spaces if isinstance(s, Discrete))
        node, dim = self.node, self.space.dim
        if len(real) != len(self.weights):
            raise ModelError(f"node {node!r}: LinearGaussian has {len(self.weights)} weights but "
                             f"{len(real)} real parents {[str(r) for r, _ in real]}; give one weight per real parent")
        self.weights = [self._weight_matrix(ref, space, w, cards, discrete_refs) for (ref, space), w in
                        zip(real, self.weights)]
        self._weight_indexed = [w.dim() > 2 for w in self.weights]
        if tuple(self.bias.shape) not in ((), (dim,), (*cards, dim)):
            raise ModelError(f"node {node!r}: LinearGaussian bias has shape {tuple(self.bias.shape)}, expected "
                             f"({dim},) or {(*cards, dim)} (indexed by discrete parents {discrete_refs})")
        self._real_index = [i for i, s in enumerate(parent_spaces) if isinstance(s, Real)]
        self._discrete_index = [i for i, s in enumerate(parent_spaces) if isinstance(s, Discrete)]
        # Normalise to (*cards, D) so indexing by the discrete parents is uniform.
        self._spec_bias = self.bias
        self.bias = self.bias.expand(*cards, dim).clone() if self.bias.dim() <= 1 else self.bias
        self._normalise_noise(cards, discrete_refs)

    def _weight_matrix(self, ref, space, w, cards, discrete_refs):
        """One real parent's weight as ``(D, D_p)`` or, indexed by the discrete parents, ``(*cards, D, D_p)``."""
        node, dim = self.node, self.space.dim
        if w.dim() == 0:
            if space.dim != dim:
                raise ModelError(f"node {node!r}: scalar weight for parent {str(ref)!r} needs dim {dim}, "
                                 f"parent has {space.dim}; give a ({dim}, {space.dim}) matrix")
            return w * torch.eye(dim, dtype=w.dtype)
        if w.dim() == 1:
            if w.shape[0] != dim or space.dim != dim:
                raise ModelError(f"node {node!r}: diagonal weight for parent {str(ref)!r} has shape "
                                 f"{tuple(w.shape)}; expected ({dim},) with a parent of dim {dim}")
            return torch.diag(w)
        if tuple(w.shape) in ((dim, space.dim), (*cards, dim, space.dim)):
            return w
        indexed = (f" or {(*cards, dim, space.dim)}: one matrix per value of the discrete parents "
                   f"{discrete_refs} (cards {cards})" if cards else
                   "; a weight indexed by a mode needs that mode among the parents (given=[..., 'm'])")
        why = ""
        if w.dim() >= 3 and tuple(w.shape[:-2]) != cards:
            why = (f"; its leading dims {tuple(w.shape[:-2])} do not match the discrete parents' cards {cards}"
                   if cards else "")
        elif w.dim() >= 2 and tuple(w.shape[-2:]) != (dim, space.dim):
            why = (f"; its last two dims must be (child dim {dim}, parent dim {space.dim}), "
                   f"got {tuple(w.shape[-2:])}")
        raise ModelError(f"node {node!r}: weight for parent {str(ref)!r} has shape {tuple(w.shape)}, expected "
                         f"({dim}, {space.dim}){indexed}{why}")

    def _normalise_noise(self, cards, discrete_refs):
        node, dim = self.node, self.space.dim
        if self.noise_factor is not None:
            lead = tuple(self.noise_factor.shape[:-2])
            if lead not in ((), cards):
                raise ModelError(f"node {node!r}: LinearGaussian covariance has shape "
                                 f"{tuple(self.noise_factor.shape)}, expected ({dim}, {dim}) or {(*cards, dim, dim)} "
                                 f"(indexed by discrete parents {discrete_refs})")
            self.noise_factor = self.noise_factor.expand(*cards, dim, dim).clone() if cards and not lead else \
                self.noise_factor
        scale = self.scale
        if tuple(scale.shape) not in ((), (dim,), cards, (*cards, dim)):
            raise ModelError(f"node {node!r}: LinearGaussian scale has shape {tuple(scale.shape)}, expected "
                             f"(), ({dim},), {cards} or {(*cards, dim)}")
        if cards and tuple(scale.shape) == cards:
            scale = scale.unsqueeze(-1)
        self.scale = scale.expand(*cards, dim).clone()

    @property
    def real_index(self) -> list[int]:
        """Positions in ``given`` of the real parents (one weight matrix each, in order)."""
        return self._real_index

    @property
    def weight_indexed(self) -> list[bool]:
        """Per real parent: whether its weight matrix is indexed by the discrete parents."""
        return self._weight_indexed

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
        weights = {i: self._indexed(w, parents) if indexed else w
                   for i, w, indexed in zip(self._real_index, self.weights, self._weight_indexed)}
        return LinearForm(weights, bias, scale, self.factor_at(parents))

    def factor_at(self, parents):
        return None if self.noise_factor is None else self._indexed(self.noise_factor, parents)

    def mean_scale(self, parents):
        form = self.linear_form(parents)
        mean = form.bias
        for i, w in form.weights.items():
            mean = mean + (w @ parents[i].unsqueeze(-1)).squeeze(-1)
        return mean, form.scale

    def cast(self, dtype, device=None):
        return _copy_with(self, weights=[w.to(dtype=dtype, device=device) for w in self.weights],
                          **self._floats(dtype, device, ["bias", "scale"]), **self._cast_noise(dtype, device))

    def to_spec(self):
        bias = getattr(self, "_spec_bias", self.bias)
        return {**super().to_spec(), "weights": [w.tolist() for w in self.weights], "bias": bias.tolist(),
                **self._noise_to_spec()}


class Attractor(RealCPD):
    """Inverse model of a potential field: ``u ~ N(gain_i (targets[i] - x), scale_i^2)``.

    ``given=[x[t-1], i]``; ``targets`` ``(K, D)``; ``gain`` scalar or ``(K,)``;
    noise ``scale`` scalar, ``(K,)`` or ``(K, D)`` (the paper's sigma_i, eq. of §3;
    0: deterministic), or ``cov`` / ``scale_tril`` ``(D, D)`` or ``(K, D, D)``.
    """

    family = "Attractor"

    def __init__(self, targets, gain=1.0, scale=None, given=(), *, cov=None, scale_tril=None):
        super().__init__(given)
        self.targets, self.gain, self.scale = targets, gain, scale
        self.cov, self.scale_tril = cov, scale_tril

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
        noise = self._bind_noise(self.scale, self.cov, self.scale_tril, default_scale=1.0)
        self.scale, self.noise_factor = noise.scale, noise.factor
        if not bool(torch.isfinite(self.gain).all()):
            raise ModelError(f"node {node!r}: Attractor gain must be finite")
        if tuple(self.gain.shape) not in ((), (k,)):
            raise ModelError(f"node {node!r}: Attractor gain has shape {tuple(self.gain.shape)}, "
                             f"expected () or ({k},)")
        if self.noise_factor is not None and tuple(self.noise_factor.shape[:-2]) not in ((), (k,)):
            raise ModelError(f"node {node!r}: Attractor covariance has shape {tuple(self.noise_factor.shape)}, "
                             f"expected ({space.dim}, {space.dim}) or ({k}, {space.dim}, {space.dim})")
        if tuple(self.scale.shape) not in ((), (k,), (k, space.dim)) and self.noise_factor is None:
            raise ModelError(f"node {node!r}: Attractor scale has shape {tuple(self.scale.shape)}, "
                             f"expected (), ({k},) or ({k}, {space.dim})")
        if self.noise_factor is not None and self.scale.dim() == 1:
            self.scale = self.scale.expand(k, space.dim).clone()   # sqrt(diag cov) per target: (K, D)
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

    def factor_at(self, parents):
        factor = self.noise_factor
        if factor is None or factor.dim() == 2:
            return factor
        return take_rows(factor, parents[1].long())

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
                          scale.expand(dim), self.factor_at(parents))

    def cast(self, dtype, device=None):
        return _copy_with(self, **self._floats(dtype, device, ["targets", "gain", "scale"]),
                          **self._cast_noise(dtype, device))

    def to_spec(self):
        return {**super().to_spec(), "targets": self.targets.tolist(), "gain": self.gain.tolist(),
                **self._noise_to_spec()}


class Kinematic(RealCPD):
    """Forward model: ``x_t ~ N(x_{t-1} + dt * u_t, noise)``; ``given=[x[t-1], u]``.

    Noise: ``scale`` scalar or ``(D,)`` (0: deterministic), or ``cov`` / ``scale_tril`` ``(D, D)``.
    """

    family = "Kinematic"

    def __init__(self, dt, scale=None, given=(), *, cov=None, scale_tril=None):
        super().__init__(given)
        self.dt, self.scale, self.cov, self.scale_tril = dt, scale, cov, scale_tril

    def bind(self, node, space, init=None):
        super().bind(node, space, init)
        if len(self.parents) != 2:
            raise ModelError(f"node {node!r}: Kinematic needs given=[state, control] (e.g. ['x[t-1]', 'u']), "
                             f"got {[str(p) for p in self.parents]}")
        self.dt = float(self.dt)
        if not math.isfinite(self.dt) or self.dt <= 0:
            raise ModelError(f"node {node!r}: Kinematic dt must be a positive number of seconds, got {self.dt!r}")
        noise = self._bind_noise(self.scale, self.cov, self.scale_tril)
        self.scale, self.noise_factor = noise.scale, noise.factor
        if self.noise_factor is not None and self.noise_factor.dim() != 2:
            raise ModelError(f"node {node!r}: Kinematic covariance has shape {tuple(self.noise_factor.shape)}, "
                             f"expected ({space.dim}, {space.dim})")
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
        return LinearForm({0: eye, 1: self.dt * eye}, zeros, self.scale.expand(dim), self.noise_factor)

    def cast(self, dtype, device=None):
        return _copy_with(self, **self._floats(dtype, device, ["scale"]), **self._cast_noise(dtype, device))

    def to_spec(self):
        return {**super().to_spec(), "dt": self.dt, **self._noise_to_spec()}


def static_real(node: str, space: Real) -> LinearGaussian:
    """``x_t = x_{t-1}`` for a real node as a bound, noiseless ``LinearGaussian`` (exact engines' ``Persist``)."""
    dim = space.dim
    cpd = LinearGaussian([torch.eye(dim, dtype=torch.float64)], torch.zeros(dim, dtype=torch.float64), 0.0,
                         given=[f"{node}[t-1]"])
    cpd.bind(node, space)
    cpd.check_parents([space])
    return cpd
