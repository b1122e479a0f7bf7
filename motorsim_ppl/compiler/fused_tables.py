"""Planned kernels for discrete CPDs too large for one flat CDF (over ``discrete_plan.MAX_TABLE`` entries).

``discrete_plan.discrete_kernels`` samples a Table or Sticky node by one ``searchsorted`` over a flat,
row-offset CDF of every parent configuration: a copy of the whole table, cumulated, made at compile time.
Past ``MAX_TABLE`` entries (parent configurations x values) that copy costs more than it saves, so these
kernels keep the probabilities as they are, ``(C, K)``, and per frame:

* a Table gathers the row ``r`` of each particle's parent configuration, cumulates it and searches it,
  ``k = #{j : F_r(j) <= u F_r(K - 1)}`` with ``F_r`` the row's running sum (``sample_categorical``'s rule:
  a zero-probability value is never drawn), a chunk of particles at a time so no more than ``MAX_TABLE``
  values are gathered at once;
* a Sticky node, ``p(k | k', c) = s [k = k'] + (1 - s) p_redraw(k | c)``, keeps its previous value where
  ``u < s`` and otherwise redraws with ``u' = (u - s) / (1 - s)``, uniform on ``[0, 1)`` given ``u >= s``,
  from its redraw table (``(C', K)``, searched as a Table's): the table ``s I + (1 - s) R`` of ``K^2``
  entries is never formed.

Observed nodes are weighed by one ``take`` from the table per particle (``log p(k | r)``).

Shapes: a node's values ``(B, P)`` int64, its uniforms ``(B, P)`` float64, rows ``(B, P)``; tables ``(C, K)``.
"""
from __future__ import annotations

import math

import torch


def _last_positive(probs: torch.Tensor) -> torch.Tensor:
    """``(C,)`` the last value with mass in each row: the draw when round-off lands ``u F(K - 1)`` on the total."""
    card = probs.shape[-1]
    return ((probs > 0).long() * torch.arange(card, device=probs.device)).amax(-1)


class RowSearch:
    """Inverse-CDF draws from the rows ``probs[r]`` ``(C, K)`` of a table, gathered per particle.

    ``chunk``: particles whose gathered rows are cumulated at once (``chunk * K <= limit``).
    """

    def __init__(self, probs: torch.Tensor, limit: int):
        self.probs = probs.contiguous()
        self.flat = self.probs.view(-1)
        self.card = probs.shape[-1]
        self.last = _last_positive(self.probs)
        self.chunk = max(1, limit // self.card)
        # One row (no parents): its CDF is cumulated once, here.
        self.cdf = self.probs[0].cumsum(0) if probs.shape[0] == 1 else None

    def draw(self, rows: torch.Tensor | None, uniforms: torch.Tensor, out: torch.Tensor) -> None:
        """``out[b, p] ~ probs[rows[b, p]]`` by the uniforms ``(B, P)`` (``rows`` ``None``: row 0)."""
        flat_out, flat_u = out.view(-1), uniforms.reshape(-1)
        if rows is None:
            index = torch.searchsorted(self.cdf, flat_u * self.cdf[-1], right=True)
            flat_out.copy_(torch.where(index >= self.card, self.last[0], index))
            return
        flat_rows = rows.reshape(-1)
        for start in range(0, flat_rows.numel(), self.chunk):
            part = flat_rows[start:start + self.chunk]
            cdf = torch.index_select(self.probs, 0, part).cumsum_(-1)              # (c, K)
            target = flat_u[start:start + self.chunk].unsqueeze(-1) * cdf[:, -1:]
            index = torch.searchsorted(cdf, target, right=True).squeeze(-1)
            flat_out[start:start + part.numel()] = torch.where(index >= self.card, self.last[part], index)

    def probability(self, rows: torch.Tensor | None, value: torch.Tensor) -> torch.Tensor:
        """``probs[rows, value]`` (``value`` ``(B, 1)`` or ``(B, P)``; a missing ``-1`` reads value 0)."""
        value = value.clamp(min=0)
        index = value if rows is None else torch.add(value, rows, alpha=self.card)
        return torch.take(self.flat, index)


def table_kernels(node: str, probs: torch.Tensor, row, limit: int):
    """``(sample_fn, log_prob_fn)`` of a Table node over ``probs`` ``(C, K)``; ``row(current, previous)``
    ``(B, P)`` its parents' configuration (``None``: no parents)."""
    search = RowSearch(probs, limit)

    def sample(current, previous, noise):
        search.draw(None if row is None else row(current, previous), noise[node], current[node])

    def log_prob(current, previous, value):
        rows = None if row is None else row(current, previous)
        return torch.log(search.probability(rows, value)), 1.0

    return sample, log_prob


def sticky_kernels(node: str, stay: float, redraw: torch.Tensor, redraw_row, limit: int):
    """``(sample_fn, log_prob_fn)`` of a Sticky node: keep ``node[t-1]`` with probability ``stay``, else redraw
    from ``redraw`` ``(C', K)`` at the configuration ``redraw_row(current, previous)`` of the init CPD's
    parents (``None``: one row)."""
    search = RowSearch(redraw, limit)
    # u' = (u - s) / (1 - s) < 1 for u < 1; round-off could reach 1, so it is held below.
    below_one = math.nextafter(1.0, 0.0)

    def sample(current, previous, noise):
        uniforms, out = noise[node], current[node]
        rows = None if redraw_row is None else redraw_row(current, previous)
        if stay < 1.0:
            fresh = ((uniforms - stay) / (1.0 - stay)).clamp_(0.0, below_one)
            search.draw(rows, fresh, out)
        else:
            out.copy_(previous[node])
        if stay > 0.0:
            out.copy_(torch.where(uniforms < stay, previous[node], out))

    def log_prob(current, previous, value):
        rows = None if redraw_row is None else redraw_row(current, previous)
        kept = (value == previous[node]).double()
        return torch.log(stay * kept + (1.0 - stay) * search.probability(rows, value)), 1.0

    return sample, log_prob
