"""Plan a Kalman bank from a declaration: per-configuration linear-Gaussian maps, once.

The compile side of ``inference/kalman_bank.py``. For every joint configuration
``k`` of the discrete latents (those with positive slice-0 prior), the real nodes
of a slice form the block ``y = M y + C s_prev + c + e`` (``programs.SlicePlan``
layout); solving the unit lower-triangular system once gives

    y = F s_prev + f + A e,    F = (I - M)^{-1} C,  f = (I - M)^{-1} c,  Q = (A G)(A G)^T,

with the rows reordered observed components first; the noise is kept as its factor
``A G``. Slice 0 has no ``s_prev`` and its block is embedded in the step's layout (nodes absent from slice 0 get zero
rows: their frame-0 value is undefined, ``NaN`` in results).

Discrete latents may be static (``Persist``) or *deterministic* (a ``Table`` whose
rows are one-hot given discrete-latent parents: a clock, a phase counter, a
left-to-right progression). Each configuration then follows one trajectory, so
the bank keeps exactly ``K`` filters at every frame; the maps are planned for
every joint value a trajectory visits (``modes``). A one-hot table may read discrete
*inputs* too (a switch driven by a cue given per frame and stream): each configuration's
path is then fixed by the stream's inputs, and the successor table of every reachable
joint value is planned here (``bank_switches.py``, ``BankPlan.switches``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from ..errors import ModelError
from ..graph.cpd import Persist
from ..graph.cpd_real import static_real
from ..graph.dbn import DBN
from ..graph.spaces import Discrete, Real
from .bank_switches import is_switching_input, plan_switches, switch_index, switch_paths, switching_inputs
from .planning import plan_slices, slice0_configurations


@dataclass
class BlockMaps:
    """``F`` ``(D, N, n)``, ``f`` ``(D, N)``, the noise factor ``(D, N, K)`` (``Q`` = its outer product) for
    ``D`` modes (observed rows first), and
    ``inputs`` ``{(input name, lag): (D, N, D_u)}``: a real input's contribution ``A W_u u``."""

    transition: torch.Tensor
    offset: torch.Tensor
    noise_factor: torch.Tensor
    inputs: dict


def deterministic_reason(net: DBN, name: str, discrete: list) -> str | None:
    """Why discrete latent ``name`` does not follow one successor per configuration (``None``: it does)."""
    node = net.nodes[name]
    if node.static:
        return None
    cpd = node.step_cpd()
    outside = [str(r) for r in cpd.parents if r.name not in discrete and not is_switching_input(net, r.name)]
    if outside:
        return (f"discrete node {name!r} reads {outside}, which are neither discrete latents nor discrete inputs, "
                f"so its path is not fixed by the configuration and the inputs")
    cards = [net.nodes[r.name].space.card for r in cpd.parents]
    table = cpd.full_table(cards).detach().double().expand(*cards, node.space.card)
    one_hot = bool(((table == 0) | (table == 1)).all()) and bool((table.sum(-1) == 1).all())
    if not one_hot:
        given = [str(r) for r in cpd.parents if is_switching_input(net, r.name)]
        return (f"discrete node {name!r} changes over time at random ({cpd.family} with rows that are not "
                f"one-hot{' given the inputs ' + str(given) if given else ''}), so the configurations branch every "
                f"frame and exact inference over the real nodes is exponential in T (a deterministic one-hot table, "
                f"e.g. a clock or a switch driven by a discrete input, would be exact)")
    return None


