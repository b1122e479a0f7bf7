"""Exact filtering and smoothing for all-discrete DBNs by variable elimination.

The two-slice template arrives as plain tensors: one ``Factor`` per node and
slice kind (slice 0, slices ``t >= 1``), each a CPD table ``(*parent_cards,
card)`` over named variables ``(node, lag)``. Nothing here knows about graphs;
``motorsim_ppl.compiler.exact`` builds the factors from a declared ``DBN``.

The forward recursion carries the *interface* (Murphy 2002, §3.4): the joint
filtering distribution of the nodes of slice ``t`` that slice ``t + 1`` reads
as ``name[t-1]`` parents,

    alpha_t(I_t) ∝ sum_{I_{t-1}, rest of slice t}  alpha_{t-1}(I_{t-1}) prod_n p(n_t | pa(n_t)) e_t(obs),

and ``log p(obs_t | obs_0:t-1)`` is the log of that sum's normaliser. The sum is
contracted factor by factor in a greedy min-size elimination order computed once
per slice kind, so the joint transition matrix over all hidden configurations is
never built when the structure factorises (e.g. intention -> action -> state
chains cost ``|I|^2 |A| + |A|^2 |I| |S| + |S|^2 |A|`` per slice, not ``(|I||A||S|)^2``).
A ``Persist`` node's factor is the identity: its variable in slice ``t`` is the
same index as in slice ``t - 1``, so static nodes cost nothing.

Evidence: an observed node that no other factor of its slice reads is *sliced*
(its table at the observed value, or summed out when the frame is missing,
``-1``); an observed node that other nodes read keeps its variable and gets an
evidence vector (one-hot, or ones when missing).

Shapes: ``B`` streams, ``T`` frames, ``K`` a node's cardinality. Observations
``(B, T)`` int64 with a ``(B, T)`` presence mask; marginals ``(B, T, K)``;
log-evidence increments ``(B, T)``. Everything is differentiable torch code:
``log_evidence`` has gradients with respect to the CPD tables.

>>> import torch
>>> from motorsim_ppl.inference.exact_discrete import DiscreteForward, Factor, TwoSlice
>>> prior, move = torch.tensor([0.5, 0.5]), torch.tensor([[0.9, 0.1], [0.2, 0.8]])
>>> emit = torch.tensor([[0.8, 0.2], [0.3, 0.7]])
>>> hmm = TwoSlice({"h": 2, "o": 2}, first=(Factor("h", (), prior), Factor("o", (("h", 0),), emit)),
...                step=(Factor("h", (("h", 1),), move), Factor("o", (("h", 0),), emit)), observed=("o",))
>>> result = DiscreteForward(hmm).run({"o": torch.tensor([0, 1, -1, 1])})
>>> [round(float(p), 4) for p in result.marginal("h")[1]]
[0.4105, 0.5895]
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from ..errors import InferenceError, ModelError
from .results import FilterResult, LazyTable
from .smoothing import fixed_lag_by_masking

BATCH = 0  # variable id of the stream axis in every contraction


@dataclass(frozen=True)
class Factor:
    """One node's CPD: ``table[(*parent values), child value]``; ``table=None`` is ``Persist`` (identity).

    ``parents`` are ``(name, lag)`` pairs: lag 0 is the same slice, lag 1 the previous one.
    """

    child: str
    parents: tuple[tuple[str, int], ...]
    table: torch.Tensor | None


@dataclass(frozen=True)
class TwoSlice:
    """A discrete two-slice template as tensors: ``first`` (slice 0) and ``step`` factors, topological."""

    cards: dict[str, int]
    first: tuple[Factor, ...]
    step: tuple[Factor, ...]
    observed: tuple[str, ...]


@dataclass
class _Slice:
    """One slice kind's contraction layout: variable ids, factors, interface and cached plans."""

    variables: dict            # (name, lag) -> variable id
    sizes: dict                # variable id -> cardinality
    factors: list              # (Factor, variable ids, sliced observed node or None)
    evidence: list             # (observed node, variable id) for observed nodes kept as variables
    interface_in: list         # variable ids of I_{t-1} (empty for slice 0)
    interface_out: list        # variable ids of I_t
    nodes: tuple               # node names of this slice
    plans: dict = field(default_factory=dict)


def interface_of(template: TwoSlice) -> tuple[str, ...]:
    """The nodes slice ``t + 1`` reads as ``name[t-1]``, in a fixed order."""
    names = []
    for factor in template.step:
        for name, lag in factor.parents:
            if lag and name not in names:
                names.append(name)
    return tuple(names)


