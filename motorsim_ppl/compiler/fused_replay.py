"""The bootstrap kernels' slices written out again in torch, from the CPDs, for the replay of a differentiated run.

``msp.fit(engine="smc")`` differentiates ``log Z_hat`` with the random numbers and the resampling indices held
fixed (``learning/fit.py``). The per-node engine gets that gradient by autograd through its own run: each real
latent is drawn as ``x = mean(parents) + scale * eps`` (or ``+ N eps``, full noise: ``graph/noise.sample_noise``),
a pathwise (reparameterised) draw; a discrete draw is an integer, with no gradient; an observed node adds
``log p(z | parents)``; resampling gathers the values by its ancestors and resets the weights to ``1 / P``
(no score terms). The planned kernels run detached, on float constants, so ``inference/fused_gradient.py``
records what a run drew (each real latent's normals ``eps``, each discrete latent's values) and which ancestors
it took, and replays the evidence with the functions planned here: the same formulas on the CPDs' attached
tensors (``mean_scale``, ``factor_at``, ``log_prob``), frame by frame for all particles at once; a real node
without a planned form (``Fn``, a user's family), which the kernels draw with its own ``sample``, has that called
again with the run's generator seed (``called_again``). The replayed
particles are the run's to round-off (the tests hold its evidence to the run's), so the replay is the
per-node engine's autograd graph in law.

Shapes: ``B`` streams, ``P`` particles; values ``(B, P, *E)`` (the per-node engine's layout), log-weights
``(B, P)`` float64; recorded normals ``(D, B, P)`` (the kernels' component-major rows).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ..errors import ModelError
from ..graph import cpd as cpds
from ..graph.cpd_base import copy_with
from ..graph.cpd_real import RealCPD
from ..graph.dbn import DBN
from ..graph.spaces import Discrete
from .fused_callable import SEED_SCALE
from .observations import frame_present, masked_log_prob, seen_log_prob


def needs_gradients(node) -> bool:
    """Whether a tensor of the node's CPDs (a learnable ``Param`` being fitted) requires gradients."""
    for cpd in (node.init, node.cpd):
        for value in vars(cpd).values() if cpd is not None else ():
            if isinstance(value, dict):   # an Fn's named parameters
                value = [getattr(v, "value", v) for v in value.values()]
            values = value if isinstance(value, (list, tuple)) else (value,)
            if any(isinstance(v, torch.Tensor) and v.requires_grad for v in values):
                return True
    return False


def detached(cpd):
    """``cpd`` itself, or a copy whose tensors are detached where some require gradients: the kernels are planned
    on float constants (``fused_plan``), and the replay reads the attached CPD."""
    def plain(value):
        if isinstance(value, torch.Tensor):
            return value.detach()
        if isinstance(value, (list, tuple)) and any(isinstance(v, torch.Tensor) for v in value):
            return type(value)(plain(v) for v in value)
        return value

    attached = {k: plain(v) for k, v in vars(cpd).items() if plain(v) is not v}
    return copy_with(cpd, **attached) if attached else cpd


def reparameterised(cpd, parents, noise: torch.Tensor, shape: tuple) -> torch.Tensor:
    """``graph/noise.sample_noise``'s draw ``mean + scale eps`` (``+ N eps``, full noise) with the run's normals
    ``noise`` ``(D, B, P)``: ``(B, P, D)``, attached to the CPD's tensors and the parents' values."""
    mean, scale = cpd.mean_scale(parents)
    mean = mean.expand(*shape, mean.shape[-1])
    eps = noise.permute(1, 2, 0).to(mean.dtype)
    factor = cpd.factor_at(parents)
    return mean + scale * eps if factor is None else mean + (factor.to(mean.dtype) @ eps.unsqueeze(-1)).squeeze(-1)