def linear_block(plan, cpds: dict, values: dict, num_modes: int, latent_layout: dict, num_latent: int, dtype,
                 device, inputs: dict):
    """``M (D, N, N)``, ``C (D, N, n)``, ``c (D, N)``, the noise factor ``G (D, N, N)`` and the input weights
    ``{(name, lag): (D, N, D_u)}`` of one slice's block.

    ``y = M y + C s_prev + c + sum_u W_u u + e`` with ``e ~ N(0, G G^T)``: ``G`` is ``diag(scale)`` per
    node, or the node's full-covariance factor (``LinearForm.noise_factor``); ``inputs`` maps each real
    input node to its dim.
    """
    num = plan.block_dim
    M = torch.zeros(num_modes, num, num, dtype=dtype, device=device)
    C = torch.zeros(num_modes, num, num_latent, dtype=dtype, device=device)
    c = torch.zeros(num_modes, num, dtype=dtype, device=device)
    G = torch.zeros(num_modes, num, num, dtype=dtype, device=device)
    weights_in: dict = {}
    for name in plan.block:
        cpd, rows = cpds[name], plan.layout[name]
        parents = [values.get(_value_key(ref, values)) for ref in cpd.parents]
        form = cpd.linear_form(parents)
        c[:, rows] = c[:, rows] + form.bias.to(dtype).expand(num_modes, -1)
        if form.noise_factor is None:
            G[:, rows, rows] = torch.diag_embed(form.scale.to(dtype).expand(num_modes, -1))
        else:
            G[:, rows, rows] = form.noise_factor.to(dtype).expand(num_modes, *form.noise_factor.shape[-2:])
        for index, weight in form.weights.items():
            ref = cpd.parents[index]
            weight = weight.to(dtype).expand(num_modes, *weight.shape[-2:])
            if ref.lag == 0 and ref.name in plan.layout:
                M[:, rows, plan.layout[ref.name]] = weight
            elif ref.lag == 1 and ref.name in latent_layout:
                C[:, rows, latent_layout[ref.name]] = weight
            elif ref.name in inputs:
                key = (ref.name, ref.lag)
                if key not in weights_in:
                    weights_in[key] = torch.zeros(num_modes, num, inputs[ref.name], dtype=dtype, device=device)
                weights_in[key][:, rows] = weights_in[key][:, rows] + weight
            else:
                raise ModelError(f"node {name!r} reads {ref!s}, which is neither in its slice's linear-Gaussian "
                                 f"block, a carried latent nor a real input; the Kalman bank cannot integrate it "
                                 f"-- use msp.compile for this model")
    return M, C, c, G, weights_in


def _value_key(ref, values: dict) -> str:
    """The key of ``values`` a parent reads: ``"k[t-1]"`` for an input read at both lags (``BankPlan.both_lags``:
    its previous value has its own entry beside ``"k"``), else the node's name."""
    lagged = f"{ref.name}[t-1]"
    return lagged if ref.lag and lagged in values else ref.name


def step_read_lags(net: DBN, name: str) -> set:
    """The lags at which real nodes' step CPDs read ``name``."""
    return {ref.lag for node in net.nodes.values() if isinstance(node.space, Real) and node.step_cpd() is not None
            for ref in node.step_cpd().parents if ref.name == name}


def _solve_block(M, C, c, G, weights_in):
    """``F = A C``, ``f = A c``, the noise factor ``A G`` (``Q = (A G)(A G)^T``) and ``A W_u``, ``A = (I - M)^{-1}``."""
    eye = torch.eye(M.shape[-1], dtype=M.dtype, device=M.device)
    inverse = torch.linalg.solve_triangular(eye - M, eye.expand_as(M), upper=False, unitriangular=True)
    F = inverse @ C
    f = (inverse @ c.unsqueeze(-1)).squeeze(-1)
    return F, f, inverse @ G, {k: inverse @ w for k, w in weights_in.items()}