def _layout(factors, cards, observed, interface, first: bool) -> _Slice:
    variables: dict = {}
    for name in interface if not first else ():
        variables[(name, 1)] = len(variables) + 1
    for factor in factors:
        if factor.table is None and not first:
            variables[(factor.child, 0)] = variables[(factor.child, 1)]   # Persist: same index
        else:
            variables[(factor.child, 0)] = len(set(variables.values())) + 1
    read = {p for f in factors for p in f.parents if p[1] == 0} | {(n, 0) for n in interface}
    entries, evidence = [], []
    for factor in factors:
        ids = [variables[p] for p in factor.parents] + [variables[(factor.child, 0)]]
        sliced = factor.child in observed and (factor.child, 0) not in read and factor.table is not None
        if factor.child in observed and not sliced:
            evidence.append((factor.child, variables[(factor.child, 0)]))
        entries.append((factor, ids, factor.child if sliced else None))
    sizes = {BATCH: 1, **{v: cards[key[0]] for key, v in variables.items()}}
    return _Slice(variables, sizes, entries, evidence,
                  [] if first else [variables[(n, 1)] for n in interface],
                  [variables[(n, 0)] for n in interface], tuple(f.child for f in factors))


def _elimination_cost(var, alive, scopes, sizes) -> tuple:
    union = {u for i in alive if var in scopes[i] for u in scopes[i]} - {var}
    return math.prod(sizes[u] for u in union), var


def plan_elimination(scopes: list, output: list, sizes: dict) -> list:
    """A greedy min-size elimination order: ``[(factor positions, result scope)]`` steps.

    Each step multiplies the factors holding the cheapest variable and sums it
    out; the last step multiplies what is left into ``output``.
    """
    scopes = [tuple(s) for s in scopes]
    alive = list(range(len(scopes)))
    steps = []
    pending = {v for s in scopes for v in s} - set(output)
    while pending:
        var = min(pending, key=lambda v: _elimination_cost(v, alive, scopes, sizes))
        members = [i for i in alive if var in scopes[i]]
        union = sorted({u for i in members for u in scopes[i]} - {var})
        steps.append((members, tuple(union)))
        scopes.append(tuple(union))
        alive = [i for i in alive if i not in members] + [len(scopes) - 1]
        pending.discard(var)
    steps.append((alive, tuple(output)))
    return steps


def contract(operands: list, scopes: list, steps: list) -> torch.Tensor:
    """Run a plan from ``plan_elimination`` with ``torch.einsum`` (sublist form)."""
    operands, scopes = list(operands), [tuple(s) for s in scopes]
    for members, result in steps:
        arguments = []
        for i in members:
            arguments += [operands[i], list(scopes[i])]
        operands.append(torch.einsum(*arguments, list(result)))
        scopes.append(result)
    return operands[-1]


