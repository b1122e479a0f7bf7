"""Choose ``demos.build``'s settings by cross-validation on the training recordings only.

>>> import numpy as np
>>> from motorsim_ppl.models import demos
>>> rng = np.random.default_rng(0)
>>> recordings = [np.cumsum(rng.normal(0, 0.01, (20, 1)), 0) + (k % 2) for k in range(8)]
>>> chosen = demos.cross_validate(recordings, ["a", "b"] * 4, dt=1 / 30, grid={"templates": [1, 2]}, folds=2)
>>> sorted(chosen.best)
['templates']

Stratified ``k``-fold (``demos.cross_validate`` calls ``select`` with ``demos.build``): every
fold holds out about ``1/k`` of each action's recordings, builds the model from the rest, and
recognises each held-out recording online (exact filtering,
``p(i | z_0:t)``) at the given shares of its length. A setting's score is its held-out accuracy
averaged over the shares (ties: the higher mean log posterior of the true action, then the earlier
setting in the grid), so the test split is never looked at. With ``score_share=s`` the score is the
held-out accuracy at share ``s`` alone (ties: the mean over the shares, then the log score at ``s``):
the choice for a goal stated at one share of the movement, still on the training recordings only.

Shapes: recordings ``(T_k, D)``; ``CrossValidation.accuracy`` ``(settings, shares)``.
"""
from __future__ import annotations

import itertools
from typing import NamedTuple

import numpy as np
import torch

from ..compiler.exact import exact
from ..errors import ModelError

SHARES = (0.1, 0.2, 0.3, 0.5, 1.0)
# The grid `motorsim fit --cross-validate` searches (the one benchmarks/learning.py gunpoint searched).
DEFAULT_GRID = {"templates": [5, 10, 25], "gain": [1.0, 3.0], "variance": [0.0, 0.3], "warp_prior_count": [None, 1.0]}


class CrossValidation(NamedTuple):
    """``best``: the chosen keyword arguments; ``settings`` every candidate; ``accuracy`` ``(settings, shares)``.

    ``log_score`` ``(settings, shares)``: the mean held-out ``log p(true action | z_0:t)`` (a proper
    scoring rule: it also rewards calibrated, not only right, posteriors).
    """

    best: dict
    settings: list
    accuracy: np.ndarray
    shares: tuple
    log_score: np.ndarray


def candidates(grid) -> list:
    """Keyword dicts from ``{"name": [values]}`` (their product) or a list of dicts."""
    if isinstance(grid, dict):
        if not grid or any(not isinstance(v, (list, tuple)) or not v for v in grid.values()):
            raise ModelError("demos.cross_validate: grid must map each build argument to a non-empty list of values, "
                             "e.g. {'templates': [1, 3, 5]}")
        names = list(grid)
        return [dict(zip(names, values)) for values in itertools.product(*(grid[n] for n in names))]
    if isinstance(grid, (list, tuple)) and grid and all(isinstance(g, dict) for g in grid):
        return [dict(g) for g in grid]
    raise ModelError("demos.cross_validate: grid must be a dict of lists or a non-empty list of keyword dicts")


def stratified_folds(index: np.ndarray, folds: int, seed: int) -> list:
    """``folds`` arrays of held-out recording numbers, each action spread evenly over them."""
    counts = np.bincount(index)
    if isinstance(folds, bool) or not isinstance(folds, int) or folds < 2 or folds > counts.min():
        raise ModelError(f"demos.cross_validate: folds={folds!r}; give an integer from 2 to {int(counts.min())} "
                         f"(the fewest recordings of one action)")
    rng = np.random.default_rng(seed)
    held = [[] for _ in range(folds)]
    for action in range(len(counts)):
        members = rng.permutation(np.nonzero(index == action)[0])
        for position, recording in enumerate(members):
            held[position % folds].append(int(recording))
    return [np.array(sorted(h)) for h in held]