def called_again(name: str, cpd, parents, seed: float, run: torch.Tensor, shape: tuple, t: int,
                 compared: torch.Tensor | None = None) -> torch.Tensor:
    """The draw of a CPD without a planned form (``Fn``, a user's family) written again: ``cpd.sample`` on the
    replayed (attached) parents with a generator seeded as ``fused_callable.callable_kernels`` seeded the run's
    (``seed``: the first uniform of the node's row). That is the per-node engine's autograd graph of the draw,
    whatever it is: none for an ``Fn`` (a torch distribution's ``sample`` is detached), the pathwise one for a
    family whose ``sample`` is attached. ``run`` ``(D, B, P)``: the run's values, which the draw must give again
    to round-off (where ``compared`` ``(B, P, D)``, if given: an observed node's missing coordinates); ``(B, P, D)``."""
    generator = torch.Generator(device=run.device)
    generator.manual_seed(int(seed * SEED_SCALE))
    value = cpd.sample(parents, generator, shape)
    expected = run.permute(1, 2, 0).to(value.dtype)
    tolerance = 1e-9 if run.dtype == torch.float64 else 1e-4   # a float32 run's values round at ~1e-7
    gap = (value.detach() - expected).abs() - tolerance * (1.0 + expected.abs())
    if compared is not None:
        gap = torch.where(compared, gap, torch.zeros((), dtype=gap.dtype))
    if not bool((gap <= 0).all()):
        raise ModelError(f"node {name!r} ({cpd.family}) at frame {t}: its sample, called again on the replayed "
                         f"parents with the run's generator seed, is {float((gap + tolerance).max()):.3g} off the "
                         f"run's values, so the replay cannot differentiate the run (does the CPD draw from another "
                         f"generator than the one it is handed?); msp.compile_reference differentiates it")
    return value


@dataclass(frozen=True)
class ReplayNode:
    """One node of a replayed slice: ``kind`` ``"input" | "observed" | "drawn" | "persist" | "real" | "callable" |
    "constant"`` (``"drawn"``: a discrete latent, its recorded values; ``"real"``: ``mean + scale eps`` from recorded
    normals; ``"callable"``: a real latent without a planned form, ``called_again``)."""

    name: str
    kind: str
    cpd: object
    discrete: bool
    fed_back: bool = False   # an observed node another node reads: its value, or a draw where missing
    called: bool = False     # a real node without a planned form: its draw is its CPD's ``sample`` called again