class DiscreteForward:
    """Exact forward filtering (and forward-backward smoothing) for an all-discrete DBN.

    Parameters
    ----------
    template : the two-slice factors (``motorsim_ppl.compiler.exact`` builds them from a ``DBN``).
    check_observations : optional callable ``observations -> (values, present, B, squeeze, T)``
        (the compiled model's observation checker); without it, integer arrays
        ``(T,)`` or ``(B, T)`` with ``-1`` for missing frames are accepted as they are.
    on_collapse : ``"raise"`` an ``InferenceError`` naming the frame when the evidence has
        probability zero, or ``"continue"``: that frame then counts as missing for
        the stream and its log-evidence becomes ``-inf``.

    Shapes: observations ``(B, T)``; ``run`` returns a ``FilterResult`` with
    marginals ``(B, T, K)`` for every latent node (``NaN`` at frame 0 for nodes
    absent from slice 0) and ``log_evidence_increments`` ``(B, T)``; ``ess`` is
    ``NaN`` (no particles).
    """

    method = "discrete_forward"

    def __init__(self, template: TwoSlice, check_observations=None, on_collapse: str = "raise",
                 dtype=torch.float64):
        if on_collapse not in ("raise", "continue"):
            raise ModelError(f"on_collapse must be 'raise' or 'continue', got {on_collapse!r}")

        def cast(factors):
            return tuple(Factor(f.child, f.parents, None if f.table is None else f.table.to(dtype)) for f in factors)

        template = TwoSlice(dict(template.cards), cast(template.first), cast(template.step), tuple(template.observed))
        self.template, self.check_observations, self.on_collapse = template, check_observations, on_collapse
        self.dtype = dtype
        self.interface = interface_of(template)
        observed = set(template.observed)
        self.first = _layout(template.first, template.cards, observed, self.interface, first=True)
        self.step = _layout(template.step, template.cards, observed, self.interface, first=False)
        self.latent = tuple(n for n in self.step.nodes if n not in observed)

    # -- observations ----------------------------------------------------------------
    def _observations(self, observations: dict):
        if self.check_observations is not None:
            values, present, streams, squeeze, frames = self.check_observations(observations)
            return values, present, squeeze, frames
        values, present, squeeze = {}, {}, True
        for name in self.template.observed:
            tensor = torch.as_tensor(observations[name]).long()
            squeeze = squeeze and tensor.dim() == 1
            tensor = tensor.reshape(-1, tensor.shape[-1])
            values[name], present[name] = tensor.clamp_min(0), tensor >= 0
        return values, present, squeeze, next(iter(values.values())).shape[1]

    # -- one slice ---------------------------------------------------------------------
    def _operands(self, layout: _Slice, frame: dict, belief: torch.Tensor | None, streams: int):
        """Tensors and variable scopes of one slice's product (belief first when given)."""
        operands, scopes = [], []
        if belief is not None:
            operands.append(belief)
            scopes.append([BATCH] + layout.interface_in)
        for factor, ids, sliced in layout.factors:
            table = factor.table
            if table is None:
                card = self.template.cards[factor.child]
                operands.append(torch.ones(card, dtype=self.dtype))   # identity folded into the alias
                scopes.append([ids[-1]])
                continue
            if sliced is not None:
                value, present = frame[sliced]
                # The table at the observed value, or the child summed out (missing frame).
                picked = table.movedim(-1, 0)[value]
                total = table.sum(-1).expand_as(picked)
                mask = present.reshape(-1, *([1] * (picked.dim() - 1)))
                operands.append(torch.where(mask, picked, total))
                scopes.append([BATCH] + ids[:-1])
            else:
                operands.append(table)
                scopes.append(ids)
        for name, var in layout.evidence:
            value, present = frame[name]
            card = self.template.cards[name]
            one_hot = torch.nn.functional.one_hot(value, card).to(self.dtype)
            operands.append(torch.where(present.unsqueeze(-1), one_hot, torch.ones_like(one_hot)))
            scopes.append([BATCH, var])
        # The stream axis must exist even when nothing observed carries it.
        operands.append(torch.ones(streams, dtype=self.dtype))
        scopes.append([BATCH])
        return operands, scopes

    def _contract(self, layout: _Slice, operands, scopes, output: list, key) -> torch.Tensor:
        if key not in layout.plans:
            layout.plans[key] = plan_elimination(scopes, output, layout.sizes)
        return contract(operands, scopes, layout.plans[key])

    def _filter_slice(self, layout: _Slice, frame: dict, belief, streams: int):
        """``(alpha_t (B, *I_t), log normaliser (B,), {latent: marginal (B, K)})`` of one slice."""
        operands, scopes = self._operands(layout, frame, belief, streams)
        output = [BATCH] + layout.interface_out
        joint = self._contract(layout, operands, scopes, output, ("interface", belief is None))
        normaliser = joint.reshape(streams, -1).sum(-1)
        alpha = joint / normaliser.reshape(-1, *([1] * len(layout.interface_out)))
        marginals = {}
        for name in self.latent:
            if name not in layout.nodes:
                continue
            var = layout.variables[(name, 0)]
            if var in layout.interface_out:
                axis = 1 + layout.interface_out.index(var)
                others = [d for d in range(1, alpha.dim()) if d != axis]
                marginals[name] = alpha.sum(others) if others else alpha
            else:
                weight = self._contract(layout, operands, scopes, [BATCH, var], ("node", name))
                marginals[name] = weight / normaliser.unsqueeze(-1)
        return alpha, normaliser, marginals

    def _collapsed(self, layout, frame, belief, streams, t, normaliser, outcome):
        """Handle streams whose evidence has probability zero at frame ``t``."""
        dead = ~(normaliser > 0)
        if not bool(dead.any()):
            return outcome, torch.log(normaliser)
        if self.on_collapse == "raise":
            raise InferenceError(
                f"frame {t}: the observations of stream {int(dead.nonzero()[0])} have probability zero under the "
                f"model; check the observation at frame {t} or use on_collapse='continue' for -inf log-evidence")
        blank = {n: (v, p & ~dead) for n, (v, p) in frame.items()}
        rescued = self._filter_slice(layout, blank, belief, streams)
        shape = [-1] + [1] * (outcome[0].dim() - 1)
        alpha = torch.where(dead.reshape(shape), rescued[0], outcome[0])
        marginals = {n: torch.where(dead.unsqueeze(-1), rescued[2][n], m) for n, m in outcome[2].items()}
        log_increment = torch.where(dead, torch.full_like(normaliser, -math.inf), torch.log(normaliser))
        return (alpha, rescued[1], marginals), log_increment

    # -- whole sequences ----------------------------------------------------------------
    def forward(self, values: dict, present: dict, frames: int):
        """The forward pass: per-frame ``alpha`` (interface), marginals and log increments."""
        streams = next(iter(values.values())).shape[0] if values else 1
        belief, alphas, marginals, log_increments = None, [], [], []
        for t in range(frames):
            layout = self.first if t == 0 else self.step
            frame = {n: (values[n][:, t], present[n][:, t]) for n in values}
            outcome = self._filter_slice(layout, frame, belief, streams)
            outcome, log_increment = self._collapsed(layout, frame, belief, streams, t, outcome[1], outcome)
            belief = outcome[0]
            alphas.append(belief)
            marginals.append(outcome[2])
            log_increments.append(log_increment)
        return alphas, marginals, torch.stack(log_increments, 1)

    def run(self, observations: dict, progress: bool = False) -> FilterResult:
        """Filtering marginals ``p(n_t | obs_0:t)`` and the exact log-evidence.

        ``res.log_evidence_by(name)`` (a static latent) is computed when first read: one
        forward pass per value with ``name`` clamped (``ClampedEvidence``).
        """
        values, present, squeeze, frames = self._observations(observations)
        _, marginals, log_increments = self.forward(values, present, frames)
        result = self._result(marginals, log_increments, squeeze)
        result.log_evidence_by_value = ClampedEvidence(self, values, present, frames)
        return result

    def static_latents(self) -> tuple[str, ...]:
        """Latent nodes of slice 0 that keep their value (``Persist``: no step table)."""
        first = {f.child for f in self.template.first}
        return tuple(f.child for f in self.template.step
                     if f.table is None and f.child in first and f.child in self.latent)

    def clamped(self, name: str, value: int) -> DiscreteForward:
        """The same filter with static latent ``name`` held at ``value``: its slice-0 table masked to that value.

        Its log-evidence is then ``log p(obs, name = value)``; it never raises on impossible evidence.
        """
        def mask(factor):
            if factor.child != name:
                return factor
            keep = torch.zeros(self.template.cards[name], dtype=self.dtype)
            keep[value] = 1.0
            return Factor(factor.child, factor.parents, factor.table * keep)

        template = TwoSlice(dict(self.template.cards), tuple(mask(f) for f in self.template.first),
                            self.template.step, tuple(self.template.observed))
        return DiscreteForward(template, self.check_observations, on_collapse="continue", dtype=self.dtype)

    def smooth(self, observations: dict, lag: int | None = None) -> FilterResult:
        """Smoothing marginals ``p(n_t | obs_0:T-1)`` by forward-backward; same log-evidence as ``run``.

        ``lag=L``: fixed-lag smoothing ``p(n_t | obs_0:t+L)``, exact (``smoothing.fixed_lag_by_masking``).
        """
        if lag is not None:
            values, present, squeeze, frames = self._observations(observations)
            streams = next(iter(values.values())).shape[0]
            inputs = {n for n in values if n not in self.template.observed}
            return fixed_lag_by_masking(self.smooth, observations, (values, present, streams, squeeze, frames),
                                        inputs, lag, self.method)
        values, present, squeeze, frames = self._observations(observations)
        alphas, _, log_increments = self.forward(values, present, frames)
        streams = log_increments.shape[0]
        frame_at = [{n: (values[n][:, t], present[n][:, t]) for n in values} for t in range(frames)]
        beta = torch.ones(streams, *[self.template.cards[n] for n in self.interface], dtype=self.dtype)
        smoothed = [None] * frames
        for t in range(frames - 1, -1, -1):
            layout = self.first if t == 0 else self.step
            belief = None if t == 0 else alphas[t - 1]
            operands, scopes = self._operands(layout, frame_at[t], belief, streams)
            operands, scopes = operands + [beta], scopes + [[BATCH] + layout.interface_out]
            smoothed[t] = {}
            for name in self.latent:
                if name in layout.nodes:
                    var = layout.variables[(name, 0)]
                    weight = self._contract(layout, operands, scopes, [BATCH, var], ("smooth", name, t == 0))
                    smoothed[t][name] = weight / weight.sum(-1, keepdim=True)
            if t > 0:
                # Backward message p(obs_t:T-1 | I_{t-1}), rescaled each frame against underflow.
                ones = torch.ones_like(alphas[t - 1])
                operands[0] = ones
                beta = self._contract(layout, operands, scopes, [BATCH] + layout.interface_in, ("beta",))
                beta = beta / beta.reshape(streams, -1).amax(-1).clamp_min(1e-300).reshape(
                    -1, *([1] * (beta.dim() - 1)))
        return self._result(smoothed, log_increments, squeeze, method=f"{self.method}_smoothed")

    def _result(self, marginals: list, log_increments: torch.Tensor, squeeze: bool, method=None) -> FilterResult:
        streams, frames = log_increments.shape
        stacked, active = {}, {}
        for name in self.latent:
            card = self.template.cards[name]
            filler = torch.full((streams, card), math.nan, dtype=self.dtype)
            stacked[name] = torch.stack([m.get(name, filler) for m in marginals], 1)
            active[name] = (stacked[name] > 0).sum(-1)
        nan = torch.full((streams, frames), math.nan, dtype=torch.float64)
        return FilterResult(marginals=stacked, means={}, covs={}, active=active,
                            log_evidence_increments=log_increments, ess_trace=nan,
                            resampled_trace=torch.zeros(streams, frames, dtype=torch.bool), squeeze=squeeze,
                            method=method or self.method)


