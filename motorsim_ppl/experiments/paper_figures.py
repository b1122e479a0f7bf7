"""Figures of ``motorsim reproduce``: the paper's Fig. 2 and Fig. 3 analogues and the active-model fraction.

Each function reads the dicts ``reproduce`` writes to ``results.json`` (so a saved run can be redrawn) and
saves one PNG; colour says the condition, line style the method, and legends sit beside the axes.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..readout.recognition import recognize
from . import sweep
from .plots import goal_colors, new_figure, plot_posterior, plot_reach
from .sweep import ACTIVE_FRAME, PAPER_CONDITIONS


def draw_posterior(path: Path, data: dict, seed: int, particles: int):
    """Fig. 2 analogue: one complex/switch clip's posterior, the condition's correct-decision rate, the reach."""
    cond = sweep.condition(data["condition"])
    targets, clips = sweep.make_clips(cond, data["clip"] + 1, seed)
    clip = clips[data["clip"]]
    smc, ideal = np.array(data["smc_posterior"]), np.array(data["ideal_posterior"])
    colors = goal_colors(len(targets))
    figure = new_figure((9.0, 11.0))
    top, middle, bottom = figure.subplots(3, 1, height_ratios=[1.0, 0.6, 1.1])
    plot_posterior(top, smc, exact=ideal, threshold=data["threshold"], recognition=recognize(smc),
                   exact_recognition=recognize(ideal), switch_frame=clip.switch_frame, colors=colors)
    for text in top.get_legend().get_texts():   # plot_posterior calls its dashed reference "exact"
        text.set_text(text.get_text().replace("exact", "ideal observer"))
    top.set_title(f"{cond.name} clip {data['clip']}: goal {int(clip.goal[0])} -> {clip.final_goal}; "
                  f"SMC ({particles} particles) solid, ideal observer dashed", fontsize=9)
    frames = np.arange(len(data["correct_rate"]["smc"]))
    for method, style in (("smc", "-"), ("ideal", "--")):
        rate = np.array(data["correct_rate"][method])
        middle.plot(frames, rate, color="tab:green", ls=style, label=f"{method}: correct decision")
        middle.plot(frames, 1 - rate, color="tab:blue", ls=style, label=f"{method}: wrong or undecided")
    middle.set_xlabel("frame")
    middle.set_ylabel("share of clips")
    middle.set_title(f"all {cond.name} clips: decision in force vs the goal at that frame", fontsize=9)
    middle.legend(fontsize=7, frameon=False, loc="center left", bbox_to_anchor=(1.0, 0.5))
    plot_reach(bottom, targets, path=clip.path, observations=clip.z, goal=int(clip.goal[0]),
               switch_to=clip.final_goal, colors=colors, start=clip.path[0])
    figure.savefig(path, dpi=110)


def _style_legend(axis, colors: dict, styles: dict, title_colors: str, title_styles: str):
    """Two short legends in an axis of their own, beside the data: colour = condition, line style = method."""
    from matplotlib.lines import Line2D

    axis.axis("off")
    color_handles = [Line2D([], [], color=c, lw=2, label=name) for name, c in colors.items()]
    style_handles = [Line2D([], [], color="0.25", ls=ls, lw=1.5, label=label) for label, ls in styles.items()]
    first = axis.legend(handles=color_handles, title=title_colors, loc="upper left", fontsize=7, title_fontsize=8,
                        frameon=False, alignment="left")
    axis.add_artist(first)
    axis.legend(handles=style_handles, title=title_styles, loc="lower left", fontsize=7, title_fontsize=8,
                frameon=False, alignment="left")


METHOD_WORDS = {"smc": "SMC (msp.compile default\n+ KLNovelty)", "ideal": "ideal observer (exact)",
                "bootstrap": "bootstrap: the paper's filter\n(with novelty)",
                "bootstrap-plain": "bootstrap-plain: same, no novelty detection"}


def draw_response_times(path: Path, conditions: dict, thresholds):
    """Fig. 3 analogue: response time against threshold per condition, and SMC minus the ideal observer.

    Colour says the condition, line style the method; both legends sit outside the axes.
    """
    figure = new_figure((13.0, 4.8))
    grid = figure.add_gridspec(1, 3, width_ratios=[1.0, 1.0, 0.42])
    left, right = figure.add_subplot(grid[0, 0]), figure.add_subplot(grid[0, 1])
    colors = {name: f"C{n}" for n, name in enumerate(PAPER_CONDITIONS)}
    styles = {"smc": "-", "ideal": "--", "bootstrap": ":"}
    for n, name in enumerate(PAPER_CONDITIONS):
        entry = conditions[name]
        for method, style in styles.items():
            rows = [entry["methods"][method]["summary"][f"{t:g}"] for t in thresholds]
            left.errorbar(np.array(thresholds) + 0.004 * (n - 1.5), [r["mean_response_ms"] for r in rows],
                          yerr=[r["sem_response_ms"] for r in rows], color=colors[name], ls=style, marker="o",
                          ms=3, capsize=2)
        for method in ("smc", "bootstrap"):
            diff = [entry[f"{method}_minus_ideal"][f"{t:g}"] for t in thresholds]
            right.errorbar(np.array(thresholds) + 0.004 * (n - 1.5), [d["mean_ms"] for d in diff],
                           yerr=[d["sem_ms"] for d in diff], color=colors[name], ls=styles[method], marker="o",
                           ms=4, capsize=3)
    left.set(xlabel="recognition threshold", ylabel="mean response time (ms from clip start, ± s.e.m.)",
             title="response time")
    right.axhline(0.0, color="0.5", lw=0.8)
    right.set(xlabel="recognition threshold", ylabel="filter - ideal observer (ms, paired, ± s.e.m.)",
              title="filter minus ideal observer\n(the paper's Fig. 3 plots system - humans)")
    _style_legend(figure.add_subplot(grid[0, 2]), colors, {METHOD_WORDS[m]: ls for m, ls in styles.items()},
                  "condition", "method")
    figure.savefig(path, dpi=110)


def draw_active(path: Path, conditions: dict, repertoire, active_method: str):
    """Active-model fraction over time: the 121-goal repertoire (left) and the paper's conditions (right).

    ``repertoire`` names the repertoire conditions (left panel); ``active_method``'s 10-90% band is
    shaded there. Line styles say the filter, explained in the legend ("bootstrap" has novelty detection and
    injects particles, "bootstrap-plain" is resampling alone); the dotted line is the paper's 5%,
    the grey one the frame it is read at.
    """
    figure = new_figure((13.0, 4.8))
    grid = figure.add_gridspec(1, 3, width_ratios=[1.3, 1.0, 0.55])
    left, right = figure.add_subplot(grid[0, 0]), figure.add_subplot(grid[0, 1])
    styles = {"bootstrap": "-", "bootstrap-plain": "--", "smc": ":"}
    names = [n for n in repertoire if n in conditions]
    colors = {name: f"C{n}" for n, name in enumerate(names + [c for c in PAPER_CONDITIONS if c not in names])}
    for axis, group in ((left, names), (right, PAPER_CONDITIONS)):
        for name in group:
            for method, style in styles.items():
                record = conditions[name]["methods"].get(method)
                if record is None or record["active_fraction"] is None:
                    continue
                fraction = np.array(record["active_fraction"])
                axis.plot(np.arange(len(fraction)), fraction, color=colors[name], ls=style)
                if method == active_method and axis is left:
                    low, high = record["active_fraction_p10_p90"]
                    axis.fill_between(np.arange(len(fraction)), low, high, color=colors[name], alpha=0.15, lw=0)
        axis.axhline(0.05, color="k", lw=0.8, ls=":")
        axis.axvline(ACTIVE_FRAME, color="0.5", lw=0.8)
        axis.annotate("paper: ~5% of models left", (0.98, 0.05), xycoords=("axes fraction", "data"),
                      xytext=(0, 3), textcoords="offset points", ha="right", fontsize=7)
        axis.annotate(f"frame {ACTIVE_FRAME}", (ACTIVE_FRAME, 0.98), xycoords=("data", "axes fraction"),
                      xytext=(3, 0), textcoords="offset points", va="top", fontsize=7, color="0.35")
        axis.set(xlabel="frame", ylabel="share of models holding a particle", ylim=(0, 1.02))
    left.set_title("121 candidate goals (band: 10-90% of clips, paper's filter)", fontsize=9)
    right.set_title("paper's conditions (2 and 5 goals)", fontsize=9)
    words = {"bootstrap": "bootstrap: paper's filter, novelty\ninjections revive models",
             "bootstrap-plain": "bootstrap-plain: resampling only\n(the paper's count)",
             "smc": "smc: msp.compile default\n(Rao-Blackwellised + novelty)"}
    _style_legend(figure.add_subplot(grid[0, 2]), colors, {words[m]: ls for m, ls in styles.items()}, "condition",
                  "filter")
    figure.savefig(path, dpi=110)