def held_out_scores(net, recordings: list, truth: np.ndarray, shares=SHARES) -> tuple[np.ndarray, np.ndarray]:
    """Accuracy and mean log posterior of the truth ``(shares,)`` of online exact recognition at each share."""
    frames = max(len(r) for r in recordings)
    z = np.full((len(recordings), frames, recordings[0].shape[1]), np.nan)
    for b, r in enumerate(recordings):
        z[b, : len(r)] = r
    marginal = exact(net).run({"z": torch.as_tensor(z)}).marginal("i").numpy()
    lengths = np.array([len(r) for r in recordings])
    rows = np.arange(len(lengths))
    seen = [np.ceil(share * lengths).astype(int) - 1 for share in shares]
    accuracy = np.array([(marginal[rows, s].argmax(-1) == truth).mean() for s in seen])
    # Clipped at 1e-300 so a posterior that rounds to zero scores -690 instead of -inf.
    log_score = np.array([np.log(np.maximum(marginal[rows, s, truth], 1e-300)).mean() for s in seen])
    return accuracy, log_score


def select(build_fn, recordings: list, index: np.ndarray, labels, *, dt: float, grid, folds: int = 5,
           shares=SHARES, seed: int = 0, progress: bool = False, score_share: float | None = None) -> CrossValidation:
    """``demos.cross_validate`` on checked recordings: ``build_fn(recordings, labels, dt=, **setting)`` per fold.

    ``recordings`` and ``index`` (label indices) come from ``demos.check_recordings``; ``labels`` are the
    user's labels, passed on to ``build_fn``.
    """
    shares = tuple(float(s) for s in shares)
    if not shares or any(not 0.0 < s <= 1.0 for s in shares):
        raise ModelError(f"demos.cross_validate: shares={shares!r}; give shares of the recording in (0, 1]")
    column = _score_column(score_share, shares)
    settings = candidates(grid)
    held_sets = stratified_folds(index, folds, seed)
    labels = np.asarray(list(labels), dtype=object)
    accuracy, log_score = np.zeros((2, len(settings), len(shares)))
    steps = [(s, h) for s in range(len(settings)) for h in range(len(held_sets))]
    if progress:
        from tqdm.auto import tqdm
        steps = tqdm(steps, desc="cross-validation")
    for s, h in steps:
        held = held_sets[h]
        keep = np.setdiff1d(np.arange(len(recordings)), held)
        try:
            net = build_fn([recordings[k] for k in keep], list(labels[keep]), dt=dt, **settings[s])
        except TypeError as error:
            raise ModelError(f"demos.cross_validate: setting {settings[s]} is not a demos.build argument "
                             f"({error})") from None
        truth = np.array([net.labels.index(v) for v in labels[held]])
        right, score = held_out_scores(net, [recordings[k] for k in held], truth, shares)
        accuracy[s] += right * len(held)
        log_score[s] += score * len(held)
    accuracy /= len(recordings)
    log_score /= len(recordings)
    return CrossValidation(settings[best_setting(accuracy, log_score, column)], settings, accuracy, shares, log_score)


def _score_column(score_share, shares: tuple):
    """The column of ``shares`` that ``score_share`` names (``None``: score by the mean over the shares)."""
    if score_share is None:
        return None
    matches = [c for c, s in enumerate(shares) if isinstance(score_share, (int, float)) and
               not isinstance(score_share, bool) and abs(s - score_share) < 1e-12]
    if not matches:
        raise ModelError(f"demos.cross_validate: score_share={score_share!r} is not one of shares={shares}; give one "
                         f"of the shares (or None to score by the mean over them)")
    return matches[0]


def best_setting(accuracy: np.ndarray, log_score: np.ndarray, column=None) -> int:
    """Index of the best row of ``accuracy`` ``(settings, shares)``: mean accuracy, ties by the mean log score;
    with ``column``, the accuracy at that share first, then the mean, then the log score at that share."""
    def key(s):
        mean = (-round(accuracy[s].mean(), 12), -log_score[s].mean(), s)
        return mean if column is None else (-round(accuracy[s, column], 12), mean[0], -log_score[s, column], s)

    return min(range(len(accuracy)), key=key)


__all__ = ["CrossValidation", "DEFAULT_GRID", "SHARES", "best_setting", "candidates", "held_out_scores", "select",
           "stratified_folds"]
