"""Particle smoothing by genealogy tracking (Kitagawa 1996; Doucet & Johansen 2011, §4.1).

Every particle the filter returns at frame ``t`` descends from one reweighted
particle of frame ``t`` (``info["ancestors"]``, the engine's public hook) and,
through propagation, from one particle of frame ``t - 1``. Following those lines
back from the last frame gives ``P`` weighted *paths* ``x^p_{0:T-1}``, and

    p(n_t = k | obs_0:T-1) ~= sum_p w^p_{T-1} 1[n^p_t = k]

is a consistent estimate of the smoothing marginal (the weighted paths target the
joint smoothing distribution). For a node that persists (a static goal), every
path keeps its value, so the smoothed marginal at every frame *is* the final
filtering marginal -- what exact smoothing says too.

With ``lag = L`` the estimate at frame ``t`` uses the weights and lines of frame
``min(t + L, T - 1)`` (fixed-lag smoothing, ``p(n_t | obs_0:t+L)``): fewer frames to
walk back, so fewer lines merge, at the price of ignoring evidence after ``t + L``.

Cost: the filter's own run, plus storing each frame's particle values of the
summarised nodes and its ancestors (memory ``O(T P)`` per node) and one gather per
frame per node walked back: ``O(T P)`` for the full genealogy, ``O(T L P)`` with a lag.
Its weakness is *path degeneracy*: after many resampling steps all paths share a few
early ancestors, so the early frames' estimate rests on ``lineages[t]`` distinct
particles (returned in ``extras["lineages"]``; compare with ``P``). Forward-filtering
backward-smoothing (FFBSm) avoids it at ``O(T P^2)`` with the transition density;
this module does not implement it.

Shapes: values ``(B, P, *E)``, ancestors ``(B, P)`` long, log-weights ``(B, P)`` float64;
smoothed marginals ``(B, T, K)``, means ``(B, T, D)``, covariances ``(B, T, D, D)``.
"""
from __future__ import annotations

import math
from dataclasses import replace

import torch

from ..errors import ModelError
from .results import FilterResult, distinct


def line_indices(ancestors: list, end: int, steps: int, num_particles: int, streams: int) -> list:
    """Indices ``(B, P)`` of the ancestors at frames ``end, end - 1, ..., end - steps`` of the particles at ``end``.

    ``ancestors[t]`` maps the particles returned at frame ``t`` to the particles of frame ``t`` before
    resampling, which were propagated (same index) from the particles returned at frame ``t - 1``.
    """
    index = torch.arange(num_particles).expand(streams, num_particles)
    out = [index]
    for t in range(end, end - steps, -1):
        index = torch.gather(ancestors[t], 1, index)
        out.append(index)
    return out


