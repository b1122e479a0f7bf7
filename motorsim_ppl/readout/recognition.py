"""Decision rules on a posterior over actions: who wins, when, and every re-decision.

The paper's response rule (Dindo, Zambuto & Pezzulo 2011, §3): an action is
recognized when its posterior stays above 0.7 for 5 consecutive frames, i.e.
200 ms at 25 fps. ``recognize`` applies it to any ``(T, K)`` posterior -- SMC or
exact -- and keeps the whole decision trace, so that after a change of goal a
later decision for a different action is visible.

The rule, precisely
-------------------
At frame ``t`` the *leader* is the action ``k`` with ``p[t, k] > threshold``
(strictly) that is also strictly larger than every other entry of the row; a
row with a NaN entry (a node absent in slice 0 reads NaN at frame 0), no entry
above the threshold, or a tie at the top has no leader. Action ``k`` is
*decided* at frame ``f`` when it has led for ``hold`` consecutive frames
``f - hold + 1, ..., f``; ``f`` is the frame at which the hold completes, and
the response time is ``f`` frames, ``1000 f / fps`` ms, counted from frame 0
(the first observation, at time 0). A new decision is recorded only when a
*different* action satisfies the rule later (a goal switch); a dip and recovery
of the decided action is not a new decision.

>>> import numpy as np, motorsim_ppl as msp
>>> p = np.array([[0.5, 0.5]] * 2 + [[0.8, 0.2]] * 6)
>>> r = msp.recognize(p, threshold=0.7, hold=5)
>>> r.winner, r.frame, r.response_ms
(0, 6, 240.0)

Shapes: posterior ``(T, K)`` or ``(B, T, K)`` (``B`` streams, ``T`` frames, ``K`` actions).
"""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np
import torch

from ..errors import ModelError

NO_LEADER = -1


@dataclass(frozen=True)
class Decision:
    """One decision: ``action`` satisfied the rule, its hold completing at ``frame``.

    ``onset`` is the first frame of the qualifying run (``frame - hold + 1``).
    """

    action: int
    frame: int
    onset: int
    fps: float = 25.0

    @property
    def response_frames(self) -> int:
        return self.frame

    @property
    def response_ms(self) -> float:
        return 1000.0 * self.frame / self.fps


@dataclass(frozen=True, eq=False)
class Recognition:
    """The outcome of ``recognize`` on one stream.

    ``winner`` and ``frame`` are the *first* decision (``None`` when the rule is
    never met); ``decisions`` the full trace in time order, ``last`` the final
    one; ``leaders`` ``(T,)`` the leader per frame (``-1``: none). Compare
    results by their fields (``eq=False``: ``leaders`` is an array).
    """

    winner: int | None
    frame: int | None
    decisions: tuple[Decision, ...]
    leaders: np.ndarray
    threshold: float
    hold: int
    fps: float

    @property
    def decided(self) -> bool:
        return bool(self.decisions)

    @property
    def first(self) -> Decision | None:
        return self.decisions[0] if self.decisions else None

    @property
    def last(self) -> Decision | None:
        return self.decisions[-1] if self.decisions else None

    @property
    def switched(self) -> bool:
        """Whether a later decision overrode the first (a re-decision)."""
        return len(self.decisions) > 1

    @property
    def response_frames(self) -> int | None:
        """Frames from frame 0 to the first decision (``None`` without one)."""
        return self.frame

    @property
    def response_ms(self) -> float | None:
        """Milliseconds from frame 0 to the first decision (``None`` without one)."""
        return None if self.frame is None else 1000.0 * self.frame / self.fps

    @property
    def num_frames(self) -> int:
        return int(self.leaders.shape[0])

    def decision_at(self, frame: int) -> Decision | None:
        """The decision in force at ``frame`` (the latest one completed at or before it)."""
        current = None
        for decision in self.decisions:
            if decision.frame <= frame:
                current = decision
        return current


