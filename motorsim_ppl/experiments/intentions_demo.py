"""``motorsim demo --intentions``: distal intentions recognised over sequences of reaches.

Four intentions over four targets, two of them sharing their first reach
(``SEQUENCES``). For each intention one human-like demonstration (a
minimum-jerk reach, a 200 ms dwell, a second reach; ``demonstrators.sequence_reach``)
is filtered by SMC on the two-layer hierarchy of ``models.intentions`` and by
its exact switch-time Kalman bank. The figure ``DIR/intentions.png`` has one
column per demonstration: on top the intention posterior ``p(j_t | z_0:t)``,
below it the action posterior ``p(i_t | z_0:t)`` (SMC solid, exact dashed,
decisions of the 0.7-for-5-frames rule marked, the end of the first reach
dotted). ``DIR/intentions.json`` holds the decisions.

``evaluate`` measures the issue's acceptance figures over many clips: how
often the last decision on ``marginal("j")`` is the true intention, and how
often an intention whose first reach is unique is decided, correctly, before
that first reach ends::

    python -c "from motorsim_ppl.experiments.intentions_demo import evaluate; \
               r = evaluate(clips_per_intention=25, exact=True); r.pop('scores'); print(r)"

(100 clips, 2000 particles, seed 0: 98% and 98% for SMC, 98% and 96% for the
exact switch-time bank, SMC within 0.08 of exact everywhere; ``progress="reached"``:
99% and 100%; ``progress="hazard"``, 40 clips: 97.5% and 40%.)

Shapes: clips ``z`` ``(T, 2)``; posteriors ``(T, J)`` and ``(T, K)``; batches of
``B`` clips are run as ``B`` streams ``(B, T, 2)``.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

import motorsim_ppl as msp

from ..models import demonstrators, intentions
from . import jsonio
from .plots import goal_colors, new_figure, plot_posterior, to_numpy

SEQUENCES = {"pour": [0, 2], "drink": [0, 1], "give": [1, 3], "store": [2, 0]}
NUM_TARGETS = 4
FRAMES = 75           # 3 s: the longest two-reach clip (0.12 + 2 x 1.2 + 0.2 dwell + 0.2 hold s) fits
DWELL = 0.2
THRESHOLD, HOLD = 0.7, 5


def make_clip(targets, sequences: dict, intention: int, seed) -> demonstrators.Clip:
    """A human-like demonstration of intention ``intention`` (index into ``sequences``), ``FRAMES`` long."""
    goals = list(sequences.values())[intention]
    clip = demonstrators.sequence_reach(targets, goals, dwell=DWELL, frames=FRAMES, seed=seed)
    clip.info["intention"] = intention
    return clip


def filter_clips(engine, clips, batch: int = 8) -> list[dict]:
    """Run ``engine`` (compiled SMC or an exact bank) on ``clips``, ``batch`` streams at a time.

    Returns one ``{"j": (T, J), "i": (T, K), "s": (T, L)}`` dict of numpy posteriors per clip.
    """
    out = []
    for start in range(0, len(clips), batch):
        chunk = clips[start:start + batch]
        result = engine.run({"z": torch.stack([clip.z for clip in chunk])})
        for b in range(len(chunk)):
            row = {name: to_numpy(result.marginals[name][b]) for name in ("j", "i", "s")}
            out.append(row)
    return out


def score(posterior: np.ndarray, clip: demonstrators.Clip, unique_first: bool) -> dict:
    """The decisions on one clip's ``p(j)`` and whether they meet the acceptance criteria."""
    recognition = msp.recognize(posterior, threshold=THRESHOLD, hold=HOLD)
    truth, first_end = clip.info["intention"], clip.info["segment_ends"][0]
    first, last = recognition.first, recognition.last
    return {"intention": truth, "first_reach_end": first_end,
            "decisions": [(d.action, d.frame) for d in recognition.decisions],
            "last_correct": last is not None and last.action == truth,
            "early": first is not None and first.action == truth and first.frame <= first_end,
            "unique_first": unique_first}


def unique_first_reaches(sequences: dict) -> list[bool]:
    """Per intention: whether no other intention starts with the same reach."""
    firsts = [steps[0] for steps in sequences.values()]
    return [firsts.count(first) == 1 for first in firsts]


def summarise(scores: list[dict]) -> dict:
    last = np.array([s["last_correct"] for s in scores], dtype=float)
    unique = [s for s in scores if s["unique_first"]]
    early = np.array([s["early"] for s in unique], dtype=float)
    return {"clips": len(scores), "last_correct": float(last.mean()),
            "last_correct_stderr": float(np.sqrt(last.mean() * (1 - last.mean()) / len(last))),
            "unique_first_clips": len(unique), "early_correct": float(early.mean()) if len(unique) else None,
            "early_correct_stderr": float(np.sqrt(early.mean() * (1 - early.mean()) / len(early))) if len(unique)
            else None}