class ClampedEvidence(LazyTable):
    """``{name: (B, T, card)}`` cumulative ``log p(obs_0:t | name_t = v)`` of discrete latents, computed when read.

    Static latents, per value ``v``: the forward pass with ``name`` clamped gives ``log p(obs_0:t, name = v)``,
    and the same with every observation missing at frame 0 gives the prior ``log p(name = v)`` (the
    other latents marginalised under their prior); a value the prior rules out reads ``-inf``.
    Latents that change over time, by Bayes' rule on the frame's own value:
    ``log p(obs_0:t | name_t = v) = log p(name_t = v | obs_0:t) + log p(obs_0:t) - log p(name_t = v)``, the
    prior marginal from a forward pass with every observation missing (inputs kept).
    """

    def __init__(self, engine: DiscreteForward, values: dict, present: dict, frames: int):
        super().__init__()
        self.engine, self.values, self.present, self.frames = engine, values, present, frames
        self.static = engine.static_latents()
        self.names = tuple(n for n in engine.latent if n in engine.template.cards)

    def _compute(self, name):
        return self._by_clamping(name) if name in self.static else self._by_bayes_rule(name)

    def _by_bayes_rule(self, name):
        observed = set(self.engine.template.observed)
        blank = {n: (torch.zeros_like(p) if n in observed else p) for n, p in self.present.items()}
        _, prior, _ = self.engine.forward(self.values, blank, self.frames)
        _, posterior, increments = self.engine.forward(self.values, self.present, self.frames)
        prior = torch.stack([m[name] for m in prior], 1).double()              # (B, T, K)
        posterior = torch.stack([m[name] for m in posterior], 1).double()
        joint = torch.log(posterior) + torch.cumsum(increments.double(), -1).unsqueeze(-1)
        # A value the prior rules out has no conditional evidence: -inf, as for static latents.
        return torch.where(prior > 0, joint - torch.log(prior.clamp_min(1e-300)), torch.full_like(joint, -math.inf))

    def _by_clamping(self, name):
        observed = set(self.engine.template.observed)
        first = {n: v[:, :1] for n, v in self.values.items()}
        blank = {n: (torch.zeros_like(p[:, :1]) if n in observed else p[:, :1]) for n, p in self.present.items()}
        columns = []
        for value in range(self.engine.template.cards[name]):
            clamped = self.engine.clamped(name, value)
            joint = torch.cumsum(clamped.forward(self.values, self.present, self.frames)[2], -1)   # (B, T)
            prior = clamped.forward(first, blank, 1)[2][:, :1]                                     # (B, 1)
            impossible = torch.isinf(prior) & (prior < 0)
            safe = torch.where(impossible, torch.zeros_like(prior), prior)
            columns.append(torch.where(impossible, torch.full_like(joint, -math.inf), joint - safe))
        return torch.stack(columns, -1)


__all__ = ["ClampedEvidence", "DiscreteForward", "Factor", "TwoSlice", "contract", "interface_of",
           "plan_elimination"]
