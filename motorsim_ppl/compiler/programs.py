"""Slice programs: a validated DBN turned into the tensor code of one SMC step.

``compile.py`` decides *what* to run (which nodes are sampled from their CPDs,
which real nodes are handled as one linear-Gaussian block, whether that block is
sampled from its locally optimal proposal or integrated out by
Rao-Blackwellisation); this module runs it for ``B`` streams x ``P`` particles
at once. The SMC engine (``inference/smc.py``) calls ``propagate`` and
``summarise`` and knows nothing else about the model.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from ..inference.gaussian import block_factor, block_mean, condition_factor, psd_factor, sample_gaussian, shared
from ..inference.proposals import ProposalTarget, checked_proposal
from ..inference.smc import Particles, Propagation
from ..shapes import broadcast_shapes
from .observations import ObservationChecker, frame_present, masked_log_prob, seen_log_prob

PREVIOUS = "[t-1]"   # suffix of the previous-slice values a pending draw needs (never a node name)


class CheckedFrame(dict):
    """A frame already validated: ``{name: (values (B, *E), present)}``.

    ``present`` is per coordinate for a real node ``(B, D)`` and per frame for a discrete one ``(B,)``
    (``observations.py``).
    """


@dataclass
class SlicePlan:
    """Everything one slice needs, in topological order.

    ``block`` lists the real nodes handled jointly (empty for bootstrap);
    ``layout`` maps each block node to its slice of the block vector.
    """

    order: tuple[str, ...]
    cpds: dict
    observed: frozenset
    block: tuple[str, ...] = ()
    layout: dict = field(default_factory=dict)
    latent_layout: dict = field(default_factory=dict)   # layout of the carried (latent) part
    latent_index: list = field(default_factory=list)
    observed_index: list = field(default_factory=list)

    @classmethod
    def build(cls, order, cpds, observed, spaces, block=()):
        layout, latent_layout, latent_index, observed_index, start, latent_start = {}, {}, [], [], 0, 0
        for name in block:
            dim = spaces[name].dim
            layout[name] = slice(start, start + dim)
            if name in observed:
                observed_index += list(range(start, start + dim))
            else:
                latent_index += list(range(start, start + dim))
                latent_layout[name] = slice(latent_start, latent_start + dim)
                latent_start += dim
            start += dim
        return cls(tuple(order), cpds, frozenset(observed), tuple(block), layout, latent_layout, latent_index,
                   observed_index)

    @property
    def block_dim(self) -> int:
        return sum(s.stop - s.start for s in self.layout.values())


@dataclass
class Allocation:
    """Slice-0 particles spread over the joint values of discrete latents instead of sampled.

    Particles take the configurations in contiguous blocks; with ``n_k`` particles on
    configuration ``k`` the proposal is ``q(k) = n_k / P`` and the weight
    ``p(k) / q(k)`` keeps the estimate proper: at frame 0 the marginal of every
    allocated node is exactly its prior, and no hypothesis starts without
    particles (the paper's "resources" are spread before evidence arrives).
    ``values[name]`` is ``(P,)``; ``log_proposal`` is ``log q`` per particle ``(P,)``.
    """

    values: dict
    log_proposal: torch.Tensor


def allowed_log_prob(cpd, value: torch.Tensor, parents: list, shape) -> torch.Tensor:
    """``log p(value | parents)`` float64 ``shape`` of an allocated configuration, the CPD evaluated only at the
    ``(stream, particle)`` pairs it allows and ``-inf`` at the others.

    A prior that reads a discrete input (``g_0`` given ``k_0``, ``ProgramBank``'s configurations positive under
    some input value) rules a configuration out for some streams: ``log 0`` there is right in value, but its
    gradient is ``0 * inf = NaN`` although the weight is 0, as in ``bank_plan.BankPlan._prior_given_inputs``.
    Where every pair is allowed it is the plain ``cpd.log_prob`` (the same bits).
    """
    log_p = cpd.log_prob(value, parents).double().expand(shape)
    if not log_p.requires_grad:
        return log_p
    allowed = torch.isfinite(log_p.detach())
    if bool(allowed.all()):
        return log_p
    at = allowed.nonzero(as_tuple=True)

    def pairs(tensor):                               # (N, *E): the allowed pairs of a (B, P, *E)-broadcast tensor
        extra = tuple(tensor.shape[len(shape):]) if tensor.dim() > len(shape) else ()
        return tensor.expand(*shape, *extra)[at]

    allowed_log_p = cpd.log_prob(pairs(value), [pairs(parent) for parent in parents]).double()
    return torch.full(shape, -math.inf, dtype=torch.float64, device=log_p.device).index_put(at, allowed_log_p)


class SlicePrograms:
    """The compiled step: bootstrap, optimal-proposal or Rao-Blackwellised.

    ``method``: ``"bootstrap"`` samples every latent from its CPD; ``"optimal"``
    samples the block from ``p(block latents | sampled parents, obs_t)``;
    ``"rao_blackwell"`` carries the block's Gaussian per particle. With
    ``enumerate`` set (exact Kalman bank), the static discrete latents take every
    joint configuration once instead of being sampled.
    """

    def __init__(self, first: SlicePlan, step: SlicePlan, spaces: dict, checker: ObservationChecker,
                 method: str = "bootstrap", dtype=torch.float32, allocation: Allocation | None = None,
                 proposal=None):
        self.first, self.step_plan, self.spaces, self.checker = first, step, spaces, checker
        self.method, self.dtype, self.allocation, self.proposal = method, dtype, allocation, proposal
        latent = [n for n in step.order if n not in step.observed]
        self.discrete_cards = {n: spaces[n].card for n in latent if hasattr(spaces[n], "card")}
        self.real_dims = {n: spaces[n].dim for n in latent if hasattr(spaces[n], "dim")}
        self.discrete_observed = frozenset(n for n in first.observed | step.observed if hasattr(spaces[n], "card"))
        read_back = {ref.name for cpd in step.cpds.values() for ref in cpd.parents if ref.lag == 1}
        self.carried_reals = tuple(n for n in self.real_dims if n in read_back)

    # -- observations ---------------------------------------------------------------
    def split_frames(self, observations):
        values, present, streams, squeeze, num_frames = self.checker.sequence(observations)

        def frame(t):
            return CheckedFrame({n: (values[n][:, t], present[n][:, t]) for n in values})

        return frame, streams, squeeze, num_frames

    def frame_streams(self, frame) -> int:
        return frame_streams(self.checker, frame)

    def checked_frame(self, frame, streams: int) -> CheckedFrame:
        """``frame`` validated once (a ``CheckedFrame`` passes through), one stream broadcast to ``streams``."""
        if isinstance(frame, CheckedFrame):
            return frame
        checked, batch, _ = self.checker.frame(frame, streams)
        if batch == 1 and streams > 1:
            checked = {n: (v.expand(streams, *v.shape[1:]), p.expand(streams, *p.shape[1:]))
                       for n, (v, p) in checked.items()}
        return CheckedFrame(checked)

    # -- one step ---------------------------------------------------------------------
    def propagate(self, state, frame, generator) -> Propagation:
        batch, num = state.streams, state.num_particles
        frame = self.checked_frame(frame, batch)
        first = state.particles is None
        plan = self.first if first else self.step_plan
        previous = Particles({}) if first else state.particles
        values: dict = {}
        log_increment = torch.zeros(batch, num, dtype=torch.float64)
        block = set(plan.block)
        if first and self.allocation is not None:
            log_increment = log_increment - self.allocation.log_proposal
        proposed = {} if self.proposal is None else self._proposed(plan, state.t, previous.values, frame, generator,
                                                                   (batch, num))
        for name in plan.order:
            if name not in block:
                values[name], increment = self._node(plan, name, values, previous.values, frame, (batch, num),
                                                     generator, first, proposed.get(name))
                if increment is not None:
                    log_increment = log_increment + increment
        gaussian, pending = None, None
        if plan.block:
            gaussian, increment, pending = self._block(plan, values, previous, frame, (batch, num), generator)
            log_increment = log_increment + increment
        observed_any = torch.zeros(batch, dtype=torch.bool)
        for name in plan.observed:
            if plan.cpds[name].family != "Input":   # an input alone is no evidence: nothing to resample on
                observed_any = observed_any | frame_present(frame[name][1], name in self.discrete_observed)
        layout = plan.latent_layout if gaussian is not None else None
        return Propagation(Particles(values, gaussian, layout, pending), log_increment, observed_any)

    def _proposed(self, plan, t, previous, frame, generator, shape) -> dict:
        """The user proposal's ``{name: (value, log_q)}`` for this slice, checked (``proposals.checked_proposal``)."""
        latent = frozenset(n for n in self.step_plan.order if n not in self.step_plan.observed)
        fixed = frozenset(self.allocation.values) if t == 0 and self.allocation is not None else frozenset()
        targets = {n: ProposalTarget(n, (self.real_dims[n],) if n in self.real_dims else (), self.discrete_cards.get(n))
                   for n in plan.order if n in latent and n not in plan.block and n not in fixed}
        return checked_proposal(self.proposal, self.proposal(t, previous, frame, generator), t, targets, latent,
                                fixed, shape)

    def _parents(self, cpd, values, previous):
        return [values.get(ref.name) if ref.lag == 0 else previous.get(ref.name) for ref in cpd.parents]

    def _node(self, plan, name, values, previous, frame, shape, generator, first, proposed=None):
        cpd = plan.cpds[name]
        parents = self._parents(cpd, values, previous)
        if name in plan.observed:
            return self._observed(cpd, name, parents, frame[name], shape, generator)
        if proposed is not None:
            value, log_q = proposed
            log_p = cpd.log_prob(value, parents).double().expand(shape)
            return (value.to(self.dtype) if value.is_floating_point() else value), log_p - log_q.expand(shape)
        if first and self.allocation is not None and name in self.allocation.values:
            value = self.allocation.values[name].expand(shape)
            return value, allowed_log_prob(cpd, value, parents, shape)
        value = cpd.sample(parents, generator, shape)
        if value.is_floating_point():
            value = value.to(self.dtype)
        return value, None

    def _observed(self, cpd, name, parents, frame_entry, shape, generator):
        """An observed node outside the block: its value and ``log p(present coordinates | parents)``.

        Missing coordinates (or a missing discrete frame) add nothing to the weight and are drawn
        from the CPD, so children of the node still see a full value.
        """
        observation, present = frame_entry
        value = observation.unsqueeze(1).expand(*shape, *observation.shape[1:])
        if bool(present.all()):
            return value, cpd.log_prob(value, parents).double().expand(shape)
        seen = frame_present(present, name in self.discrete_observed)                      # (B,)
        if name in self.discrete_observed or bool((present == seen.unsqueeze(-1)).all()):
            increment = seen_log_prob(cpd, value, parents, seen, shape)                      # whole frames missing
        else:
            increment = masked_log_prob(cpd.distribution(parents), value, present.unsqueeze(1), name).double()
            increment = torch.where(seen.unsqueeze(-1), increment.expand(shape), torch.zeros((), dtype=torch.float64))
        sampled = cpd.sample(parents, generator, shape)
        mask = present.unsqueeze(1) if present.dim() == 2 else present.reshape(-1, *([1] * (value.dim() - 1)))
        return torch.where(mask, value.to(sampled.dtype), sampled), increment

    def _block_system(self, plan, values, previous, shape):
        """``(M, C, c, G)`` of ``y = M y + C y_prev + c + e``, ``e ~ N(0, G G^T)`` (``inference/gaussian.py``).

        Real parents outside the block (inputs, sampled values, ``[t-1]`` values
        outside the carried Gaussian) are known: they enter the offset ``c``.
        """
        num = plan.block_dim
        carried = previous.gaussian if self.method == "rao_blackwell" else None
        forms = {name: plan.cpds[name].linear_form(self._parents(plan.cpds[name], values, previous.values))
                 for name in plan.block}
        # Matrices only get the leading dims their weights have: shared ones are factored once.
        lead = [w.shape[:-2] for f in forms.values() for w in f.weights.values()] + [
            f.scale.shape[:-1] if f.noise_factor is None else f.noise_factor.shape[:-2] for f in forms.values()]
        matrix_shape = broadcast_shapes(*lead) if lead else ()
        num_prev = carried[0].shape[-1] if carried is not None else 0
        M = torch.zeros(*matrix_shape, num, num, dtype=torch.float64)
        C = torch.zeros(*matrix_shape, num, num_prev, dtype=torch.float64)
        c = torch.zeros(*shape, num, dtype=torch.float64)
        G = torch.zeros(*matrix_shape, num, num, dtype=torch.float64)
        for name, form in forms.items():
            cpd, rows = plan.cpds[name], plan.layout[name]
            c[..., rows] += form.bias.double()
            G[..., rows, rows] = (torch.diag_embed(form.scale.double()) if form.noise_factor is None
                                  else form.noise_factor.double())
            for index, weight in form.weights.items():
                ref = cpd.parents[index]
                if ref.lag == 0 and ref.name in plan.layout:
                    M[..., rows, plan.layout[ref.name]] = weight.double()
                elif ref.lag == 1 and carried is not None and ref.name in previous.layout:
                    C[..., rows, previous.layout[ref.name]] = weight.double()
                else:
                    known = (values if ref.lag == 0 else previous.values)[ref.name].double().unsqueeze(-1)
                    c[..., rows] += (weight.double() @ known).squeeze(-1)
        return M, C, c, G

    def _block(self, plan, values, previous, frame, shape, generator):
        """Assemble the block (``_block_system``) and condition it on its observations, in factor form."""
        rao_blackwell = self.method == "rao_blackwell"
        M, C, c, G = self._block_system(plan, values, previous, shape)
        carried = previous.gaussian if rao_blackwell else None
        if carried is not None:
            mean = block_mean(M, C, c, carried[0])
            factor = block_factor(M, C, G, psd_factor(shared(carried[1], 2)))
        else:
            mean, factor = block_mean(M, C, c), block_factor(M, C, G)
        observed = [n for n in plan.block if n in plan.observed]
        obs_value = torch.cat([frame[n][0] for n in observed], -1).unsqueeze(1) if observed else None
        obs_present = torch.cat([frame[n][1] for n in observed], -1).unsqueeze(1) if observed else None   # per row
        posterior = condition_factor(mean, factor, plan.latent_index, plan.observed_index, obs_value, obs_present)
        for name in observed:
            values[name] = frame[name][0].unsqueeze(1).expand(*shape, -1)
        # Fully adapted (optimal method): the block is drawn in ``finalize``, after resampling, so
        # resampled copies of a particle draw distinct u_t, x_t (Pitt & Shephard 1999); observed
        # block nodes missing in this frame are drawn there too, from their CPDs.
        pending = None if rao_blackwell else {
            n: (frame[n][1], plan.cpds[n]) for n in observed if not bool(frame[n][1].all())}
        for name in pending or {}:   # their [t-1] parents ride along as values, so resampling gathers them
            for ref in plan.cpds[name].parents:
                if ref.lag == 1:
                    values[ref.name + PREVIOUS] = previous.values[ref.name]
        post_cov = posterior.cov.expand(*posterior.mean.shape, posterior.mean.shape[-1])
        return (posterior.mean, post_cov), posterior.log_likelihood, pending

    def finalize(self, particles: Particles, generator, uniforms=None) -> Particles:
        """Draw the block latents of the optimal proposal from their Gaussians (after resampling).

        ``uniforms`` ``(B, P, move_dim)`` in ``(0, 1)``: SQMC's points for the draw
        (``inference/qmc.py``), turned into normals by ``Phi^-1``; ``None`` draws
        fresh normals. Observed block nodes missing in this frame are then drawn from
        their CPDs.
        """
        if self.method != "optimal" or particles.gaussian is None:
            return particles
        noise = None if uniforms is None else torch.special.ndtri(uniforms.double())
        draw = sample_gaussian(*particles.gaussian, generator, noise=noise).to(self.dtype)
        values = {n: v for n, v in particles.values.items() if not n.endswith(PREVIOUS)}
        previous = {n[:-len(PREVIOUS)]: v for n, v in particles.values.items() if n.endswith(PREVIOUS)}
        for name, part in particles.layout.items():
            values[name] = draw[..., part]
        for name, (present, cpd) in (particles.pending or {}).items():
            sampled = cpd.sample(self._parents(cpd, values, previous), generator, draw.shape[:2])
            values[name] = torch.where(present.unsqueeze(1), values[name], sampled.to(values[name].dtype))
        return Particles(values)

    # -- SQMC hooks (inference/qmc.py) ---------------------------------------------------
    def move_dim(self, particles: Particles) -> int:
        """How many quasi-random coordinates ``finalize`` turns into the move (0: it draws nothing)."""
        if self.method == "optimal" and particles.gaussian is not None:
            return particles.gaussian[0].shape[-1]
        return 0

    def sort_keys(self, particles: Particles):
        """``(labels (B, P) | None, coords (B, P, d) | None)`` that order particles for SQMC resampling.

        Labels are the joint value of the discrete latents (mixed radix); coords the
        real latents the next slice reads at ``[t-1]`` (sampled values, or the Gaussian
        means of the block: its draw, or its Kalman filter, is centred there).
        """
        labels = None
        for name, card in self.discrete_cards.items():
            if name in particles.values:
                value = particles.values[name].long()
                labels = value if labels is None else labels * card + value
        parts = []
        for name in self.carried_reals:
            if name in particles.values:
                parts.append(particles.values[name].double().reshape(*particles.values[name].shape[:2], -1))
            elif particles.layout is not None and name in particles.layout:
                parts.append(particles.gaussian[0][..., particles.layout[name]].double())
        return labels, (torch.cat(parts, -1) if parts else None)

    # -- summaries --------------------------------------------------------------------
    def summarise(self, particles: Particles, log_weights: torch.Tensor) -> dict:
        weights = torch.exp(log_weights)
        batch, num = weights.shape
        out = {"marginal": {}, "mean": {}, "cov": {}, "active": {}}
        for name, card in self.discrete_cards.items():
            if name not in particles.values:
                continue
            index = particles.values[name].long()
            marginal = torch.zeros(batch, card, dtype=torch.float64).scatter_add_(1, index, weights)
            out["marginal"][name] = marginal
            counts = torch.zeros(batch, card, dtype=torch.int64).scatter_add_(1, index, torch.ones_like(index))
            out["active"][name] = (counts > 0).sum(-1)
        layout = particles.layout
        for name in self.real_dims:
            if name in particles.values:
                value = particles.values[name].double()
                mean = (weights.unsqueeze(-1) * value).sum(1)
                centred = value - mean.unsqueeze(1)
                # bmm, not a 3-operand einsum: same kernel and bits, without einsum's per-call path search.
                cov = torch.bmm((weights.unsqueeze(-1) * centred).transpose(1, 2), centred)
            elif layout is not None and name in layout:
                part = layout[name]
                node_mean = particles.gaussian[0][..., part]
                node_cov = particles.gaussian[1][..., part, part]
                mean = (weights.unsqueeze(-1) * node_mean).sum(1)
                centred = node_mean - mean.unsqueeze(1)
                cov = torch.einsum("bp,bpij->bij", weights, node_cov) + torch.bmm(
                    (weights.unsqueeze(-1) * centred).transpose(1, 2), centred)
            else:
                continue
            out["mean"][name], out["cov"][name] = mean, cov
        return out


def frame_streams(checker: ObservationChecker, frame) -> int:
    if isinstance(frame, CheckedFrame):
        return next(iter(frame.values()))[0].shape[0]
    _, batch, _ = checker.frame(frame, None)
    return batch
