"""``KalmanBank``: exact filtering (and RTS smoothing) for conditionally linear-Gaussian DBNs.

Every joint configuration ``k`` of the discrete latents runs one Kalman filter;
its weight is ``p(k) p(obs_0:t | k)``, so ``marginal`` is exact and
``log_evidence = log sum_k p(k) p(obs | k)``. The configurations and their maps
are planned once (``bank_plan.BankPlan``); a run is one batched recursion over
all configurations and streams (``inference/kalman_bank.py``): numpy on the CPU
when no parameter asks for gradients (the fastest), torch otherwise (autograd, and
any ``device``). Discrete latents switched by a discrete input (``bank_switches.py``) give each
stream its own paths: a run gathers them from the planned successor table, and the maps of
each (stream class, configuration class) from the planned modes (``_input_model``).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from ..errors import ModelError
from ..graph.dbn import DBN
from ..inference.bank_results import Readouts, normalise, package, rts
from ..inference.kalman_bank import (
    BankModel,
    backend_ops,
    bank_blocks,
    bank_filter,
    bank_gains,
    pattern_classes,
    repeated_maps,
    with_offset,
)
from ..inference.readout import SummaryReadout
from ..inference.results import FilterResult
from ..inference.smc import Particles
from ..inference.smoothing import fixed_lag_by_masking
from .bank_plan import BankPlan, BlockMaps
from .bank_switches import step_path, switch_index
from .compile_checks import resolve_device
from .observations import ObservationChecker, seen_log_prob


def _requires_grad(maps: BlockMaps, *more) -> bool:
    tensors = [maps.transition, maps.offset, maps.noise_factor, *more]
    return any(t.requires_grad for t in tensors)


class InputTemplate(NamedTuple):
    """The data-independent part of a run with discrete inputs: ``mode`` ``(T, K)``, ``class_of`` ``(K,)``,
    ``representative`` ``(G,)`` one configuration per class, and the planned step maps (rows ``mode V + v``)."""

    mode: np.ndarray
    class_of: np.ndarray
    representative: np.ndarray
    step: BlockMaps


def _class_of(first: BlockMaps, step: BlockMaps, mode: np.ndarray, merge: bool, input_values: int = 1) -> np.ndarray:
    """Covariance class of each configuration ``(K,)``: same ``Q_0`` and same ``(F_t, Q_t)`` sequence.

    ``merge=False`` (parameters that need gradients): one class per distinct mode
    sequence, so no configuration borrows another's covariance (equal values may be
    different parameters). ``input_values`` ``V``: the maps have rows ``mode V + v`` (discrete
    inputs), and two modes are the same class only when their maps agree for every ``v``.
    """
    configs = mode.shape[1]
    if merge:
        rows0 = first.noise_factor.detach().cpu().reshape(configs, -1).numpy()
        step_rows = torch.cat([step.transition.detach().cpu().flatten(1), step.noise_factor.detach().cpu().flatten(1)],
                              1).numpy()
        _, step_id = np.unique(step_rows, axis=0, return_inverse=True)
        if input_values > 1:
            _, step_id = np.unique(step_id.reshape(-1, input_values), axis=0, return_inverse=True)
        _, first_id = np.unique(rows0, axis=0, return_inverse=True)
        sequence = np.concatenate([first_id.reshape(1, -1), step_id.reshape(-1)[mode[1:]]], 0)
    else:
        sequence = np.concatenate([np.arange(configs).reshape(1, -1), mode[1:]], 0)
    _, class_of = np.unique(sequence.T, axis=0, return_inverse=True)
    return class_of.reshape(-1)


class KalmanBank:
    """Exact filtering for conditionally linear-Gaussian DBNs with static or deterministic discrete latents.

    Parameters
    ----------
    net : the declaration (real nodes linear-Gaussian given the discrete latents).
    dtype : float64 (default) or float32 for the maps and the recursion.
    device : where every tensor lives (``"cpu"`` default, ``"cuda"``).
    backend : ``None`` (numpy on the CPU unless a parameter requires grad, else torch),
        ``"numpy"`` or ``"torch"``.
    on_collapse : ``"raise"`` an ``InferenceError`` naming the frame no configuration explains, or
        ``"continue"`` (``-inf`` log-evidence).

    ``run(obs)`` returns the shared ``FilterResult`` with ``method == "kalman_bank"``;
    ``smooth(obs)`` the smoothed one (``p(n_t | obs_0:T-1)``).
    """

    method = "kalman_bank"

    def __init__(self, net: DBN, dtype=torch.float64, device="cpu", backend: str | None = None,
                 on_collapse: str = "raise", switching: bool = False):
        if on_collapse not in ("raise", "continue"):
            raise ModelError(f"on_collapse must be 'raise' or 'continue', got {on_collapse!r}")
        self.net, self.dtype, self.on_collapse = net, dtype, on_collapse
        self.device = torch.device(resolve_device(device))   # (compile's check: one message for both)
        self.plan = BankPlan(net, dtype=dtype, device=self.device, switching=switching)
        self.num_configs = self.plan.num_configs
        self.first = self.plan.first_maps()
        self.step_cache: dict = {}
        structure = net.validate()
        self.checker = ObservationChecker({n: net.nodes[n].space for n in structure.observed}, dtype=dtype,
                                          inputs={n: net.nodes[n].space for n in structure.inputs})
        self.static_step = None if self.plan.deterministic else self.plan.step_maps(self.plan.configurations,
                                                                                    self.num_configs)
        # (moving latents: the step maps of a short run show whether a parameter of theirs needs gradients)
        needs_grad = _requires_grad(self.first, self.plan.log_prior) or _requires_grad(
            self.static_step if self.static_step is not None else self._step_maps(2))
        if backend is None:
            backend = "numpy" if self.device.type == "cpu" and not needs_grad else "torch"
        if backend not in ("numpy", "torch"):
            raise ModelError(f"backend must be 'numpy' or 'torch', got {backend!r}")
        if backend == "numpy" and (needs_grad or self.device.type != "cpu"):
            raise ModelError("backend='numpy' runs on the CPU without gradients; use backend='torch' for "
                             "device='cuda' or parameters that require grad")
        self.backend, self.ops, self.merge = backend, backend_ops(backend), not needs_grad
        self._numpy_cache: dict = {}
        self._models: dict = {}

    # -- per-length plan ---------------------------------------------------------------
    def as_backend(self, tensor: torch.Tensor):
        if self.backend == "numpy":
            key = id(tensor)
            if key not in self._numpy_cache:
                self._numpy_cache[key] = (tensor, tensor.detach().cpu().double().numpy())
            return self._numpy_cache[key][1]
        return tensor

    def value_groups(self, name: str) -> tuple[list, object]:
        """For each value ``v`` of static latent ``name``, the configurations holding it (index arrays), and
        the index of the one configuration per value when each value has exactly one (else ``None``)."""
        key = ("groups", name)
        if key not in self._numpy_cache:
            values = self.plan.configurations[name].cpu().numpy()
            card = self.net.nodes[name].space.card
            groups = [np.flatnonzero(values == v) for v in range(card)]
            index = np.array([g[0] for g in groups]) if all(len(g) == 1 for g in groups) else None
            if self.backend == "torch":
                groups = [torch.as_tensor(g, device=self.device) for g in groups]
                index = None if index is None else torch.as_tensor(index, device=self.device)
            self._numpy_cache[key] = (groups, index)
        return self._numpy_cache[key]

    def one_hot(self, name: str):
        """``(K, card)`` indicator of each configuration's value of static latent ``name`` (``None``: the
        identity, configuration ``k`` holds value ``k``, so the marginal is the weights themselves)."""
        key = ("one_hot", name)
        if key not in self._numpy_cache:
            card = self.net.nodes[name].space.card
            values = self.plan.configurations[name].long()
            table = torch.nn.functional.one_hot(values, card).to(self.dtype)
            identity = card == len(values) and bool((values == torch.arange(card, device=values.device)).all())
            self._numpy_cache[key] = None if identity else (
                table.cpu().double().numpy() if self.backend == "numpy" else table)
        return self._numpy_cache[key]

    def value_count(self, name: str) -> int:
        """How many values of static latent ``name`` some configuration holds."""
        key = ("count", name)
        if key not in self._numpy_cache:
            self._numpy_cache[key] = len(torch.unique(self.plan.configurations[name]))
        return self._numpy_cache[key]

    def model(self, frames: int) -> tuple[BankModel, dict]:
        """The ``BankModel`` of a ``frames``-long run and each configuration's values ``{name: (T, K)}``.

        Data-independent, so planned once per length (the last few lengths are kept; with
        gradients it is rebuilt every run, since the parameters may have changed).
        """
        if self.merge and frames in self._models:
            return self._models[frames]
        out = self._build_model(frames)
        if self.merge:
            if len(self._models) >= 8:
                self._models.pop(next(iter(self._models)))
            self._models[frames] = out
        return out

    def _step_maps(self, frames: int) -> BlockMaps:
        """The step maps of every mode a ``frames``-long run visits."""
        if self.static_step is not None:
            return self.static_step
        if self.plan.switches is not None:          # every reachable mode, whatever the inputs and the length
            if "switches" not in self.step_cache:
                modes = self.plan.switches.modes
                self.step_cache["switches"] = self.plan.step_maps(modes, next(iter(modes.values())).shape[0])
            return self.step_cache["switches"]
        if frames not in self.step_cache:
            _, _, mode_values = self.plan.trajectories(frames)
            count = next(iter(mode_values.values())).shape[0]
            self.step_cache[frames] = self.plan.step_maps(mode_values, count)
        return self.step_cache[frames]

    def _input_offset(self, inputs: dict, frames: int, start: int = 0, previous: dict | None = None,
                      chosen: np.ndarray | None = None, mode: np.ndarray | None = None):
        """``sum_u A W_u u`` ``(C, B, K, N)`` for frames ``start .. start + C - 1`` (``None``: no inputs).

        ``inputs[name]`` ``(B, C, D_u)`` holds those frames' values; ``previous`` the frame before
        ``start`` (what a ``[t-1]`` input reads); ``chosen`` ``(B, C)`` the joint discrete input value
        of each stream and frame (``None``: no discrete input), which picks the weights' rows; ``mode``
        ``(C, B, K)`` each stream's modes there (input-switched latents; ``None``: the planned path's).
        """
        if not self.plan.inputs:
            return None
        if mode is None:
            mode = self.plan.trajectories(start + frames)[1].cpu().numpy()[start:]
        step = self._step_maps(start + frames)
        einsum = np.einsum if self.backend == "numpy" else torch.einsum
        per_frame = []
        for index in range(frames):
            total = 0.0
            t = start + index
            maps = self.first if t == 0 else step
            rows = mode[index] if t else slice(None)
            subscripts = "kij,bj->bki"
            if chosen is not None:           # rows mode * V + v: (B, K)
                base = mode[index] if t else np.arange(self.num_configs)
                rows = base[None, :] * self.plan.num_input_values + chosen[:, index, None]
                subscripts = "bkij,bj->bki"
            for (name, lag), weight in maps.inputs.items():
                if lag == 0:
                    value = inputs[name][:, index]
                else:
                    value = inputs[name][:, index - 1] if index else previous[name]
                total = total + einsum(subscripts, self.as_backend(weight)[self._index(rows)], value)
            per_frame.append(total)
        # One frame at a time, stacked (a frame no input reaches is zeros): O(T), not a padded copy per frame.
        like = next((x for x in per_frame if not isinstance(x, float)), None)
        if like is None:
            return None
        per_frame = [like * 0 if isinstance(x, float) else x for x in per_frame]
        return np.stack(per_frame) if self.backend == "numpy" else torch.stack(per_frame)

    def _build_model(self, frames: int) -> tuple[BankModel, dict]:
        if not self.merge:
            # Parameters that need gradients: plan the maps afresh, so every run has its own
            # autograd graph (and sees parameters an optimiser has changed since).
            self.first = self.plan.first_maps()
            self.plan.log_prior = self.plan.prior(self.net.validate())
            if not self.plan.deterministic:
                self.static_step = self.plan.step_maps(self.plan.configurations, self.num_configs)
            self.step_cache.clear()
        if self.plan.switches is not None:    # each stream's paths, and so its classes, come with its inputs
            return InputTemplate(None, None, None, self._step_maps(frames)), None
        values, mode, _ = self.plan.trajectories(frames)
        step = self._step_maps(frames)
        mode_np = mode.cpu().numpy()
        class_of = _class_of(self.first, step, mode_np, self.merge, self.plan.num_input_values)
        representative = np.unique(class_of, return_index=True)[1]
        if self.plan.discrete_inputs:     # the maps depend on each stream's inputs: built per run (_input_model)
            return InputTemplate(mode_np, class_of, representative, step), values
        F, f, Q = self.as_backend(step.transition), self.as_backend(step.offset), self.as_backend(step.noise_factor)
        f0, Q0 = self.as_backend(self.first.offset), self.as_backend(self.first.noise_factor)
        rep_mode = mode_np[:, representative]                                        # (T, G)
        if self.backend == "numpy":
            transition = np.concatenate([np.zeros((1, len(representative), *F.shape[1:])), F[rep_mode[1:]]], 0)
            noise = np.concatenate([Q0[representative][None], Q[rep_mode[1:]]], 0)
            offset = np.concatenate([f0[None], f[mode_np[1:]]], 0)[:, None]
        else:
            rep, rep_mode_t, mode_t = (torch.as_tensor(a, device=self.device) for a in
                                       (representative, rep_mode, mode_np))
            transition = torch.cat([torch.zeros(1, len(representative), *F.shape[1:], dtype=F.dtype,
                                                device=self.device), F[rep_mode_t[1:]]], 0)
            noise = torch.cat([Q0[rep].unsqueeze(0), Q[rep_mode_t[1:]]], 0)
            offset = torch.cat([f0.unsqueeze(0), f[mode_t[1:]]], 0).unsqueeze(1)
        repeats = repeated_maps(BankModel(transition, noise, offset, class_of, self.plan.num_observed))
        return BankModel(transition, noise, offset, class_of, self.plan.num_observed, repeats=repeats,
                         first_absent=self.plan.first_absent), values

    def _index(self, index):
        """An index array for the backend's arrays (numpy as is; a tensor on the bank's device for torch)."""
        if self.backend == "numpy" or not isinstance(index, np.ndarray):
            return index
        return torch.as_tensor(index, device=self.device)

    def _input_model(self, template: InputTemplate, chosen: np.ndarray, stream_class: np.ndarray,
                     streams_of_class: np.ndarray, first: bool, mode: np.ndarray | None = None) -> BankModel:
        """The ``BankModel`` of frames whose discrete inputs are ``chosen`` ``(B, C)`` (joint values ``v``).

        ``template.mode`` holds those ``C`` frames' modes (``first``: the first is frame 0). The
        stream classes ``U`` are (input sequence, missing pattern) classes, ``streams_of_class`` one
        stream of each: the covariance half runs per ``(U, G)`` with the maps ``(T, U, G, ...)`` of
        that stream's inputs; the offsets are per stream and configuration ``(T, B, K, N)``. ``mode``
        ``(C, B, K)``: each stream's own modes (input-switched latents), whose classes are found here.
        """
        template_mode, class_of, representative, step = template
        count, configs = self.plan.num_input_values, self.num_configs
        frames = chosen.shape[1]
        ix, cat = self._index, (np.concatenate if self.backend == "numpy" else torch.cat)
        F, f, Q = (self.as_backend(x) for x in (step.transition, step.offset, step.noise_factor))
        chosen_u = chosen[streams_of_class]                                                  # (U, C)
        later = slice(1 if first else 0, frames)
        if mode is None:
            mode_u, mode = template_mode[:, None], template_mode[:, None]                     # (C, 1, K) each
        else:
            mode_u = mode[:, streams_of_class]                                                # (C, U, K)
        step_rows = mode_u[later] * count + chosen_u.T[later][:, :, None]                      # (C', U, K)
        if class_of is None:
            class_of, representative = self._path_classes(step_rows, chosen_u, first)
        rows = step_rows[:, :, representative]                                                 # (C', U, G)
        offset_rows = mode[later] * count + chosen.T[later][:, :, None]                        # (C', B, K)
        transition, noise, offset = [F[ix(rows)]], [Q[ix(rows)]], [f[ix(offset_rows)]]
        if first:
            f0, Q0 = self.as_backend(self.first.offset), self.as_backend(self.first.noise_factor)
            rows0 = representative[None, :] * count + chosen_u[:, :1]                          # (U, G)
            zeros = self.ops.zeros((1, *rows0.shape, *F.shape[1:]), F)
            transition.insert(0, zeros)
            noise.insert(0, Q0[ix(rows0)][None])
            offset.insert(0, f0[ix(np.arange(configs)[None, :] * count + chosen[:, :1])][None])
        transition, noise, offset = (x[0] if len(x) == 1 else cat(x) for x in (transition, noise, offset))
        first_absent = self.plan.first_absent if first else None
        repeats = repeated_maps(BankModel(transition, noise, offset, class_of, self.plan.num_observed))
        return BankModel(transition, noise, offset, class_of, self.plan.num_observed, repeats=repeats,
                         first_absent=first_absent)

    def _path_classes(self, step_rows: np.ndarray, chosen_u: np.ndarray, first: bool) -> tuple:
        """``(class_of (K,), representative (G,))`` of input-switched paths: configurations whose map rows agree
        at every frame for every stream class (and, from frame 0, whose slice-0 noise agrees for the classes'
        first inputs -- by value with ``merge``, else each its own)."""
        configs = self.num_configs
        keys = [step_rows.reshape(-1, configs)]
        if first:
            if self.merge:
                rows0 = np.arange(configs)[:, None] * self.plan.num_input_values + chosen_u[:, 0][None, :]
                noise0 = self.first.noise_factor.detach().cpu()[torch.as_tensor(rows0)].flatten(1).numpy()
                keys.append(np.unique(noise0, axis=0, return_inverse=True)[1].reshape(1, -1))
            else:
                keys.append(np.arange(configs).reshape(1, -1))
        _, representative, class_of = np.unique(np.concatenate(keys, 0).T, axis=0, return_index=True,
                                                return_inverse=True)
        return class_of.reshape(-1), representative

    def _stream_classes(self, mask: np.ndarray, chosen: np.ndarray | None):
        """``(patterns (U, T, d), stream_class (B,), one stream per class (U,))``: classes of missing pattern,
        and of discrete input sequence when there is one (the maps differ with it)."""
        if chosen is None:
            patterns, stream_class = pattern_classes(mask)
            return patterns, stream_class, None
        streams = mask.shape[0]
        key = np.concatenate([mask.reshape(streams, -1).astype(np.int64), chosen], 1)
        _, first, stream_class = np.unique(key, axis=0, return_index=True, return_inverse=True)
        return mask[first], stream_class.reshape(-1), first

    # -- observations -------------------------------------------------------------------
    def observation_arrays(self, observations: dict):
        """``(z (T, B, d), present (B, T, d) bool, discrete {name: (values, present)}, inputs {name: (B, T, D_u)},
        B, squeeze, T)``."""
        values, present, streams, squeeze, frames = self.checker.sequence(observations)
        parts, masks = [], []
        for name in self.plan.observed_layout:
            parts.append(values[name])
            masks.append(present[name])                     # per component: a partial frame conditions on the rest
        z = torch.cat(parts, -1).transpose(0, 1) if parts else torch.zeros(frames, streams, 0, dtype=self.dtype)
        mask = torch.cat(masks, -1).cpu().numpy() if masks else np.zeros((streams, frames, 0), dtype=bool)
        if frames and self.plan.first_missing.any():
            mask[:, 0, self.plan.first_missing] = False
        z = z.cpu().double().numpy() if self.backend == "numpy" else z.to(device=self.device, dtype=self.dtype)
        discrete = {n: (values[n], present[n]) for n in self.plan.observed_discrete}
        inputs = {n: (values[n].cpu().double().numpy() if self.backend == "numpy" else
                      values[n].to(device=self.device, dtype=self.dtype)) for n in self.plan.inputs}
        inputs.update({n: values[n].cpu().numpy() for n in self.plan.discrete_inputs + self.plan.observed_reads +
                       self.plan.prior_inputs + self.plan.switch_inputs})
        return z, mask, discrete, inputs, streams, squeeze, frames

    def _log_prior(self, inputs: dict):
        """``log p(k)`` ``(K,)``, or each stream's ``(B, K)`` where a slice-0 discrete latent reads an input
        (``BankPlan.prior_inputs``: its row picked by the stream's frame-0 value)."""
        log_prior = self.as_backend(self.plan.log_prior)
        if not self.plan.prior_inputs:
            return log_prior
        return log_prior[self._index(self.plan.prior_index(inputs))]

    def _discrete_log_likelihood(self, discrete: dict, values: dict, frames: int, first: bool = True,
                                 inputs: dict | None = None, previous: dict | None = None):
        """``log p(o_t | configuration)`` ``(T, B, K)`` of observed discrete nodes (``None`` when there are none);
        ``first=False``: the frames are slices ``t >= 1`` (an online step). A discrete input parent reads each
        stream's value, ``inputs[name]`` ``(B, T)``; read at ``[t-1]``, the frame before (``previous[name]``
        ``(B,)`` before the first of these frames)."""
        def input_value(ref, t):
            if not ref.lag:
                value = inputs[ref.name][:, t]
            else:
                value = inputs[ref.name][:, t - 1] if t else previous[ref.name]
            return torch.as_tensor(value, device=self.device).unsqueeze(-1)

        total = None
        for name, (observed, present) in discrete.items():
            node = self.net.nodes[name]
            terms = []
            for t in range(frames):
                cpd = (node.slice0_cpd() if t == 0 and first else node.step_cpd()).cast(self.dtype, self.device)
                parents = [input_value(r, t) if r.name in self.plan.observed_reads       # (B, 1)
                           else _per_stream(values[r.name][t]) for r in cpd.parents]      # (1|B, K)
                value = observed[:, t].to(self.device).unsqueeze(-1)
                shape = torch.broadcast_shapes(value.shape, *(p.shape for p in parents))        # (B, K)
                # (a missing value is skipped: log p at its zero-fill may be -inf, whose masked gradient is NaN)
                terms.append(seen_log_prob(cpd, value, parents, present[:, t].to(self.device), shape).to(self.dtype))
            term = torch.stack(terms)
            total = term if total is None else total + term
        if total is not None and self.backend == "numpy":
            total = total.detach().cpu().double().numpy()
        return total

    # -- filtering ------------------------------------------------------------------
    def _prepare(self, observations: dict):
        """``(model, values, z, patterns, stream_class, extra log-likelihood or None, squeeze, log prior)`` of a
        run."""
        z, mask, discrete, inputs, streams, squeeze, frames = self.observation_arrays(observations)
        model, values = self.model(frames)
        chosen = self.plan.input_index(inputs)                        # (B, T) joint discrete input, or None
        key, mode = chosen, None
        if self.plan.switches is not None:      # each stream's paths: (T, B, K) states, by its switching inputs
            path, switch = self.plan.switch_paths(inputs)
            mode, values = self.plan.switches.mode_of_state[path], self.plan.path_values(path)
            chosen = np.zeros((streams, frames), dtype=np.int64) if chosen is None else chosen
            key = np.concatenate([chosen, switch], 1)
        patterns, stream_class, streams_of_class = self._stream_classes(mask, key)
        if chosen is not None:
            model = self._input_model(model, chosen, stream_class, streams_of_class, first=True, mode=mode)
        extra_offset = self._input_offset(inputs, frames, chosen=chosen, mode=mode)
        if extra_offset is not None:
            model = with_offset(model, model.offset + extra_offset)
        extra = self._discrete_log_likelihood(discrete, values, frames, inputs=inputs)
        return model, values, z, patterns, stream_class, extra, squeeze, self._log_prior(inputs)

    def _cumulate(self, log_likelihood, running):
        """``log p(k, obs_0:t)`` ``(C, B, K)``: added frame by frame to ``running``, as ``step`` does (same bits)."""
        if log_likelihood.shape[0] == 1:
            return running + log_likelihood
        if self.backend == "numpy":
            total = np.concatenate([np.broadcast_to(running, log_likelihood.shape[1:])[None], log_likelihood])
            return np.cumsum(total, 0)[1:]
        total = torch.cat([running.expand(log_likelihood.shape[1:]).unsqueeze(0), log_likelihood])
        return torch.cumsum(total, 0)[1:]

    def filter(self, observations: dict):
        """The raw bank with every frame's means: ``(BankFiltered, log_joint (T, B, K), values, model, squeeze)``."""
        return self._filtered(observations)[:5]

    def _filtered(self, observations: dict):
        """``filter``'s tuple and the run's log prior (``(K,)``, or ``(B, K)`` with ``BankPlan.prior_inputs``)."""
        model, values, z, patterns, stream_class, extra, squeeze, log_prior = self._prepare(observations)
        filtered = bank_filter(model, z, patterns, stream_class, backend=self.backend)
        log_likelihood = filtered.log_likelihood if extra is None else filtered.log_likelihood + extra
        log_joint = self._cumulate(log_likelihood, log_prior)
        return filtered, log_joint, values, model, squeeze, log_prior

    def run(self, observations: dict, progress: bool = False) -> FilterResult:
        """Filtering marginals ``p(n_t | obs_0:t)``, moments and the exact log-evidence.

        Shapes: ``observations[name]`` ``(T, D)`` or ``(B, T, D)`` (``NaN`` components missing);
        the result as ``FilterResult``. Runs a block of frames at a time (``bank_blocks``).
        """
        model, values, z, patterns, stream_class, extra, squeeze, log_prior = self._prepare(observations)
        gains = bank_gains(model, patterns, self.ops)
        readouts = Readouts(self, stream_class, model.class_of, values)
        running, joints, cumulatives = log_prior, [], []
        for block in bank_blocks(model, gains, z, patterns, stream_class, self.ops):
            log_likelihood = block.log_likelihood
            if extra is not None:
                log_likelihood = log_likelihood + extra[block.start:block.stop]
            log_joint = self._cumulate(log_likelihood, running)
            running = log_joint[-1]
            weights, cumulative = normalise(self, log_joint)
            readouts.add(block.start, block.stop, weights, block.mean, gains.cov[block.start:block.stop])
            joints.append(log_joint)
            cumulatives.append(cumulative)
        cat = np.concatenate if self.backend == "numpy" else torch.cat
        log_joint = joints[0] if len(joints) == 1 else cat(joints)
        cumulative = cumulatives[0] if len(cumulatives) == 1 else cat(cumulatives)
        return package(self, readouts, log_joint, cumulative, squeeze, self.method, log_prior)

    def smooth(self, observations: dict, lag: int | None = None) -> FilterResult:
        """Smoothing marginals ``p(n_t | obs_0:T-1)`` and moments (RTS per configuration, mixed by the final
        posterior ``p(k | obs_0:T-1)``, the same at every frame); the same log-evidence as ``run``.

        ``lag=L``: fixed-lag smoothing ``p(n_t | obs_0:t+L)``, exact (``smoothing.fixed_lag_by_masking``: frame
        ``t`` smoothed with the observations after ``t + L`` missing, every frame's window one more stream).
        """
        if lag is not None:
            inputs = {n for n, node in self.checker.nodes.items() if node.input}
            return fixed_lag_by_masking(self.smooth, observations, self.checker.sequence(observations), inputs, lag,
                                        self.method)
        filtered, log_joint, values, model, squeeze, log_prior = self._filtered(observations)
        weights, cumulative = normalise(self, log_joint)
        final = weights[-1:]
        final = np.broadcast_to(final, weights.shape) if self.backend == "numpy" else final.expand_as(weights)
        mean, cov = rts(self, filtered, model)
        readouts = Readouts(self, filtered.stream_class, model.class_of, values)
        readouts.add(0, weights.shape[0], final, mean, cov)
        return package(self, readouts, log_joint, cumulative, squeeze, f"{self.method}_smoothed", log_prior)

    # -- online ---------------------------------------------------------------------
    def init(self, streams: int | None = None, seed: int | None = None) -> BankState:
        """The state before frame 0 (``streams`` inferred from the first frame when ``None``; ``seed`` unused)."""
        return BankState(t=0, streams=streams, squeeze=True, means=None, factor=None, log_joint=None,
                         log_evidence=None, summary={})

    def _frame_model(self, t: int) -> tuple[BankModel, dict]:
        """The one-frame ``BankModel`` of frame ``t`` and the configurations' values there."""
        if self.plan.deterministic:
            model, values = self.model(t + 1)      # the path to frame t (cached per length)
            index = t
        else:
            model, values = self.model(2)
            index = min(t, 1)
        part = slice(index, index + 1)
        if self.plan.switches is not None:       # the paths come with each stream's inputs (``step``)
            return model, values
        if isinstance(model, InputTemplate):
            one = InputTemplate(model.mode[part], model.class_of, model.representative, model.step)
            return one, {n: v[part] for n, v in values.items()}
        one = BankModel(model.transition[part], model.noise_factor[part], model.offset[part], model.class_of,
                        model.num_observed, first_absent=model.first_absent)
        return one, {n: v[part] for n, v in values.items()}

    def step(self, state: BankState, frame: dict) -> BankState:
        """Filter one frame ``{name: value}`` (``(D,)`` or ``(B, D)``); the same numbers as ``run``.

        The state carries each stream's Cholesky factors, so streams with different missing
        patterns stay exact; it pickles (tensors and numbers only).
        """
        checked, streams, squeeze = self.checker.frame(frame, state.streams)
        t = state.t
        model, values = self._frame_model(t)
        parts = [checked[n][0].reshape(streams, -1) for n in self.plan.observed_layout]
        masks = [checked[n][1].reshape(streams, -1).expand(streams, parts[i].shape[-1])
                 for i, n in enumerate(self.plan.observed_layout)]
        z = torch.cat(parts, -1).unsqueeze(0)                                              # (1, B, d)
        mask = torch.cat(masks, -1).cpu().numpy()[:, None, :]                             # (B, 1, d)
        if t == 0 and self.plan.first_missing.any():
            mask[:, 0, self.plan.first_missing] = False
        z = z.cpu().double().numpy() if self.backend == "numpy" else z.to(device=self.device, dtype=self.dtype)
        inputs = {n: (checked[n][0].reshape(streams, 1, -1).cpu().double().numpy() if self.backend == "numpy" else
                      checked[n][0].reshape(streams, 1, -1).to(device=self.device, dtype=self.dtype))
                  for n in self.plan.inputs}
        inputs.update({n: checked[n][0].reshape(streams, 1).cpu().numpy() for n in
                       self.plan.discrete_inputs + self.plan.observed_reads + self.plan.prior_inputs +
                       self.plan.switch_inputs})
        chosen = self.plan.input_index(inputs, previous=None if t == 0 else state.previous_inputs)
        classes = np.arange(streams)
        path = mode = None
        if self.plan.switches is not None:           # each configuration's successor under this frame's inputs
            switches = self.plan.switches
            switch = switch_index(switches, inputs, previous=state.previous_inputs)
            path = step_path(switches, None if t == 0 else state.path, switch, streams)         # (B, K)
            mode = switches.mode_of_state[path][None]                                         # (1, B, K)
            values = {n: v[None] for n, v in self.plan.path_values(path).items()}
            chosen = np.zeros((streams, 1), dtype=np.int64) if chosen is None else chosen
            # One covariance class per configuration: the carried factors stay aligned from frame to frame.
            each = np.arange(self.num_configs)
            model = InputTemplate(None, each, each, model.step)
        if chosen is not None:                       # each stream its own class: its inputs pick its maps
            model = self._input_model(model, chosen, classes, classes, first=(t == 0), mode=mode)
        extra_offset = self._input_offset(inputs, 1, start=t, previous=state.previous_inputs, chosen=chosen,
                                          mode=mode)
        if extra_offset is not None:
            model = with_offset(model, model.offset + extra_offset)
        steady = chosen is None and state.steady and t >= 2 and bool((mask == state.previous_mask).all()) and (
            not self.plan.deterministic or bool(model.repeats is not None and model.repeats[0]))
        if steady:
            gains = state.gains                        # at the fixed point, as run() reuses it
        else:
            gains = bank_gains(model, mask, self.ops, initial=state.factor)
        factor = gains.factor if gains.factor is not None else self.ops.cholesky(gains.cov[-1])
        if not steady and state.factor is not None and t >= 2 and bool((mask == state.previous_mask).all()):
            steady = self.ops.max_abs(factor - state.factor) <= 1e-15 * self.ops.max_abs(factor)
        block = next(bank_blocks(model, gains, z, mask, classes, self.ops, last=state.means))
        log_likelihood = block.log_likelihood[0]
        discrete = {n: (checked[n][0].unsqueeze(1), checked[n][1].unsqueeze(1)) for n in self.plan.observed_discrete}
        extra = self._discrete_log_likelihood(discrete, values, 1, first=(t == 0), inputs=inputs,
                                              previous=state.previous_inputs)
        if extra is not None:
            log_likelihood = log_likelihood + extra[0]
        before = self._log_prior(inputs) if state.log_joint is None else state.log_joint
        log_joint = before + log_likelihood
        weights, cumulative = normalise(self, log_joint[None])
        readouts = Readouts(self, classes, model.class_of, values)
        readouts.add(0, 1, weights, block.mean, gains.cov)
        marginals, means, covs, _, _ = readouts.finish(first_frame=(t == 0))
        summary = {"marginal": {n: v[:, 0] for n, v in marginals.items()},
                   "mean": {n: v[:, 0] for n, v in means.items()}, "cov": {n: v[:, 0] for n, v in covs.items()}}
        evidence = torch.as_tensor(cumulative[0], device=self.device)
        return BankState(t=t + 1, streams=streams, squeeze=squeeze if state.t == 0 else state.squeeze,
                         means=block.mean[-1], factor=factor, log_joint=log_joint, log_evidence=evidence,
                         summary=summary, steady=bool(steady), previous_mask=mask, gains=gains,
                         previous_inputs={n: v[:, 0] for n, v in inputs.items()},
                         values={n: v[0] for n, v in values.items()}, layout=self.plan.latent_layout,
                         class_of=model.class_of, path=path)

    def __repr__(self) -> str:
        return (f"{type(self).__name__}({self.net.name!r}, configurations={self.num_configs}, "
                f"backend={self.backend!r}, device={str(self.device)!r})")


def _per_stream(values: torch.Tensor) -> torch.Tensor:
    """A frame's configuration values as ``(1|B, K)``: ``(K,)`` (one path for all streams) gets a stream axis."""
    return values if values.dim() == 2 else values.unsqueeze(0)


class BankState(NamedTuple):
    """The online state of a ``KalmanBank`` after ``t`` frames (it pickles).

    ``means`` ``(B, K, n)`` filtered means per configuration, ``factor`` ``(B, G, n, n)`` Cholesky factors of the
    filtered covariances (one class per stream), ``log_joint`` ``(B, K)`` ``log p(k, obs_0:t-1)``,
    ``log_evidence`` ``(B,)``, ``summary`` ``{"marginal"|"mean"|"cov": {name: (B, ...)}}`` at frame ``t - 1``.
    """

    t: int
    streams: int | None
    squeeze: bool
    means: object
    factor: object
    log_joint: object
    log_evidence: object
    summary: dict
    steady: bool = False          # the covariance recursion sits at its fixed point (run() reuses it too)
    previous_mask: object = None  # (B, 1, d) the last frame's presence mask
    gains: object = None          # that frame's BankGains, reused while steady
    previous_inputs: dict | None = None   # {input: (B, D_u)} of the last frame (what [t-1] inputs read)
    values: dict | None = None    # {discrete latent: (K,)} each configuration's value at the last frame
    layout: dict | None = None    # {real latent: slice of the state vector}
    class_of: object = None       # (K,) each configuration's covariance class
    path: object = None           # (B, K) each configuration's state (input-switched latents, bank_switches)

    # The readouts every online state shares (inference/readout.py); a NamedTuple cannot take a mixin.
    _squeezed = SummaryReadout._squeezed
    marginal = SummaryReadout.marginal
    mean = SummaryReadout.mean
    cov = SummaryReadout.cov
    @property
    def log_weights(self) -> torch.Tensor:
        """``log p(k | obs_0:t)`` ``(B, K)``: the configurations' posterior, as a filter's log-weights."""
        log_joint = torch.as_tensor(self.log_joint)
        return log_joint - torch.logsumexp(log_joint, -1, keepdim=True)

    @property
    def particles(self) -> Particles:
        """The configurations as never-resampled particles: values ``(B, K)``, Gaussians ``(B, K, n[, n])``."""
        streams, configs = self.log_joint.shape
        values = {n: torch.as_tensor(v).expand(streams, configs) for n, v in (self.values or {}).items()}
        cov = torch.as_tensor(self.gains.cov[-1])[:, torch.as_tensor(self.class_of)]     # (B, K, n, n)
        return Particles(values, (torch.as_tensor(self.means), cov), self.layout)



__all__ = ["BankState", "KalmanBank"]