def _last_action(scored: dict):
    return scored["decisions"][-1][0] if scored["decisions"] else None


def evaluate(particles: int = 2000, clips_per_intention: int = 25, seed: int = 0, progress: str = "duration",
             exact: bool = False, batch: int = 8, sequences: dict | None = None, **build_params) -> dict:
    """The acceptance figures of issue 6 over ``clips_per_intention`` demonstrations of each intention.

    Returns ``{"smc": summary, "exact": summary or None, "max_abs_error": float or None, "scores": ...}``
    where a summary is ``summarise``'s dict (rates with their binomial standard errors).
    """
    sequences = sequences or SEQUENCES
    targets = demonstrators.layout(NUM_TARGETS)
    net = intentions.build(targets, sequences, progress=progress, **build_params)
    clips = [make_clip(targets, sequences, j, seed=(seed, j, n)) for j in range(len(sequences))
             for n in range(clips_per_intention)]
    unique = unique_first_reaches(sequences)
    smc = msp.compile(net, particles=particles, seed=seed)
    started = time.perf_counter()
    posteriors = filter_clips(smc, clips, batch)
    report = {"method": smc.method, "progress": progress, "particles": particles,
              "seconds": time.perf_counter() - started}
    scores = [score(p["j"], clip, unique[clip.info["intention"]]) for p, clip in zip(posteriors, clips)]
    report.update(smc=summarise(scores), scores=scores, exact=None, max_abs_error=None)
    if exact:
        bank = intentions.SwitchTimeBank(net, FRAMES)
        exact_posteriors = filter_clips(bank, clips, batch)
        exact_scores = [score(p["j"], clip, unique[clip.info["intention"]])
                        for p, clip in zip(exact_posteriors, clips)]
        errors = [np.abs(p["j"] - q["j"]).max() for p, q in zip(posteriors, exact_posteriors)]
        report.update(exact=summarise(exact_scores), max_abs_error=float(np.max(errors)),
                      mean_max_abs_error=float(np.mean(errors)),
                      last_decision_agreement=float(np.mean([_last_action(a) == _last_action(b)
                                                             for a, b in zip(scores, exact_scores)])))
    return report


def figure_colors(num_targets: int, num_intentions: int) -> tuple[list, list]:
    """``(target colours, intention colours)``: one colour per thing, never shared between the two.

    Target ``k`` keeps ``goal_colors``' colour ``k`` (as in every reaching figure); the intentions
    take the palette's next colours, skipping tab10's grey (grey lines are the threshold and markers).
    """
    count = num_targets + num_intentions
    colors = goal_colors(count) if count > 9 else [c for k, c in enumerate(goal_colors(10)) if k != 7]
    return colors[:num_targets], colors[num_targets:count]


def plot_intentions(ax_intention, ax_action, posteriors: dict, clip, names, *, exact: dict | None = None,
                    title: str | None = None, legend: bool = True):
    """The intention posterior over time above the action posterior, for one clip.

    ``posteriors`` (and ``exact``) hold ``"j"`` ``(T, J)`` and ``"i"`` ``(T, K)``; the end of the
    first reach is a dashed grey line and the true switch of action a dotted one. Intentions and
    reaches have colours of their own (``figure_colors``); ``legend=False`` leaves the legend to a
    figure that shares one across its panels (``shared_legend``).
    """
    target_colors, intention_colors = figure_colors(posteriors["i"].shape[-1], len(names))
    recognition = msp.recognize(posteriors["j"], threshold=THRESHOLD, hold=HOLD)
    exact_recognition = msp.recognize(exact["j"], threshold=THRESHOLD, hold=HOLD) if exact is not None else None
    plot_posterior(ax_intention, posteriors["j"], exact=None if exact is None else exact["j"], labels=list(names),
                   recognition=recognition, exact_recognition=exact_recognition, colors=intention_colors,
                   legend=legend)
    ax_intention.set_ylabel("p(intention j | z)")
    ax_intention.set_xlabel("")
    switch = int(np.argmax(clip.goal != clip.goal[0])) if (clip.goal != clip.goal[0]).any() else None
    plot_posterior(ax_action, posteriors["i"], exact=None if exact is None else exact["i"],
                   labels=[f"reach {k}" for k in range(posteriors["i"].shape[-1])], switch_frame=switch,
                   colors=target_colors, legend=legend)
    ax_action.set_ylabel("p(action i | z)")
    for ax in (ax_intention, ax_action):
        ax.axvline(clip.info["segment_ends"][0], color="0.3", lw=0.8, ls="--")
    if title:
        ax_intention.set_title(title, fontsize=10)
    return recognition