def _take(value: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    shaped = index.reshape(*index.shape, *([1] * (value.dim() - 2))).expand(*index.shape, *value.shape[2:])
    return torch.gather(value, 1, shaped)


def _summaries(values: dict, weights: torch.Tensor, cards: dict, dims: dict) -> tuple[dict, dict, dict]:
    """Weighted marginal ``(B, K)`` / mean ``(B, D)`` / covariance ``(B, D, D)`` of one frame's path values."""
    marginals, means, covs = {}, {}, {}
    streams = weights.shape[0]
    for name, card in cards.items():
        if name in values:
            marginals[name] = torch.zeros(streams, card, dtype=torch.float64).scatter_add_(
                1, values[name].long(), weights)
    for name in dims:
        if name in values:
            value = values[name].double()
            mean = (weights.unsqueeze(-1) * value).sum(1)
            centred = value - mean.unsqueeze(1)
            means[name] = mean
            covs[name] = torch.bmm((weights.unsqueeze(-1) * centred).transpose(1, 2), centred)
    return marginals, means, covs


def genealogy_smooth(engine, observations: dict, lag: int | None = None, progress: bool = False,
                     method: str = "smc") -> FilterResult:
    """Run ``engine`` (an ``SMCEngine``) over ``observations`` and return smoothed marginals by genealogy.

    ``lag``: ``None`` for the full genealogy (``p(n_t | obs_0:T-1)``), or ``L >= 0`` for fixed-lag
    smoothing ``p(n_t | obs_0:t+L)`` (``L = 0`` gives back the filter). The result has the filter's
    log-evidence, ESS and diagnostics; ``method`` (the filter's name, ``"smc"``) gains ``"_smoothed"``;
    ``extras["lineages"]`` ``(B, T)`` counts the distinct frame-``t`` particles the final paths pass through.
    """
    if lag is not None and (not isinstance(lag, int) or isinstance(lag, bool) or lag < 0):
        raise ModelError(f"lag must be None (the whole sequence) or a non-negative integer, got {lag!r}")
    program = engine.program
    cards, dims = dict(program.discrete_cards), dict(program.real_dims)
    frames, streams, squeeze, num_frames = program.split_frames(observations)
    state = engine.init(streams)
    steps = range(num_frames)
    if progress:
        from tqdm.auto import tqdm

        steps = tqdm(steps, desc="smc smoothing", unit="frame")
    history, values, ancestors, log_weights = [], [], [], []
    for t in steps:
        state = engine.step(state, frames(t))
        if "ancestors" not in state.info:
            raise ModelError("this engine does not report ancestors (info['ancestors']), which genealogy "
                             "smoothing follows; use the per-node engine (msp.compile_reference(net, ...))")
        hosts = state.info.get("novelty_ancestors")
        step_ancestors = state.info["ancestors"]
        ancestors.append(step_ancestors if hosts is None else torch.gather(hosts, 1, step_ancestors))
        values.append({n: v for n, v in state.particles.values.items() if n in cards or n in dims})
        log_weights.append(state.log_weights)
        history.append(replace(state, particles=None))
    result = FilterResult.from_history(history, squeeze=squeeze, method=method)
    num = engine.num_particles
    per_frame: list = [None] * num_frames
    lineages = torch.zeros(streams, num_frames, dtype=torch.long)
    if lag is None:   # one backward walk from the last frame serves every frame
        walks = [(num_frames - 1, line_indices(ancestors, num_frames - 1, num_frames - 1, num, streams))]
        pairs = [(t, 0, num_frames - 1 - t) for t in range(num_frames)]
    else:             # frame t from the lines of frame min(t + lag, T - 1)
        walks = [(min(t + lag, num_frames - 1), None) for t in range(num_frames)]
        pairs = [(t, t, min(t + lag, num_frames - 1) - t) for t in range(num_frames)]
    for t, walk, back in pairs:
        end, indices = walks[walk]
        if indices is None:
            indices = line_indices(ancestors, end, back, num, streams)
        index = indices[back]
        per_frame[t] = _summaries({n: _take(v, index) for n, v in values[t].items()}, torch.exp(log_weights[end]),
                                  cards, dims)
        lineages[:, t] = distinct(index)
    result.marginals = _stacked([p[0] for p in per_frame], cards, (streams,), lambda k: (k,))
    result.means = _stacked([p[1] for p in per_frame], dims, (streams,), lambda d: (d,))
    result.covs = _stacked([p[2] for p in per_frame], dims, (streams,), lambda d: (d, d))
    result.active = {n: (m > 0).sum(-1) for n, m in result.marginals.items()}
    result.method = f"{method}_smoothed" if lag is None else f"{method}_fixed_lag_{lag}_smoothed"
    result.extras["lineages"] = lineages
    return result


def _stacked(frames: list, sizes: dict, lead: tuple, event) -> dict:
    out = {}
    for name, size in sizes.items():
        if not any(name in f for f in frames):
            continue
        filler = torch.full((*lead, *event(size)), math.nan, dtype=torch.float64)
        out[name] = torch.stack([f.get(name, filler) for f in frames], 1)
    return out


def fixed_lag_by_masking(smooth, observations: dict, checked: tuple, inputs, lag: int | None,
                         method: str, stream_budget: int = 1 << 18) -> FilterResult:
    """An exact engine's fixed-lag smoothing ``p(n_t | obs_0:t+L)`` from its own whole-sequence smoother.

    ``smooth(observations) -> FilterResult`` gives ``p(n_t | obs_0:T-1)`` exactly (forward-backward, RTS). A
    frame without observations carries no evidence, so frame ``t``'s fixed-lag marginal is the whole-sequence
    smoother's at ``t`` with every observation after ``t + L`` made missing. Those masked copies, one per frame
    whose window ends before the last frame, run as extra streams of one batched ``smooth`` call (in chunks of at
    most ``stream_budget`` stream-frames), so the cost is that of smoothing ``T - 1 - L`` more streams: exact, with
    none of genealogy smoothing's path degeneracy.

    ``checked``: the engine's checked sequence ``(values (B, T, *E), present, streams, squeeze, frames)``;
    ``inputs``: the input nodes' names (never masked: an input is known at every frame). The result keeps the
    filter's log-evidence, ESS and per-value evidence; ``method`` gains ``"_fixed_lag_{L}_smoothed"``
    (``"_smoothed"`` with ``lag=None``, the whole-sequence smoother itself).
    """
    if lag is not None and (not isinstance(lag, int) or isinstance(lag, bool) or lag < 0):
        raise ModelError(f"lag must be None (the whole sequence) or a non-negative integer, got {lag!r}")
    result = smooth(observations)
    if lag is None:
        return result
    values, present, streams, _, frames = checked
    result.method = f"{method}_fixed_lag_{lag}_smoothed"
    ends = torch.arange(lag, frames - 1)               # windows that end before the last frame: t = end - lag
    if ends.numel() == 0:
        return result                                  # every window reaches the last frame: the smoother's answer
    # The observations as an engine reads them: NaN / -1 where missing (a discrete node's values are integers).
    full = {}
    for name, value in values.items():
        if name in inputs:
            full[name] = value
        elif value.is_floating_point():
            full[name] = torch.where(present[name], value, torch.full_like(value, math.nan))
        else:
            full[name] = torch.where(present[name], value, torch.full_like(value, -1))
    for kind in ("marginals", "means", "covs"):        # written frame by frame below: own their memory
        setattr(result, kind, {n: v.clone() for n, v in getattr(result, kind).items()})
    chunk = max(1, stream_budget // (streams * frames))
    frame_index = torch.arange(frames)
    for part in ends.split(chunk):
        count = part.numel()
        hidden = frame_index.unsqueeze(0) > part.unsqueeze(1)            # (n, T): frames after each window
        batch = {}
        for name, value in full.items():
            tiled = value.unsqueeze(0).expand(count, *value.shape)       # (n, B, T, *E)
            if name not in inputs:
                mask = hidden.reshape(count, 1, frames, *([1] * (value.dim() - 2)))
                fill = torch.full((), math.nan if value.is_floating_point() else -1, dtype=value.dtype)
                tiled = torch.where(mask, fill, tiled)
            batch[name] = tiled.reshape(count * streams, *value.shape[1:])
        masked = smooth(batch)
        frames_of = part - lag                                            # the frame each window answers for
        for kind in ("marginals", "means", "covs"):
            target = getattr(result, kind)
            for name, value in getattr(masked, kind).items():
                value = value.reshape(count, streams, *value.shape[1:])
                for i, t in enumerate(frames_of.tolist()):
                    target[name][:, t] = value[i, :, t]
    result.active = {n: (m > 0).sum(-1) for n, m in result.marginals.items()}
    return result


__all__ = ["fixed_lag_by_masking", "genealogy_smooth", "line_indices"]