def _as_array(posterior) -> np.ndarray:
    if isinstance(posterior, torch.Tensor):
        posterior = posterior.detach().cpu().double().numpy()
    try:
        array = np.asarray(posterior, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ModelError(f"recognize: posterior must be a numeric (T, K) array, got {type(posterior).__name__} "
                         f"({error})") from None
    if array.ndim not in (2, 3) or array.shape[-1] < 1:
        raise ModelError(f"recognize: posterior must have shape (T, K) or (B, T, K), got {array.shape}; "
                         f"pass result.marginal(name)")
    finite = array[~np.isnan(array)]
    # float32 SMC marginals can overshoot 1 by rounding; anything further off is not a probability.
    if finite.size and (not np.isfinite(finite).all() or finite.min() < -1e-6 or finite.max() > 1 + 1e-6):
        raise ModelError(f"recognize: posterior entries must be probabilities in [0, 1] (NaN allowed for "
                         f"undefined frames), got values in [{finite.min()}, {finite.max()}]")
    return array


def _check_rule(threshold, hold, fps) -> tuple[float, int, float]:
    if isinstance(threshold, bool) or not isinstance(threshold, numbers.Real) or not 0.0 <= threshold < 1.0:
        raise ModelError(f"recognize: threshold must be a number in [0, 1), got {threshold!r}; the paper uses 0.7")
    if isinstance(hold, bool) or not isinstance(hold, numbers.Integral) or hold < 1:
        raise ModelError(f"recognize: hold must be a positive integer number of frames, got {hold!r}; "
                         f"the paper uses 5 (200 ms at 25 fps)")
    if isinstance(fps, bool) or not isinstance(fps, numbers.Real) or not (math.isfinite(fps) and fps > 0):
        raise ModelError(f"recognize: fps must be a positive number of frames per second, got {fps!r}")
    return float(threshold), int(hold), float(fps)


def leaders(posterior, threshold: float = 0.7) -> np.ndarray:
    """Per-frame leader ``(T,)`` (or ``(B, T)``): the action strictly above ``threshold``
    and strictly above all others, ``-1`` where there is none (NaN row, tie, nothing above).
    """
    array = _as_array(posterior)
    threshold, _, _ = _check_rule(threshold, 1, 1.0)
    valid = ~np.isnan(array).any(-1)
    safe = np.where(valid[..., None], array, -np.inf)
    best = safe.argmax(-1)
    top = np.take_along_axis(safe, best[..., None], -1)[..., 0]
    unique = (safe == top[..., None]).sum(-1) == 1
    return np.where(valid & unique & (top > threshold), best, NO_LEADER)


def _trace(leader: np.ndarray, hold: int, fps: float) -> tuple[Decision, ...]:
    decisions: list[Decision] = []
    run_action, run_length = NO_LEADER, 0
    for t, action in enumerate(leader.tolist()):
        run_length = run_length + 1 if action == run_action else 1
        run_action = action
        if action == NO_LEADER or run_length != hold:
            continue
        if not decisions or decisions[-1].action != action:
            decisions.append(Decision(int(action), t, t - hold + 1, fps))
    return tuple(decisions)


def recognize(posterior, threshold: float = 0.7, hold: int = 5, fps: float = 25.0):
    """Apply the ``threshold``-for-``hold``-frames rule to a posterior over actions.

    Parameters
    ----------
    posterior : ``(T, K)`` torch tensor or array (e.g. ``result.marginal("i")``), or
        ``(B, T, K)`` for ``B`` streams.
    threshold : an action must be strictly above it (and the unique maximum), in ``[0, 1)``.
    hold : consecutive frames it must stay there; the decision frame is the last of them.
    fps : frame rate, for response times in milliseconds.

    Returns
    -------
    Recognition
        For ``(T, K)``; for ``(B, T, K)`` a list of ``B`` of them, one per stream.
        ``winner``/``frame`` are ``None`` when the rule is never met (e.g. ``hold > T``).

    Shapes: posterior ``(T, K)`` or ``(B, T, K)``.
    """
    array = _as_array(posterior)
    threshold, hold, fps = _check_rule(threshold, hold, fps)
    leader = leaders(array, threshold)
    if array.ndim == 3:
        return [_recognition(row, threshold, hold, fps) for row in leader]
    return _recognition(leader, threshold, hold, fps)


def _recognition(leader: np.ndarray, threshold: float, hold: int, fps: float) -> Recognition:
    decisions = _trace(leader, hold, fps)
    first = decisions[0] if decisions else None
    return Recognition(winner=None if first is None else first.action, frame=None if first is None else first.frame,
                       decisions=decisions, leaders=leader, threshold=threshold, hold=hold, fps=fps)


def active_models(posterior, floor: float = 0.0) -> np.ndarray:
    """How many actions hold more than ``floor`` posterior mass per frame: ``(T,)`` or ``(B, T)``.

    With ``floor=0`` on an SMC marginal this counts the models that still hold a
    particle (the paper: about 5% after 20 frames); a NaN row counts 0.
    """
    array = _as_array(posterior)
    if not 0.0 <= float(floor) < 1.0:
        raise ModelError(f"active_models: floor must lie in [0, 1), got {floor!r}")
    with np.errstate(invalid="ignore"):
        return (array > floor).sum(-1)


__all__ = ["Decision", "Recognition", "active_models", "leaders", "recognize"]
