"""What a particle filter does when no particle explains a stream's evidence: one path for every engine.

A stream *collapses* at frame ``t`` when every particle's weight is zero after reweighting
(``log Z_t = logsumexp(log w) = -inf``, or NaN from ``inf - inf``). ``compile(on_collapse=...)``:

* ``"raise"``: ``InferenceError`` naming the first frame and stream (``collapse_error``);
* ``"continue"``: the frame counts as missing for that stream -- its weights are the ones
  before the frame (``restore_collapsed``) -- and its log-evidence becomes ``-inf`` for good
  (``p(obs_0:T) = 0``); the other streams are untouched.

The planned-kernel engine (``fused.py``) and the per-node engine (``smc.py``) both call these.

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
