"""What a particle filter does when no particle explains a stream's evidence: one path for every engine.

A stream *collapses* at frame ``t`` when every particle's weight is zero after reweighting
(``log Z_t = logsumexp(log w) = -inf``, or NaN from ``inf - inf``). ``compile(on_collapse=...)``:

* ``"raise"``: ``InferenceError`` naming the first frame and stream (``collapse_error``);
* ``"continue"``: the frame counts as missing for that stream -- its weights are the ones
  before the frame (``restore_collapsed``), its Gaussian block's state and draws those of the frame
  without its observation (the engines run the frame's block again for it) -- and its log-evidence
  becomes ``-inf`` for good (``p(obs_0:T) = 0``); the other streams are untouched.

The planned-kernel engine (``fused.py``) and the per-node engine (``smc.py``) both raise ``collapse_error``; the
planned engine restores the weights in place (``restore_collapsed``), and the replay of a differentiated planned run
(``fused_gradient.py``) treats a collapsed frame as the run did (``replayed_normalisation``). The per-node engine,
whose run is its own autograd graph, takes the weights from before the frame with ``torch.where`` and its densities
from the frame propagated without the collapsed streams' observations (``SMC._continued``), as the replay does.

Shapes: log-weights ``(B, P)`` float64; log-normalisers ``(B,)``, ``(B, 1)`` or ``(B, T)``.
"""
from __future__ import annotations

import math

import torch

from ..errors import InferenceError

POLICIES = ("raise", "continue")


def collapse_error(frame: int, stream: int) -> InferenceError:
    """The error of ``on_collapse="raise"``: the frame, the stream and the fixes."""
    return InferenceError(
        f"frame {frame}: no particle can explain the evidence of stream {stream} (every weight is "
        f"zero); check the observation at frame {frame}, widen the observation noise, or compile "
        f"with on_collapse='continue' to get -inf log-evidence instead")


def raise_first_collapse(log_normaliser: torch.Tensor, first_frame: int = 0) -> None:
    """``collapse_error`` of the first frame (then stream) whose normaliser ``(B, T)`` is not finite, if any."""
    collapsed = ~torch.isfinite(log_normaliser.reshape(log_normaliser.shape[0], -1))
    if bool(collapsed.any()):
        frame = int(collapsed.any(0).nonzero()[0])
        stream = int(collapsed[:, frame].nonzero()[0])
        raise collapse_error(frame + first_frame, stream)


def restore_collapsed(log_weights: torch.Tensor, before: torch.Tensor, log_normaliser):
    """``on_collapse="continue"``: collapsed streams get their weights from ``before`` the frame, in place.

    Returns ``(collapsed (B,) bool, log_normaliser)`` with ``-inf`` (never NaN) where a stream collapsed;
    ``log_normaliser`` is a tensor ``(B,)`` / ``(B, 1)`` or one stream's Python float.
    """
    if not isinstance(log_normaliser, torch.Tensor):
        if math.isfinite(log_normaliser):
            return None, log_normaliser
        log_weights.copy_(before)
        return torch.ones(1, dtype=torch.bool, device=log_weights.device), -math.inf
    collapsed = ~torch.isfinite(log_normaliser.reshape(-1))
    if not bool(collapsed.any()):
        return None, log_normaliser
    rows = collapsed.unsqueeze(-1)
    torch.where(rows, before, log_weights, out=log_weights)
    shape = log_normaliser.shape
    return collapsed, log_normaliser.reshape(-1).masked_fill(collapsed, -math.inf).reshape(shape)


def replayed_normalisation(log_weights: torch.Tensor, log_likelihood: torch.Tensor, collapsed: torch.Tensor | None):
    """One replayed frame's normalisation (``fused_gradient.py``): ``(log-weights after (B, P), log-normaliser (B,))``.

    Where the run's stream collapsed (``collapsed`` ``(B,)`` bool; ``None``: on_collapse="raise", the run had none)
    the weights are those from before the frame and the normaliser is ``-inf`` with a zero gradient, as
    ``restore_collapsed`` left the run; a stream whose replayed normaliser is not finite is taken the same way. The
    frame's densities of those streams are swapped out before the log-sum-exp: over all ``-inf`` it would be
    ``-inf``, the normalised weights ``-inf - -inf = NaN``, and its backward NaN too.
    """
    combined = log_weights + log_likelihood
    if collapsed is not None:
        collapsed = collapsed | ~torch.isfinite(torch.logsumexp(combined.detach(), 1))
    if collapsed is None or not bool(collapsed.any()):
        normaliser = torch.logsumexp(combined, 1, keepdim=True)
        return combined - normaliser, normaliser[:, 0]
    rows = collapsed.unsqueeze(-1)
    kept = torch.where(rows, log_weights, combined)
    normaliser = torch.logsumexp(kept, 1, keepdim=True)
    after = torch.where(rows, log_weights, kept - normaliser)
    return after, normaliser[:, 0].masked_fill(collapsed, -math.inf)


def replayed_total(increments: torch.Tensor) -> torch.Tensor:
    """A replayed run's log-evidence ``(B,)`` from its increments ``(B, T)``: a stream that collapsed is ``-inf``
    for every value of the parameters near these, so its gradient is zero (the increments after the collapse keep
    theirs: the filter goes on from the weights before the frame)."""
    return increments.sum(1).masked_fill(torch.isneginf(increments.detach()).any(1), -math.inf)
