"""Shared plotting helpers: the posterior over time, the hand path with targets and particle clouds.

Every helper draws on a matplotlib ``Axes`` it is given and returns it, so
experiments compose their own figures. ``new_figure`` builds a figure without
pyplot (no global backend state, safe in tests and headless runs).

Shapes: posterior ``(T, K)``, path and observations ``(T, D)``, targets ``(K, D)``,
a particle cloud ``(P, D)`` with goals ``(P,)`` (``T`` frames, ``K`` goals, ``P``
particles; only the first two coordinates are drawn).
"""
from __future__ import annotations

import numpy as np
import torch


def to_numpy(value) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().double().numpy()
    return np.asarray(value, dtype=np.float64)


def new_figure(figsize=(8.0, 9.0)):
    """A ``matplotlib.figure.Figure`` with the Agg canvas (``fig.savefig`` works headless)."""
    from matplotlib.figure import Figure

    return Figure(figsize=figsize, layout="constrained")


def goal_colors(num_goals: int) -> list:
    """One distinct colour per goal (tab10, then tab20 for more than ten)."""
    from matplotlib import colormaps

    cmap = colormaps["tab10" if num_goals <= 10 else "tab20"]
    return [cmap(k % cmap.N) for k in range(num_goals)]


def plot_posterior(ax, posterior, *, exact=None, threshold: float | None = 0.7, recognition=None,
                   exact_recognition=None, switch_frame: int | None = None, fps: float = 25.0, labels=None,
                   colors=None, legend: bool = True):
    """The posterior of every goal over time: ``posterior`` solid, ``exact`` dashed.

    ``recognition`` / ``exact_recognition`` (``msp.Recognition``) add a mark at
    each decision (filled for ``posterior``, hollow for ``exact``); ``switch_frame``
    a dotted line where the demonstrator changed goal. The x axis is in frames,
    with milliseconds on a secondary axis. ``legend=False`` leaves the legend to the
    caller (a figure whose panels share one).
    """
    posterior = to_numpy(posterior)
    num_frames, num_goals = posterior.shape
    colors = colors or goal_colors(num_goals)
    labels = labels or [f"goal {k}" for k in range(num_goals)]
    frames = np.arange(num_frames)
    for k in range(num_goals):
        ax.plot(frames, posterior[:, k], color=colors[k], lw=2.6, alpha=0.55, label=labels[k])
    if exact is not None:
        exact = to_numpy(exact)
        for k in range(num_goals):
            # Drawn on top, thin and dark-edged, so it stays visible where SMC matches it exactly.
            ax.plot(frames, exact[:, k], color=colors[k], lw=1.1, ls=(0, (4, 2)), zorder=3)
        ax.plot([], [], color="0.3", ls="--", label="exact")
    if threshold is not None:
        ax.axhline(threshold, color="0.5", lw=0.8, ls=":", label=f"threshold {threshold:g}")
    _decision_marks(ax, recognition, colors, filled=True, label="decision")
    _decision_marks(ax, exact_recognition, colors, filled=False, label="exact decision")
    if switch_frame is not None:
        ax.axvline(switch_frame, color="k", lw=1.0, ls=":", label="goal switch")
    ax.set_xlim(0, num_frames - 1)
    ax.set_ylim(-0.02, 1.0)
    ax.set_xlabel("frame")
    ax.set_ylabel("p(goal | observations)")
    seconds = ax.secondary_xaxis("top", functions=(lambda f: f * 1000.0 / fps, lambda ms: ms * fps / 1000.0))
    seconds.set_xlabel("ms")
    if legend:
        ax.legend(loc="center left", fontsize=8, ncol=1, frameon=False, bbox_to_anchor=(1.0, 0.5))
    return ax


def _decision_marks(ax, recognition, colors, filled: bool, label: str):
    """A line and a triangle above the axes at each decision, in the decided goal's colour."""
    if recognition is None or not recognition.decisions:
        return
    ax.plot([], [], marker="v", ms=7, color="0.3", mfc="0.3" if filled else "none", ls="none", label=label)
    for decision in recognition.decisions:
        color = colors[decision.action]
        ax.axvline(decision.frame, color=color, lw=0.8, alpha=0.6)
        ax.plot(decision.frame, 1.03, marker="v", ms=8, color=color, mfc=color if filled else "none", clip_on=False)


def plot_reach(ax, targets, *, path=None, observations=None, clouds=(), goal=None, switch_to=None, colors=None,
               start=None):
    """Targets, the true hand path, the observations and particle clouds at a few frames.

    ``clouds`` is a sequence of ``(frame, points (P, D), goals (P,))``: each cloud
    is coloured by the goal its particles hold and labelled with its frame.
    ``goal`` (and ``switch_to``) ring the true target(s).
    """
    targets = to_numpy(targets)
    colors = colors or goal_colors(targets.shape[0])
    for k, target in enumerate(targets):
        ax.plot(*target[:2], marker="o", ms=16, color=colors[k], alpha=0.35, mec=colors[k])
        ax.annotate(str(k), target[:2], ha="center", va="center", fontsize=9, weight="bold")
    for index, ring in ((goal, "k"), (switch_to, "k")):
        if index is not None:
            ax.plot(*targets[index][:2], marker="o", ms=22, mfc="none", mec=ring, mew=1.4 if index == goal else 0.8,
                    ls="none")
    if path is not None:
        path = to_numpy(path)
        ax.plot(path[:, 0], path[:, 1], color="k", lw=1.2, label="hand path")
    if observations is not None:
        observations = to_numpy(observations)
        ax.plot(observations[:, 0], observations[:, 1], ".", color="0.4", ms=3, label="observations")
    for frame, points, goals in clouds:
        points, goals = to_numpy(points), to_numpy(goals).astype(int)
        ax.scatter(points[:, 0], points[:, 1], s=2, c=[colors[g] for g in goals], alpha=0.5, linewidths=0)
        ax.annotate(f"t={frame}", points[:, :2].mean(0), xytext=(6, -10), textcoords="offset points", fontsize=7)
    if start is not None:
        ax.plot(*to_numpy(start)[:2], marker="s", color="k", ms=5, label="start")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="lower right", fontsize=8, frameon=False)
    return ax


