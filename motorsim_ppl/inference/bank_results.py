"""Readouts of the Kalman bank: filtering and RTS-smoothed results in the shared ``FilterResult``.

Filtering: with ``w_tk = p(k | z_0:t)`` (``log_joint`` normalised), a discrete
latent's marginal is ``sum_k w_tk [n_t(k) = v]`` and a real latent's moments are
those of the mixture ``sum_k w_tk N(m_tk, P_tk)``.

Smoothing (Rauch, Tung & Striebel 1965), per configuration::

    J_t  = P_t F_s^T Sigma_ss,t+1^{-1}          (F_s, Sigma_ss of frame t + 1)
    m'_t = m_t + J_t (m'_t+1 - F_s m_t - f_s)
    P'_t = P_t + J_t (P'_t+1 - Sigma_ss,t+1) J_t^T

then mixed by the *final* posterior ``p(k | z_0:T-1)``: a configuration is a whole
discrete path (static, or deterministic from its slice-0 value and the stream's inputs), so its smoothed
probability is the same at every frame -- for a static goal, ``p(i_t | z_0:T-1)``
equals the last filtering posterior at every ``t``.

Shapes as in ``inference/kalman_bank.py``; results are ``(B, T, ...)`` torch tensors
on the bank's device.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from ..errors import InferenceError
from .kalman_bank import apply_classes, logsumexp, per_stream
from .results import FilterResult, LazyTable


def _tensor(array, bank) -> torch.Tensor:
    if isinstance(array, np.ndarray):
        tensor = torch.from_numpy(np.ascontiguousarray(array))
        return tensor if bank.device.type == "cpu" else tensor.to(bank.device)
    return array


def _grouped_sum(weights, labels, groups: int, bank):
    """``out[..., g] = sum_k weights[..., k] [labels_k = g]`` ``(C, B, groups)``, for labels ``(K,)``, ``(C, K)`` or
    ``(C, B, K)`` (each stream's own: input-switched paths).

    A scatter-add rather than a product with a one-hot ``(K, groups)`` table: with thousands of
    configurations and hundreds of groups (a switch-time bank) the table alone is hundreds of MB a frame.
    """
    labels = torch.as_tensor(labels).long()
    if labels.dim() == 1:
        labels = labels.expand(weights.shape[0], -1)
    if labels.dim() == 2:
        labels = labels[:, None, :]
    if bank.backend == "numpy":
        chunks, batch, configs = weights.shape
        labels = labels.cpu().numpy() + groups * np.arange(chunks * batch).reshape(chunks, batch, 1)
        flat = np.bincount(labels.ravel(), weights=weights.ravel(), minlength=chunks * batch * groups)
        return flat.reshape(chunks, batch, groups)
    labels = labels.to(weights.device).expand(weights.shape)
    return torch.zeros(*weights.shape[:-1], groups, dtype=weights.dtype, device=weights.device).scatter_add_(
        -1, labels, weights)


def _mixture(bank, weights, mean, cov, stream_class, class_of):
    """Moments ``(T, B, n)``, ``(T, B, n, n)`` of ``sum_k w_tk N(m_tk, P_t,class(k))``."""
    total = (weights[..., None, :] @ mean)[..., 0, :]
    covs = cov[:, stream_class] if cov.shape[1] > 1 else cov                         # (T, B|1, G, n, n)
    groups = int(class_of.max()) + 1
    if groups == 1:
        within = covs[:, :, 0] * weights.sum(-1)[..., None, None]                  # one class: P_t shared
    else:
        within = (_grouped_sum(weights, class_of, groups, bank)[..., None, None] * covs).sum(2)
    centred = mean - total[:, :, None]
    spread = (centred * weights[..., None]).swapaxes(-1, -2) @ centred
    return total, within + spread


def _undefined_at_first_frame(array):
    """A copy with frame 0 (axis 1 of ``(B, T, ...)``) set to NaN: the node has no slice-0 value."""
    if isinstance(array, np.ndarray):
        array = array.copy()
        array[:, 0] = math.nan
        return array
    return torch.cat([torch.full_like(array[:, :1], math.nan), array[:, 1:]], 1)


class Readouts:
    """Block-wise accumulation of a run's readouts (frames ``start:stop`` at a time)."""

    def __init__(self, bank, stream_class, class_of, values):
        self.bank, self.stream_class, self.class_of, self.values = bank, stream_class, class_of, values
        self.marginals = {name: [] for name in bank.plan.discrete}
        self.moments: list = []
        self.weights: list = []

    def add(self, start: int, stop: int, weights, mean, cov):
        """Frames ``start:stop``: ``weights`` ``(C, B, K)``, ``mean`` ``(C, B, K, n)``, ``cov`` ``(C, U, G, n, n)``."""
        bank, plan = self.bank, self.bank.plan
        for name in plan.discrete:
            card = bank.net.nodes[name].space.card
            if name in plan.deterministic:
                self.marginals[name].append(_grouped_sum(weights, self.values[name][start:stop], card, bank))
            else:
                identity = bank.one_hot(name) is None
                self.marginals[name].append(weights if identity else _grouped_sum(
                    weights, plan.configurations[name], card, bank))
        if plan.num_latent:
            self.moments.append(_mixture(bank, weights, mean, cov, self.stream_class, self.class_of))
        self.weights.append((weights * weights).sum(-1))

    def finish(self, first_frame: bool = True):
        """``(marginals, means, covs, active, sum of squared weights (B, T))`` as ``(B, T, ...)``;
        ``first_frame``: the blocks start at frame 0 (where nodes without a slice-0 value read NaN)."""
        bank, plan = self.bank, self.bank.plan
        cat = np.concatenate if bank.backend == "numpy" else torch.cat
        frames = sum(w.shape[0] for w in self.weights)
        marginals, active = {}, {}
        for name, parts in self.marginals.items():
            marginals[name] = _tensor(cat(parts).swapaxes(0, 1), bank)
            if name in plan.deterministic and self.values[name].dim() == 3:      # (T, B, K): per stream
                ordered = torch.sort(self.values[name], -1).values
                count = (ordered[..., 1:] != ordered[..., :-1]).sum(-1).T + 1                 # (B, T)
            elif name in plan.deterministic:
                count = torch.tensor([len(torch.unique(self.values[name][t])) for t in range(frames)])
            else:
                count = torch.full((frames,), bank.value_count(name))
            active[name] = count.to(bank.device).expand(marginals[name].shape[0], -1)
        means, covs = {}, {}
        if self.moments:
            total = cat([m[0] for m in self.moments]).swapaxes(0, 1)
            spread = cat([m[1] for m in self.moments]).swapaxes(0, 1)
            for name, part in plan.latent_layout.items():
                node_mean, node_cov = total[..., part], spread[..., part, part]
                if first_frame and name not in plan.first_nodes:
                    node_mean, node_cov = _undefined_at_first_frame(node_mean), _undefined_at_first_frame(node_cov)
                means[name], covs[name] = _tensor(node_mean, bank), _tensor(node_cov, bank)
        return marginals, means, covs, active, cat(self.weights).swapaxes(0, 1)


class EvidenceByValue(LazyTable):
    """``{name: (B, T, card)}`` cumulative ``log p(z_0:t | name = v)`` for static discrete latents, computed
    when first read (a run over many configurations need not pay for it).

    The other discrete latents are marginalised under their prior given ``name = v``:
    ``log sum_{k: n(k)=v} p(k) p(z | k) - log p(n = v)``; values the prior rules out read ``-inf``.
    Each value's configurations are summed with their own max shift (a group far below the
    best one still gets its finite evidence).
    """

    def __init__(self, bank, log_joint, log_prior=None):
        super().__init__()
        self.bank, self.log_joint, self.log_prior = bank, log_joint, log_prior
        self.names = tuple(n for n in bank.plan.discrete if n not in bank.plan.deterministic)

    def _compute(self, name):
        bank, log_joint = self.bank, self.log_joint
        # (K,), or each stream's (B, K) where the prior reads an input (``BankPlan.prior_inputs``)
        log_prior = bank.as_backend(bank.plan.log_prior) if self.log_prior is None else self.log_prior
        groups, index = bank.value_groups(name)
        # (-inf - -inf where a stream's prior rules a value out: NaN, replaced by -inf below)
        with np.errstate(invalid="ignore"):
            if index is not None:                         # one configuration per value: a permutation
                prior = log_prior[..., index]
                value = log_joint[..., index] - prior
            else:
                columns, priors = [], []
                for group in groups:
                    if len(group) == 0:
                        columns.append(log_joint[..., 0] * 0 - math.inf)
                        priors.append(log_prior[..., 0] * 0 - math.inf)
                        continue
                    priors.append(logsumexp(log_prior[..., group], -1, bank.ops))
                    columns.append(logsumexp(log_joint[..., group], -1, bank.ops) - priors[-1])
                value, prior = bank.ops.stack(columns, -1), bank.ops.stack(priors, -1)
        if log_prior.ndim > 1:                        # a value a stream's prior rules out: -inf, not -inf - -inf
            value = _ruled_out(value, prior, bank)
        return _tensor(value, bank).transpose(0, 1)


def _ruled_out(value, prior, bank):
    """``value`` with ``-inf`` where ``prior`` is ``-inf`` (broadcast over the leading frames)."""
    if bank.backend == "numpy":
        return np.where(np.isfinite(prior), value, -np.inf)
    return torch.where(torch.isfinite(prior), value, torch.full_like(value, -math.inf))


def check_collapse(log_evidence):
    """``InferenceError`` naming the first frame whose evidence no configuration explains (``(T, B)``)."""
    array = log_evidence.detach().cpu().numpy() if isinstance(log_evidence, torch.Tensor) else log_evidence
    bad = ~np.isfinite(array)
    if bad.any():
        frame, stream = (int(i) for i in np.argwhere(bad)[0])
        raise InferenceError(f"frame {frame}: no configuration of the Kalman bank explains the observation of "
                             f"stream {stream}; check the observation at frame {frame} or use "
                             f"on_collapse='continue' for -inf log-evidence")


def normalise(bank, log_joint):
    """``(weights (C, B, K), cumulative log-evidence (C, B))``; a frame nothing explains raises or reads ``-inf``.

    The weights are divided by their sum, not ``exp(log_joint - log_evidence)``: with log-densities of
    ``1e20`` (hostile data at tiny noise) the latter loses every digit of the normaliser.
    """
    numpy = bank.backend == "numpy"
    top = log_joint.max(-1, keepdims=True) if numpy else log_joint.max(-1, keepdim=True).values
    finite = np.isfinite(top) if numpy else torch.isfinite(top)
    if not bool(finite.all()):
        if bank.on_collapse == "raise":
            check_collapse(top[..., 0])
        top = np.where(finite, top, 0.0) if numpy else torch.where(finite, top, torch.zeros_like(top))
    scaled = np.exp(log_joint - top) if numpy else torch.exp(log_joint - top)
    total = scaled.sum(-1, keepdims=True) if numpy else scaled.sum(-1, keepdim=True)
    if numpy:
        with np.errstate(divide="ignore", invalid="ignore"):
            weights = np.where(total > 0, scaled / total, 1.0 / scaled.shape[-1])
            cumulative = (np.log(total) + np.where(finite, top, -np.inf))[..., 0]
    else:
        weights = torch.where(total > 0, scaled / total, torch.full_like(scaled, 1.0 / scaled.shape[-1]))
        cumulative = (torch.log(total) + torch.where(finite, top, torch.full_like(top, -math.inf)))[..., 0]
    return weights, cumulative


def package(bank, readouts: Readouts, log_joint, cumulative, squeeze: bool, method: str,
            log_prior=None) -> FilterResult:
    """The ``FilterResult`` of a run: ``log_joint`` ``(T, B, K)``, ``cumulative`` log-evidence ``(T, B)``,
    ``log_prior`` the run's ``(K,)`` or ``(B, K)`` (``None``: ``bank.plan.log_prior``)."""
    marginals, means, covs, active, squares = readouts.finish()
    cumulative = cumulative.swapaxes(0, 1)                                              # (B, T)
    increments = cumulative * 1.0
    increments[:, 1:] = cumulative[:, 1:] - cumulative[:, :-1]
    ess = 1.0 / squares if method == "kalman_bank" else cumulative * math.nan
    cumulative, increments, ess = (_tensor(a, bank) for a in (cumulative, increments, ess))
    return FilterResult(marginals=marginals, means=means, covs=covs, active=active,
                        log_evidence_increments=increments, ess_trace=ess,
                        resampled_trace=torch.zeros(cumulative.shape, dtype=torch.bool, device=bank.device),
                        squeeze=squeeze, method=method, log_evidence_total=cumulative[:, -1].clone(),
                        log_evidence_by_value=EvidenceByValue(bank, log_joint, log_prior))


def rts(bank, filtered, model):
    """Smoothed means ``(T, B, K, n)`` and covariances ``(T, U, G, n, n)`` per configuration."""
    ops, d = bank.ops, model.num_observed
    mean, cov, predicted = filtered.mean, filtered.cov, filtered.predicted_cov
    frames = mean.shape[0]
    if frames == 1:
        return mean, cov
    transition = per_stream(model.transition)[1:][..., d:, :]                          # (T-1, U|1, G, n, n)
    # J_t^T = Sigma_ss,t+1^{-1} F_s P_t; a singular Sigma (a deterministic node) takes the pseudo-inverse.
    right = transition @ cov[:-1]
    if bank.backend == "numpy":
        try:
            gain = np.linalg.solve(predicted[1:], right).swapaxes(-1, -2)            # (T-1, U, G, n, n)
        except np.linalg.LinAlgError:
            gain = (np.linalg.pinv(predicted[1:], hermitian=True) @ right).swapaxes(-1, -2)
    else:
        solved, info = torch.linalg.solve_ex(predicted[1:], right)
        if bool((info > 0).any()):
            solved = torch.linalg.pinv(predicted[1:], hermitian=True) @ right
        gain = solved.swapaxes(-1, -2)
    stream_class, class_of = filtered.stream_class, model.class_of
    ahead = apply_classes(transition, mean[:-1], stream_class, class_of) + model.offset[1:][..., d:]
    drive = mean[:-1] - apply_classes(gain, ahead, stream_class, class_of)
    smoothed_mean, smoothed_cov = [mean[-1]], [cov[-1]]
    for t in range(frames - 2, -1, -1):
        later = apply_classes(gain[t:t + 1], smoothed_mean[-1][None], stream_class, class_of)[0]
        smoothed_mean.append(later + drive[t])
        change = smoothed_cov[-1] - predicted[t + 1]
        now_cov = cov[t] + gain[t] @ change @ gain[t].swapaxes(-1, -2)
        smoothed_cov.append(0.5 * (now_cov + now_cov.swapaxes(-1, -2)))
    return ops.stack(smoothed_mean[::-1]), ops.stack(smoothed_cov[::-1])


__all__ = ["EvidenceByValue", "Readouts", "check_collapse", "normalise", "package", "rts"]