class BankPlan:
    """Everything ``msp.exact``'s Kalman bank needs, planned once from ``net``.

    Attributes: ``configurations`` ``{name: (K,)}`` slice-0 values, ``log_prior`` ``(K,)`` (``(V_0, K)`` with
    ``prior_inputs``),
    ``latent_layout`` (node -> slice of the state ``s``), ``observed_layout`` (node -> slice of
    the observed components), ``first_nodes`` (real latents present in slice 0),
    ``deterministic`` (discrete latents that change deterministically).
    """

    def __init__(self, net: DBN, dtype=torch.float64, device="cpu", switching: bool = False):
        self.net, self.dtype, self.device = net, dtype, torch.device(device)
        structure = net.validate()
        spaces = {n: node.space for n, node in net.nodes.items()}
        self.discrete = [n for n in structure.latent if isinstance(spaces[n], Discrete)]
        for name in self.discrete:
            # switching=True (the IMM filter): every joint value is a mode with its own maps; the
            # discrete transition is the IMM's mixing, not a path.
            reason = None if switching else deterministic_reason(net, name, self.discrete)
            if reason is not None:
                raise ModelError(f"no exact engine for DBN {net.name!r}: {reason}; use "
                                 f"msp.exact(net, approximate=True) for the IMM filter (approximate) or "
                                 f"msp.compile for SMC")
        self.deterministic = [] if switching else [n for n in self.discrete if not net.nodes[n].static]
        real = [n for n in structure.latent + structure.observed if isinstance(spaces[n], Real)]
        read = {ref.name for n in real for cpd in (net.nodes[n].slice0_cpd(), net.nodes[n].step_cpd())
                if cpd is not None for ref in cpd.parents}
        self.read_by_real = [n for n in self.discrete if n in read]
        configs = slice0_configurations(net, positive_only=not switching, inputs=not switching)
        uncovered = sorted(set(self.discrete) - set(configs))
        if uncovered:
            raise ModelError(f"node {uncovered[0]!r} has no slice-0 value or depends on an observed node in "
                             f"slice 0, so the Kalman bank cannot enumerate it; use SMC")
        self.num_configs = next(iter(configs.values())).shape[0] if configs else 1
        self.configurations = {n: v.to(self.device) for n, v in configs.items()}
        # Discrete latents switched by a discrete input (``g_t ~ Table(g[t-1], k)``, one-hot given ``k``): each
        # configuration's path is fixed by the stream's inputs, gathered per run from a successor table
        # planned here for every reachable joint value (``bank_switches``).
        self.switch_slots = [] if switching else switching_inputs(net, self.discrete)
        self.switch_inputs = sorted({n for n, _ in self.switch_slots})
        self.switches = plan_switches(net, self.discrete, configs, self.read_by_real or self.discrete) if (
            self.switch_slots) else None
        self.observed_discrete = [n for n in structure.observed if isinstance(spaces[n], Discrete)]
        inputs = getattr(structure, "inputs", ())
        # Discrete inputs pick each stream's maps frame by frame: the maps are planned for every
        # (mode, joint input value) pair, index ``mode * V + v`` (``input_index`` gives ``v``).
        # (A discrete input no real node reads changes no map: it is checked with the data and ignored.)
        self.discrete_inputs = [n for n in inputs if isinstance(spaces[n], Discrete) and n in read]
        self.input_cards = [spaces[n].card for n in self.discrete_inputs]
        # One the step slice's real nodes read at [t-1] (``x_t`` given ``k[t-1]``) picks frame t's maps by its
        # previous value: ``input_index`` shifts it a frame (slice 0 reads it at [t], if at all).
        self.lagged_inputs = frozenset(n for n in self.discrete_inputs if step_read_lags(net, n) == {1})
        # One they read at both [t] and [t-1] (``x_t`` given ``k``, ``w_t`` given ``k[t-1]``) picks frame t's maps
        # by the pair: two index slots, the value and the previous value (``"k[t-1]"`` in ``with_input_values``).
        self.both_lags = frozenset(n for n in self.discrete_inputs if step_read_lags(net, n) == {0, 1})
        self.input_cards = [card for n, card in zip(self.discrete_inputs, self.input_cards)
                            for _ in range(2 if n in self.both_lags else 1)]
        self.num_input_values = int(np.prod(self.input_cards)) if self.input_cards else 1
        if self.discrete_inputs and switching:
            raise ModelError(f"input node {self.discrete_inputs[0]!r} is discrete; the batched IMM filter does not "
                             f"plan inputs")
        self.inputs = {n: spaces[n].dim for n in inputs if not isinstance(spaces[n], Discrete)}
        # Discrete inputs an observed discrete node reads (a cue given the regime): each stream's value weighs
        # ``log p(o_t | configuration, k_t)`` (``exact_bank._discrete_log_likelihood``; a real node may read it too).
        read_by_observed = {ref.name for n in self.observed_discrete for cpd in (net.nodes[n].slice0_cpd(),
                            net.nodes[n].step_cpd()) if cpd is not None for ref in cpd.parents}
        self.observed_reads = [n for n in inputs if isinstance(spaces[n], Discrete) and n in read_by_observed]
        # Discrete inputs a slice-0 discrete latent reads (a goal's prior given the scene, ``g_0`` given ``k_0``):
        # the prior is planned per joint value of theirs, ``log_prior`` ``(V_0, K)``, and each stream weighs the
        # configurations by its own row (``prior_index``, its frame-0 value).
        read_by_latent = {ref.name for n in self.discrete for ref in net.nodes[n].slice0_cpd().parents}
        self.prior_inputs = [n for n in inputs if isinstance(spaces[n], Discrete) and n in read_by_latent]
        self.prior_cards = [spaces[n].card for n in self.prior_inputs]
        programs = plan_slices(net, "rao_blackwell", dtype=dtype)
        self.first_plan, self.step_plan = programs.first, programs.step_plan
        self._layouts(spaces)
        self.log_prior = self.prior(structure)
        self._trajectories: dict[int, tuple] = {}

    # -- layout ---------------------------------------------------------------------
    def _layouts(self, spaces):
        step = self.step_plan
        self.order = list(step.observed_index) + list(step.latent_index)     # block rows, observed first
        self.num_observed, self.num_latent = len(step.observed_index), len(step.latent_index)
        self.latent_layout = dict(step.latent_layout)
        self.observed_layout, start = {}, 0
        for name in step.block:
            if name in step.observed:
                self.observed_layout[name] = slice(start, start + spaces[name].dim)
                start += spaces[name].dim
        first = self.first_plan
        # Rows of the step block that slice 0's block fills: same node, same offset inside the node.
        embed = torch.zeros(step.block_dim, first.block_dim, dtype=self.dtype, device=self.device)
        for name in first.block:
            rows, cols = step.layout[name], first.layout[name]
            embed[rows, cols] = torch.eye(rows.stop - rows.start, dtype=self.dtype, device=self.device)
        self.first_embed = embed[self.order]
        self.first_nodes = tuple(n for n in first.block if n not in first.observed)
        self.first_absent = np.ones(self.num_latent, dtype=bool)
        for name in self.first_nodes:
            self.first_absent[self.latent_layout[name]] = False
        absent = [n for n in self.observed_layout if n not in first.block]
        self.first_missing = np.zeros(self.num_observed, dtype=bool)
        for name in absent:
            self.first_missing[self.observed_layout[name]] = True

    def slice_cpds(self, plan, first: bool) -> dict:
        """The slice's CPDs on the bank's dtype and device, read afresh from the net (parameters may have
        changed); a static real node (``Persist``) is its noiseless identity ``LinearGaussian``, as in
        ``planning.plan_slices``, so the bank carries it by state augmentation."""
        out = {}
        for name in plan.order:
            node = self.net.nodes[name]
            cpd = node.slice0_cpd() if first else node.step_cpd()
            if isinstance(cpd, Persist) and isinstance(node.space, Real):
                cpd = static_real(name, node.space)
            out[name] = cpd.cast(self.dtype, self.device)
        return out

    def prior(self, structure) -> torch.Tensor:
        """``log p(k)`` ``(K,)`` of each configuration under the slice-0 CPDs (recomputed for gradients); with
        ``prior_inputs``, ``log p(k | v)`` ``(V_0, K)``, a row per joint value ``v`` of those inputs (``-inf``
        where that value rules the configuration out)."""
        if self.prior_inputs:
            return self._prior_given_inputs(structure)
        values = self.configurations
        log_prior = torch.zeros(self.num_configs, dtype=self.dtype, device=self.device)
        for name in structure.slice0:
            if name in values:
                cpd = self.net.nodes[name].slice0_cpd().cast(self.dtype, self.device)
                log_prior = log_prior + cpd.log_prob(values[name], [values[r.name] for r in cpd.parents]).to(
                    self.dtype)
        return log_prior

    def _prior_given_inputs(self, structure) -> torch.Tensor:
        """``log p(k | v)`` ``(V_0, K)``. The CPDs are evaluated at the positive (value, configuration) pairs only
        (found in a first pass without gradients): at a pair a zero entry rules out, ``log 0``'s gradient would be
        ``0 * inf = NaN`` although its weight is 0."""
        joint = torch.arange(int(np.prod(self.prior_cards)), device=self.device)
        grid = dict(zip(self.prior_inputs, torch.unravel_index(joint, tuple(self.prior_cards))))
        shape = (len(joint), self.num_configs)
        pairs = {n: v.unsqueeze(-1).expand(shape) for n, v in grid.items()}               # (V_0, K) each
        pairs.update({n: v.unsqueeze(0).expand(shape) for n, v in self.configurations.items()})
        names = [n for n in structure.slice0 if n in self.configurations]
        cpds = {n: self.net.nodes[n].slice0_cpd().cast(self.dtype, self.device) for n in names}

        def total(at):
            out = 0.0
            for name, cpd in cpds.items():
                out = out + cpd.log_prob(at[name], [at[r.name] for r in cpd.parents]).to(self.dtype)
            return out

        with torch.no_grad():
            positive = torch.isfinite(total(pairs))
        log_prior = torch.full(shape, -math.inf, dtype=self.dtype, device=self.device)
        return log_prior.index_put(positive.nonzero(as_tuple=True), total({n: v[positive] for n, v in pairs.items()}))

    def prior_index(self, values: dict) -> np.ndarray:
        """Each stream's row ``v`` ``(B,)`` of ``log_prior`` from ``{input: (B, C)}`` values (frame 0 first)."""
        parts = [np.asarray(values[n])[:, 0].astype(np.int64) for n in self.prior_inputs]
        return np.ravel_multi_index(parts, tuple(self.prior_cards))

    # -- maps -----------------------------------------------------------------------
    def with_input_values(self, modes: dict, num_modes: int) -> tuple[dict, int]:
        """``modes`` ``{name: (D,)}`` crossed with every joint value of the discrete inputs: ``(D V,)`` each,
        row ``mode * V + v`` (``V = 1``, no discrete input: ``modes`` itself)."""
        if not self.discrete_inputs:
            return modes, num_modes
        count = self.num_input_values
        crossed = {n: v.repeat_interleave(count) for n, v in modes.items()}
        joint = torch.arange(count, device=self.device)
        for name, value in zip(self.input_slots(), torch.unravel_index(joint, tuple(self.input_cards))):
            crossed[name] = value.repeat(num_modes)
        return crossed, num_modes * count

    def input_slots(self) -> list:
        """The names of the joint input value's slots, in ``input_cards``' order: each discrete input, and
        ``"k[t-1]"`` after ``k`` for one read at both lags."""
        return [slot for n in self.discrete_inputs for slot in ((n, f"{n}[t-1]") if n in self.both_lags else (n,))]

    def input_index(self, values: dict, previous: dict | None = None) -> np.ndarray:
        """The joint input value ``v`` ``(B, C)`` of each stream and frame from ``{input: (B, C)}`` values.

        A lagged input (``lagged_inputs``) gives each frame the value of the frame before, one read at both lags
        (``both_lags``) the value and the one before (two slots): ``previous`` ``{input: (B,)}`` is the one before
        the first of these frames (``None``: they start at frame 0, whose slice-0 maps read it at [t])."""
        parts = []
        for name in self.discrete_inputs:
            part = np.asarray(values[name]).astype(np.int64)
            if name in self.lagged_inputs or name in self.both_lags:
                before = part[:, :1] if previous is None else np.asarray(previous[name]).astype(np.int64).reshape(-1, 1)
                shifted = np.concatenate([before, part[:, :-1]], axis=1)
                parts += [part, shifted] if name in self.both_lags else [shifted]
            else:
                parts.append(part)
        return np.ravel_multi_index(parts, tuple(self.input_cards)) if parts else None

    def first_maps(self) -> BlockMaps:
        """Slice-0 maps per configuration (and joint input value, row ``k V + v``): ``F = 0``; ``f``, ``Q``
        embedded in the step layout."""
        plan = self.first_plan
        values, count = self.with_input_values(self.configurations, self.num_configs)
        M, C, c, G, weights_in = linear_block(plan, self.slice_cpds(plan, True), values, count,
                                               {}, 0, self.dtype, self.device, self.inputs)
        _, f, Q, weights_in = _solve_block(M, C, c, G, weights_in)
        E = self.first_embed
        transition = torch.zeros(count, len(self.order), self.num_latent, dtype=self.dtype,
                                 device=self.device)
        factor = E @ Q                                       # (K, N, N_0): zero columns pad it to the step's width
        factor = torch.cat([factor, factor.new_zeros(*factor.shape[:-1], E.shape[0] - E.shape[1])], -1)
        return BlockMaps(transition, (E @ f.unsqueeze(-1)).squeeze(-1), factor,
                         {k: E @ w for k, w in weights_in.items()})

    def step_maps(self, modes: dict, num_modes: int) -> BlockMaps:
        """Step maps for ``num_modes`` joint discrete values ``modes[name]`` ``(D,)`` (and joint input value:
        ``D V`` rows, ``mode * V + v``)."""
        plan = self.step_plan
        modes, num_modes = self.with_input_values(modes, num_modes)
        M, C, c, G, weights_in = linear_block(plan, self.slice_cpds(plan, False), modes, num_modes, self.latent_layout,
                                               self.num_latent, self.dtype, self.device, self.inputs)
        F, f, Q, weights_in = _solve_block(M, C, c, G, weights_in)
        order = self.order
        return BlockMaps(F[:, order], f[:, order], Q[:, order],
                         {k: w[:, order] for k, w in weights_in.items()})

    # -- trajectories ---------------------------------------------------------------
    def switch_paths(self, values: dict) -> tuple[np.ndarray, np.ndarray]:
        """Input-switched paths from ``{input: (B, T)}`` values: each stream's and configuration's state
        ``(T, B, K)`` and the switching inputs' joint value ``(B, T)`` (``bank_switches``)."""
        switch = switch_index(self.switches, values)
        return switch_paths(self.switches, switch, switch.shape[0]), switch

    def path_values(self, states: np.ndarray) -> dict:
        """``{name: (..., K)}`` the discrete latents' values at ``states`` (state indices, any shape)."""
        index = torch.as_tensor(states, device=self.device)
        return {n: v.to(self.device)[index] for n, v in self.switches.states.items()}

    def trajectories(self, frames: int) -> tuple[dict, torch.Tensor, dict]:
        """Each configuration's discrete values per frame: ``({name: (T, K)}, mode (T, K), {name: (D,)})``.

        ``mode[t, k]`` indexes the ``D`` distinct joint values visited, whose values the last
        dict holds. Static latents keep their slice-0 value; deterministic ones follow their
        one-hot table (one successor per configuration, so ``K`` filters at every frame).
        """
        if self.switches is not None:
            raise ModelError(f"the discrete latents of DBN {self.net.name!r} are switched by the input(s) "
                             f"{self.switch_inputs}, so their paths differ stream by stream: see switch_paths")
        if frames in self._trajectories:
            return self._trajectories[frames]
        values = {n: [v] for n, v in self.configurations.items()}
        order = self.net.validate().step_order
        for _ in range(1, frames if self.deterministic else 1):
            current = {}
            for name in order:
                if name not in values:
                    continue
                node = self.net.nodes[name]
                if node.static:
                    current[name] = values[name][-1]
                    continue
                cpd = node.step_cpd()
                parents = [values[r.name][-1] if r.lag else current[r.name] for r in cpd.parents]
                current[name] = cpd.probs(parents).argmax(-1)
            for name, value in current.items():
                values[name].append(value)
        if not self.deterministic:
            stacked = {n: v[0].expand(frames, -1) for n, v in values.items()}
            mode = torch.arange(self.num_configs, device=self.device).expand(frames, -1)
            out = (stacked, mode, self.configurations)
        else:
            stacked = {n: torch.stack(v) for n, v in values.items()}                # (T, K)
            # A mode is a joint value of the discrete nodes the real nodes read: counters that only drive
            # other discrete nodes (a switch-time clock) would multiply the modes by T for identical maps.
            keyed = self.read_by_real or self.discrete
            joint = torch.stack([stacked[n] for n in keyed], -1).reshape(-1, len(keyed))
            unique, inverse = torch.unique(joint, dim=0, return_inverse=True)
            out = (stacked, inverse.reshape(frames, self.num_configs), {n: unique[:, i] for i, n in
                                                                         enumerate(keyed)})
        self._trajectories[frames] = out
        return out


__all__ = ["BankPlan", "BlockMaps", "deterministic_reason", "linear_block"]