def particle_axis(ax, counts):
    """A log x axis whose ticks are exactly the particle counts (no overlapping minor labels)."""
    from matplotlib.ticker import FixedLocator, NullFormatter, NullLocator

    ax.set_xscale("log")
    ax.xaxis.set_major_locator(FixedLocator(sorted(set(counts))))
    ax.xaxis.set_major_formatter(lambda value, _: f"{value:,.0f}")
    ax.xaxis.set_minor_locator(NullLocator())
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.set_xlabel("particles")


def method_styles(methods) -> dict:
    """One colour and marker per method, the same in every panel."""
    markers = "osD^vP*X"
    colors = goal_colors(max(len(methods), 1))
    return {m: {"color": colors[k], "marker": markers[k % len(markers)]} for k, m in enumerate(methods)}


def comparison_figure(summary: list, title: str):
    """``msp.compare``'s figure: mean TV vs particles per node, |log-evidence error| vs particles, TV vs time.

    ``summary`` rows carry ``method, particles, node, mean_tv, min_tv, max_tv_over_seeds,
    abs_log_evidence_error, min_/max_abs_log_evidence_error, wall_time_s``; error bars span the
    seeds (lowest to highest).
    """
    nodes = list(dict.fromkeys(r["node"] for r in summary))
    methods = list(dict.fromkeys(r["method"] for r in summary))
    styles = method_styles(methods)
    columns = max(len(nodes), 2)
    figure = new_figure(figsize=(3.6 * columns + 1.6, 6.4))
    grid = figure.add_gridspec(2, columns)
    counts = [r["particles"] for r in summary]
    for column, node in enumerate(nodes):
        ax = figure.add_subplot(grid[0, :] if len(nodes) == 1 else grid[0, column])
        for method in methods:
            rows = sorted((r for r in summary if r["node"] == node and r["method"] == method),
                          key=lambda r: r["particles"])
            _error_line(ax, [r["particles"] for r in rows], [r["mean_tv"] for r in rows],
                        [r["min_tv"] for r in rows], [r["max_tv_over_seeds"] for r in rows], styles[method], method)
        particle_axis(ax, counts)
        ax.set_yscale("log")
        ax.set_ylabel("mean TV to reference")
        ax.set_title(f"node {node}", fontsize=10)
        ax.grid(True, which="major", alpha=0.3)
    evidence, timing = figure.add_subplot(grid[1, 0]), figure.add_subplot(grid[1, 1])
    for method in methods:
        rows = sorted((r for r in summary if r["method"] == method and r["node"] == nodes[0]),
                      key=lambda r: r["particles"])
        _error_line(evidence, [r["particles"] for r in rows], [r["abs_log_evidence_error"] for r in rows],
                    [r["min_abs_log_evidence_error"] for r in rows], [r["max_abs_log_evidence_error"] for r in rows],
                    styles[method], method)
        by_count = [[r for r in summary if r["method"] == method and r["particles"] == p["particles"]] for p in rows]
        timing.plot([np.mean([r["wall_time_s"] for r in group]) for group in by_count],
                    [max(np.mean([r["mean_tv"] for r in group]), 1e-12) for group in by_count],
                    ls="-", label=method, **styles[method])
    particle_axis(evidence, counts)
    evidence.set_yscale("log")
    evidence.set_ylabel("|log-evidence error|")
    evidence.set_title("evidence (all nodes)", fontsize=10)
    timing.set_xscale("log")
    timing.set_yscale("log")
    timing.set_xlabel("wall time per run (s)")
    timing.set_ylabel("mean TV, averaged over nodes")
    timing.set_title("accuracy vs time", fontsize=10)
    for ax in (evidence, timing):
        ax.grid(True, which="major", alpha=0.3)
    handles, labels = evidence.get_legend_handles_labels()
    figure.legend(handles, labels, loc="outside right upper", frameon=False, title="method")
    figure.suptitle(title, fontsize=11)
    return figure


def _error_line(ax, x, mean, low, high, style, label, floor=1e-12):
    """Markers at ``mean``, bars from ``low`` to ``high`` (floored: a log axis has no zero)."""
    mean = np.maximum(np.asarray(mean, dtype=float), floor)
    low, high = np.maximum(np.asarray(low, dtype=float), floor), np.maximum(np.asarray(high, dtype=float), floor)
    ax.errorbar(x, mean, yerr=[np.maximum(mean - low, 0.0), np.maximum(high - mean, 0.0)], capsize=3, lw=1.3, ms=5,
                label=label, **style)


__all__ = ["comparison_figure", "goal_colors", "method_styles", "new_figure", "particle_axis", "plot_posterior",
           "plot_reach", "to_numpy"]