class BootstrapReplay:
    """The bootstrap filter's slices as differentiable torch functions (``frame``), planned once per compile.

    ``frame(t, previous, drawn, noise, observation, shape)`` returns ``(values, log_increment)``: ``previous``
    the last frame's values (``{}`` at frame 0), ``drawn`` ``{name: (B, P)}`` the run's discrete values,
    ``noise`` ``{name: (D, B, P)}`` the run's normals, ``observation`` ``{name: (value (B, *E), present)}``.
    """

    def __init__(self, net: DBN, dtype: torch.dtype, constants: tuple, discrete_only: bool = False,
                 fed_back=frozenset(), built_in: tuple = ()):
        structure = net.validate()
        self.dtype = dtype
        self.slices = (self._plan(net, structure.slice0, True, constants, discrete_only, fed_back, built_in),
                       self._plan(net, structure.step_order, False, constants, discrete_only, fed_back, built_in))

    @staticmethod
    def _plan(net: DBN, order, first: bool, constants: tuple, discrete_only: bool,
              fed_back=frozenset(), built_in: tuple = ()) -> tuple[ReplayNode, ...]:
        """``discrete_only``: the discrete nodes and the real inputs alone (a Gaussian block replays the real nodes:
        ``fused_gradient``), for the densities of observed discrete nodes outside it; ``frame``'s ``previous`` then
        also holds the real nodes' ``[t-1]`` values (the planning refuses a discrete node reading a real latent at
        ``[t]`` for the optimal proposal and any real parent for Rao-Blackwellisation, on both engines).
        ``built_in``: the CPD families the kernels plan (``fused_plan.SUPPORTED``); a real node of another family
        is drawn by its own ``sample`` (``fused_callable.py``), and so replayed (``called_again``)."""
        nodes = []
        for name in order:
            node = net.nodes[name]
            cpd = node.slice0_cpd() if first else node.step_cpd()
            discrete = isinstance(node.space, Discrete)
            if discrete_only and not discrete and not node.input:
                continue
            if node.input:
                kind = "input"
            elif node.observed:
                kind = "observed"
            elif name in constants:
                kind = "constant"
            elif isinstance(cpd, cpds.Persist) and not discrete:
                kind = "persist"
            elif discrete:
                kind = "drawn"
            elif isinstance(cpd, built_in) and isinstance(cpd, RealCPD):
                kind = "real"
            else:
                kind = "callable"
            called = not (discrete or node.input or isinstance(cpd, built_in))   # (its draws: ``called_again``)
            nodes.append(ReplayNode(name, kind, cpd, discrete, name in fed_back, called))
        return tuple(nodes)

    def frame(self, t: int, previous: dict, drawn: dict, noise: dict, observation: dict, shape: tuple,
              proposed: dict | None = None, called: dict | None = None):
        """``proposed``: a user proposal's ``{name: (value, log_q)}`` this frame (``proposals.py``): those nodes
        take its values and weigh ``log p(value | parents) - log q``, as the per-node engine does."""
        values, log_increment = {}, torch.zeros(shape, dtype=torch.float64)
        for node in self.slices[0 if t == 0 else 1]:
            cpd = node.cpd
            entry = None if proposed is None else proposed.get(node.name)
            parents = [] if node.kind in ("input", "constant") or (node.kind == "drawn" and entry is None) else [
                values.get(ref.name) if ref.lag == 0 else previous.get(ref.name) for ref in cpd.parents]
            if entry is not None:
                value, log_q = entry
                value = value.to(self.dtype) if value.is_floating_point() else value
                log_p = cpd.log_prob(value, parents).double().expand(shape)
                values[node.name], log_increment = value, log_increment + log_p - log_q.double().expand(shape)
            elif node.kind == "input":
                value = observation[node.name][0]
                values[node.name] = value.unsqueeze(1).expand(*shape, *value.shape[1:])
            elif node.kind == "constant":
                values[node.name] = torch.zeros(shape, dtype=torch.long)
            elif node.kind == "drawn":
                values[node.name] = drawn[node.name]
            elif node.kind == "persist":
                values[node.name] = parents[0]
            elif node.kind == "real":
                values[node.name] = reparameterised(cpd, parents, noise[node.name], shape).to(self.dtype)
            elif node.kind == "callable":
                seed, run = called[node.name]
                values[node.name] = called_again(node.name, cpd, parents, seed, run, shape, t).to(self.dtype)
            else:
                values[node.name], increment = self._observed(node, parents, observation[node.name], shape)
                log_increment = log_increment + increment
                if node.fed_back:   # its value where observed, the kernel's draw where missing
                    values[node.name] = self._fed_back(node, parents, values[node.name], observation[node.name][1],
                                                       drawn, noise, shape, called, t)
        return values, log_increment

    def _fed_back(self, node: ReplayNode, parents, value, present, drawn: dict, noise: dict, shape, called=None,
                  t: int = 0):
        """``programs.SlicePrograms._observed``'s value of an observed node others read: the observation where
        present, the node's draw from its CPD (the run's discrete value, ``mean + scale eps``, or its own ``sample``
        called again) where missing."""
        if bool(present.all()):
            return value.to(self.dtype) if value.is_floating_point() else value
        if node.discrete:
            return torch.where(present.unsqueeze(1), value, drawn[node.name])
        if node.called:
            seed, run = called[node.name]
            sampled = called_again(node.name, node.cpd, parents, seed, run, shape, t,
                                   compared=~present.unsqueeze(1).expand(*shape, *present.shape[1:]))
        else:
            sampled = reparameterised(node.cpd, parents, noise[node.name], shape)
        return torch.where(present.unsqueeze(1), value.to(sampled.dtype), sampled).to(self.dtype)

    @staticmethod
    def _observed(node: ReplayNode, parents, entry, shape):
        """``programs.SlicePrograms._observed``'s density: the present coordinates' ``log p(z | parents)``."""
        observation, present = entry
        value = observation.unsqueeze(1).expand(*shape, *observation.shape[1:])
        if bool(present.all()):
            return value, node.cpd.log_prob(value, parents).double().expand(shape)
        seen = frame_present(present, node.discrete)
        if node.discrete or bool((present == seen.unsqueeze(-1)).all()):
            return value, seen_log_prob(node.cpd, value, parents, seen, shape)   # (never at a missing value)
        else:
            increment = masked_log_prob(node.cpd.distribution(parents), value, present.unsqueeze(1),
                                        node.name).double()
        return value, torch.where(seen.unsqueeze(-1), increment.expand(shape), torch.zeros((), dtype=torch.float64))