def shared_legend(figure, names, num_targets: int, exact: bool) -> None:
    """One legend for every panel: a colour per intention and per reach target, then the line styles."""
    from matplotlib.lines import Line2D

    target_colors, intention_colors = figure_colors(num_targets, len(names))

    def line(label, color="k", **style):
        return Line2D([], [], color=color, label=label, **{"lw": 1.2, **style})

    handles = [line(f"intention {name}", color, lw=2.6, alpha=0.55) for name, color in zip(names, intention_colors)]
    handles += [line(f"reach {k} (target {k})", color, lw=2.6, alpha=0.55) for k, color in enumerate(target_colors)]
    handles += [line("SMC", lw=2.6, alpha=0.55)] + ([line("exact (switch-time bank)", ls=(0, (4, 2)))] if exact else [])
    handles += [line(f"threshold {THRESHOLD:g}", "0.5", lw=0.8, ls=":"),
                Line2D([], [], marker="v", ms=7, color="k", ls="none", label="decision (colour: what)"),
                line("end of the first reach", "0.3", lw=0.8, ls="--"), line("switch of action", "k", lw=1.0, ls=":")]
    figure.legend(handles=handles, loc="outside lower center", ncol=(len(handles) + 1) // 2, fontsize=8,
                  frameon=False)


def draw_figure(clips, posteriors, references, names) -> tuple:
    """The demo figure: one column per clip, intentions above actions, one shared legend; ``(figure, recognitions)``."""
    figure = new_figure(figsize=(5.2 * len(clips), 7.6))
    axes = figure.subplots(2, len(clips), squeeze=False)
    recognitions = []
    for j, (clip, posterior, reference) in enumerate(zip(clips, posteriors, references)):
        title = f"{names[j]}: reaches {SEQUENCES.get(names[j], '')}"
        recognitions.append(plot_intentions(axes[0, j], axes[1, j], posterior, clip, names, exact=reference,
                                            title=title, legend=False))
    shared_legend(figure, names, posteriors[0]["i"].shape[-1], exact=references[0] is not None)
    return figure, recognitions


def run(out_dir, particles: int = 2000, seed: int = 0, exact: bool = True) -> int:
    """Filter one demonstration per intention, write ``intentions.png`` and ``intentions.json``; exit code.

    ``exact=False`` skips the switch-time Kalman bank (``J (T + 1)`` Kalman filters per clip), whose
    dashed curves otherwise overlay the SMC posteriors.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    targets = demonstrators.layout(NUM_TARGETS)
    names = list(SEQUENCES)
    net = intentions.build(targets, SEQUENCES)
    clips = [make_clip(targets, SEQUENCES, j, seed=(seed, j)) for j in range(len(names))]
    smc = msp.compile(net, particles=particles, seed=seed)
    posteriors = filter_clips(smc, clips, batch=len(clips))
    references = filter_clips(intentions.SwitchTimeBank(net, FRAMES), clips, batch=len(clips)) if exact else \
        [None] * len(clips)
    figure, recognitions = draw_figure(clips, posteriors, references, names)
    summary = {"sequences": SEQUENCES, "method": smc.method, "particles": particles, "seed": seed, "clips": []}
    for j, (clip, posterior, reference, recognition) in enumerate(zip(clips, posteriors, references, recognitions)):
        decisions = [(names[d.action], d.frame) for d in recognition.decisions]
        error = None if reference is None else float(np.abs(posterior["j"] - reference["j"]).max())
        summary["clips"].append({"intention": names[j], "first_reach_end": clip.info["segment_ends"][0],
                                 "decisions": decisions, "max_abs_error_vs_exact": error})
        print(f"{names[j]:>6} {SEQUENCES[names[j]]}: decisions {decisions or 'none'} "
              f"(first reach ends at frame {clip.info['segment_ends'][0]})")
    figure.savefig(out / "intentions.png", dpi=90)
    jsonio.write(out / "intentions.json", summary)   # strict JSON: NaN -> null
    print(f"wrote {out / 'intentions.png'} and {out / 'intentions.json'}")
    return 0


def run_intentions_demo(args) -> int:
    """``motorsim demo --intentions``: ``run(args.out, args.particles, args.seed)``."""
    return run(args.out, particles=args.particles, seed=args.seed)


__all__ = ["SEQUENCES", "draw_figure", "evaluate", "figure_colors", "filter_clips", "make_clip", "plot_intentions",
           "run", "run_intentions_demo", "score", "shared_legend", "summarise", "unique_first_reaches"]
