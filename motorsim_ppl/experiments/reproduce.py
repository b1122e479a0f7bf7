"""``motorsim reproduce``: the paper's action-observation experiment, SMC beside the ideal observer.

Dindo, Zambuto & Pezzulo (2011, §3) filmed 30 clips at 25 fps (about 1.5 s) of
a demonstrator reaching one of several objects, in four groups: simple (2
targets) or complex (up to 5) x with or without a switch of goal; 500 particles;
an action is recognized when its posterior stays above 0.7 for 5 frames. They
compared response times with human observers (their Fig. 3), showed the
posterior over time of a complex/switch clip (Fig. 2) and noted that after
about 20 frames only ~5% of the models still hold particles.

We have no participants: the exact posterior is the ideal observer we compare
with (``sweep.ideal_observer``: a Kalman bank per goal, or per (goal sequence,
switch frame) for switch clips). For every condition this command generates
``--clips`` human-like reaches (``demonstrators.human_reach``), runs the SMC
recognizer (``msp.compile`` defaults with ``KLNovelty()``), the paper's plain
bootstrap filter and the ideal observer, and writes to ``--out``:

* ``results.json``: per condition the response times (frames and ms) at
  thresholds 0.5-0.9, SMC minus ideal-observer differences, accuracy and the
  active-model fraction over time, with every seed and parameter;
* ``fig2_posterior.png``, ``fig3_response_times.png``, ``active_models.png``;
* ``report.md``: our numbers beside the paper's claims.

The active-model figure uses a table of 121 candidate goals, where "5% active"
means something, and the paper's filter (bootstrap proposal, slice 0 drawn from
the prior, KL novelty): stratified allocation or Rao-Blackwellisation keep
hypotheses alive by construction and change what "active" measures.

Runs on a local process pool, or on a Dask cluster with ``--scheduler``
(``sweep.run_tasks``). ``--quick`` is a smaller run for checks (10 clips, 300 particles).
"""
from __future__ import annotations

import argparse
import math
import platform
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from .. import __version__
from ..models import reaching
from . import human_like, jsonio, output_folder, sweep
from .paper_figures import draw_active, draw_posterior, draw_response_times
from .sweep import ACTIVE_FRAME, FPS, HOLD, PAPER_CONDITIONS, THRESHOLDS, Task

PAPER_METHODS = ("smc", "bootstrap", "ideal")
REPERTOIRE = {"grid/no-switch": ("bootstrap", "bootstrap-plain", "smc", "ideal"),
              "grid/switch": ("bootstrap", "bootstrap-plain", "smc")}
ACTIVE_METHOD = "bootstrap"          # the paper's filter, for the active-model figure
FIGURE_CONDITION = "complex/switch"
PAPER = {
    "particles": "The number of particles in all experiments was set to 500.",
    "rule": "the model having the probability above a fixed threshold (0.7) for at least 200ms (5 frames) is "
            "elected as the winning model",
    "faster": "our system responds (on average) faster than human participants",
    "simple_switch": "human users outperform the system in the simple tasks with novel actions",
    "early": "the recognition of the goal-directed action ... is usually achieved long before the action is "
             "terminated",
    "active": "after approximately twenty time steps the number of active models (i.e. those that have associated "
              "at least one particle) is only 5% of the total number of models",
}


@dataclass(frozen=True)
class Settings:
    """Everything a run depends on (recorded in ``results.json``)."""

    clips: int = 30
    particles: int = 500
    repertoire_clips: int = 30
    seed: int = 0
    thresholds: tuple = THRESHOLDS
    hold: int = HOLD
    quick: bool = False
    inverse: str | None = "second_order"    # the human-like condition's inverse model (None: none)


QUICK = Settings(clips=10, particles=300, repertoire_clips=10, quick=True)


def plan(settings: Settings) -> list[Task]:
    """The tasks of a run: the four paper conditions x ``PAPER_METHODS``, then the large repertoire."""
    tasks = []
    for name in PAPER_CONDITIONS:
        for method in PAPER_METHODS:
            tasks.append(Task(name, method, 1 if method == "ideal" else settings.particles, settings.seed,
                              settings.clips, settings.thresholds, settings.hold, keep_posteriors=True))
    for name, methods in REPERTOIRE.items():
        for method in methods:
            tasks.append(Task(name, method, 1 if method == "ideal" else settings.particles, settings.seed,
                              settings.repertoire_clips, settings.thresholds, settings.hold))
    return tasks + human_like.plan(settings)


# -- aggregation ----------------------------------------------------------------------------------------------------
def method_record(result: dict) -> dict:
    """Per-clip responses, per-threshold summary rows and the active-model fraction over time of one task."""
    thresholds = result["task"]["thresholds"]
    record = {"engine": result["engine"], "particles": result["task"]["particles"], "injections": result["injections"],
              "wall_time_s": result["wall_time_s"], "response_frames": result["responses"],
              "response_ms": {k: [None if r is None else 1000.0 * r / FPS for r in v]
                              for k, v in result["responses"].items()},
              "correct": result["correct"], "summary": {f"{t:g}": sweep.summarise(result, t) for t in thresholds},
              "active_fraction": None, "active_fraction_at_20": None}
    if result["active"] is not None:
        fraction = result["active"] / result["num_targets"]
        record["active_fraction"] = fraction.mean(0).tolist()
        record["active_fraction_p10_p90"] = np.quantile(fraction, [0.1, 0.9], axis=0).tolist()
        if fraction.shape[1] > ACTIVE_FRAME:
            record["active_fraction_at_20"] = float(fraction[:, ACTIVE_FRAME].mean())
        below = np.flatnonzero(fraction.mean(0) <= 0.05)
        record["first_frame_at_most_5_percent"] = int(below[0]) if below.size else None
        record["injections_per_clip"] = result["injections"] / fraction.shape[0]
    if result["posterior"] is not None:
        record["third_of_reach_correct"] = sweep.third_of_reach(result)
    return record


def aggregate(tasks: list[Task], results: list[dict]) -> dict:
    """Group task results by condition and method; add the SMC-minus-ideal differences."""
    conditions: dict = {}
    for task, result in zip(tasks, results):
        cond = sweep.condition(task.condition)
        entry = conditions.setdefault(human_like.condition_key(task.condition, task.inverse), {
            "num_targets": cond.num_targets, "switch": cond.switch, "frames": cond.frames, "layout": cond.layout,
            "targets": cond.targets().tolist(), "clips": result["clips"], "inverse": task.inverse, "methods": {}})
        entry["methods"][task.method] = method_record(result)
    for entry in conditions.values():
        methods = entry["methods"]
        for method in ("smc", "bootstrap"):
            if method in methods and "ideal" in methods:
                entry[f"{method}_minus_ideal"] = sweep.difference(methods[method], methods["ideal"])
    return conditions


def figure_data(tasks: list[Task], results: list[dict], threshold: float = 0.7) -> dict:
    """The Fig. 2 clip (the first whose SMC decision ends right) and the condition's correct-rate curves."""
    by_method = {t.method: r for t, r in zip(tasks, results) if t.condition == FIGURE_CONDITION
                 and t.inverse == "potential"}
    smc, ideal = by_method["smc"], by_method["ideal"]
    key = f"{threshold:g}"
    index = next((b for b, ok in enumerate(smc["correct"][key]) if ok), 0)
    _, clips = sweep.make_clips(sweep.condition(FIGURE_CONDITION), len(smc["clips"]), smc["task"]["seed"])
    goals = [clip.goal for clip in clips]
    return {"condition": FIGURE_CONDITION, "clip": index, "rule": "first clip whose SMC decision at the end is right",
            "threshold": threshold, "smc_posterior": smc["posterior"][index].tolist(),
            "ideal_posterior": ideal["posterior"][index].tolist(),
            "correct_rate": {m: sweep.correct_rate(r["posterior"], goals, threshold)
                             for m, r in (("smc", smc), ("ideal", ideal))}}


def parameters(settings: Settings) -> dict:
    from .. import inference

    novelty = inference.KLNovelty()
    return {"settings": asdict(settings), "fps": FPS, "active_frame": ACTIVE_FRAME,
            "clip_seed_rule": "clip k of condition c: numpy.random.default_rng([seed, c.code, k]); goal, switch goal, "
                              "then demonstrators.human_reach(..., seed=that generator)",
            "filter_seed": "msp.compile(..., seed=seed), all clips of a task in one batched run",
            "conditions": {name: asdict(c) for name, c in sweep.CONDITIONS.items()},
            "methods": {name: dict(spec) for name, spec in sweep.METHODS.items()},
            "reaching_model": {**reaching.DEFAULTS, "x0": list(reaching.DEFAULTS["x0"])},
            "novelty": {"detector": repr(novelty), "calibrated_thresholds": dict(type(novelty).calibrated)},
            "ideal_observer": {"no_switch": "msp.exact(reaching.build(targets)) (Kalman bank)",
                               "switch": "intentions.SwitchTimeBank over sequences [a] and [a, b]",
                               "switch_probability": sweep.SWITCH_PROBABILITY, "switch_mean_s": sweep.SWITCH_MEAN_S,
                               "progress": "hazard"},
            "response_rule": "first frame at which the final goal has led (above threshold, unique maximum) for "
                             "hold consecutive frames, all at or after the switch frame (0 without a switch)",
            "accuracy_rule": "the decision in force at the last frame is the final goal"}


def _git(*args) -> str | None:
    try:
        return subprocess.run(["git", *args], capture_output=True, text=True, timeout=10,
                              cwd=Path(__file__).parent).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None


def provenance() -> dict:
    status = _git("status", "--porcelain", "--untracked-files=no")
    return {"command": sys.argv, "motorsim_ppl": __version__, "commit": _git("rev-parse", "HEAD") or None,
            "uncommitted_changes": None if status is None else bool(status), "python": platform.python_version(),
            "torch": torch.__version__, "numpy": np.__version__, "machine": platform.machine()}


# -- report ---------------------------------------------------------------------------------------------------------
def _num(value, digits: int = 0, scale: float = 1.0) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    return f"{value * scale:.{digits}f}"


def _row(record: dict, threshold: float) -> dict:
    return record["summary"][f"{threshold:g}"]


def response_table(conditions: dict, threshold: float = 0.7) -> list[str]:
    """Markdown: response times (SMC vs ideal observer) per condition at ``threshold``."""
    lines = ["| condition | SMC ms (frames) | ideal observer ms (frames) | SMC − ideal, paired (ms ± s.e.m.) | "
             "paper's bootstrap ms | accuracy SMC / ideal / bootstrap | decided before movement end SMC / ideal |",
             "|---|---|---|---|---|---|---|"]
    for name in PAPER_CONDITIONS:
        entry = conditions[name]
        smc, ideal, boot = (_row(entry["methods"][m], threshold) for m in ("smc", "ideal", "bootstrap"))
        diff = entry["smc_minus_ideal"][f"{threshold:g}"]
        lines.append(
            f"| {name} | {_num(smc['mean_response_ms'])} ± {_num(smc['sem_response_ms'])} "
            f"({_num(smc['mean_response_frames'], 1)}) | {_num(ideal['mean_response_ms'])} ± "
            f"{_num(ideal['sem_response_ms'])} ({_num(ideal['mean_response_frames'], 1)}) | {_num(diff['mean_ms'])} ± "
            f"{_num(diff['sem_ms'])} (n = {diff['paired_clips']}) | {_num(boot['mean_response_ms'])} | "
            f"{_num(smc['accuracy'], 2)} / {_num(ideal['accuracy'], 2)} / {_num(boot['accuracy'], 2)} | "
            f"{_num(smc['before_end_fraction'], 2)} / {_num(ideal['before_end_fraction'], 2)} |")
    return lines


def threshold_table(conditions: dict, thresholds) -> list[str]:
    """Markdown: paired filter-minus-ideal response times (ms ± s.e.m.) per condition and threshold."""
    lines = ["| condition | filter | " + " | ".join(f"{t:g}" for t in thresholds) + " |",
             "|---|---|" + "---|" * len(thresholds)]
    for name in PAPER_CONDITIONS:
        for method in ("smc", "bootstrap"):
            cells = [f"{_num(d['mean_ms'])} ± {_num(d['sem_ms'])}"
                     for d in (conditions[name][f"{method}_minus_ideal"][f"{t:g}"] for t in thresholds)]
            lines.append(f"| {name} | {method} | " + " | ".join(cells) + " |")
    return lines


def active_table(conditions: dict) -> list[str]:
    """Markdown: active share at frame 20 (models), first frame the mean share is <= 5%, injections per clip."""
    methods = ("bootstrap", "bootstrap-plain", "smc")
    lines = [f"| condition (goals) | {' | '.join(methods)} |", "|---|" + "---|" * len(methods)]
    for name in (*REPERTOIRE, *PAPER_CONDITIONS):
        entry = conditions[name]
        cells = []
        for method in methods:
            record = entry["methods"].get(method)
            value = None if record is None else record["active_fraction_at_20"]
            if value is None:
                cells.append("–")
                continue
            first = record["first_frame_at_most_5_percent"]
            cells.append(f"{100 * value:.1f}% ({value * entry['num_targets']:.1f} models); ≤ 5% from frame "
                         f"{'–' if first is None else first}; {record['injections_per_clip']:.1f} injections/clip")
        lines.append(f"| {name} ({entry['num_targets']}) | " + " | ".join(cells) + " |")
    return lines


def claims_table(conditions: dict, settings: Settings) -> list[str]:
    """The paper's statements beside our measurements (threshold 0.7)."""
    diffs = [conditions[n]["smc_minus_ideal"]["0.7"]["mean_ms"] for n in PAPER_CONDITIONS]
    early = [_row(conditions[n]["methods"]["smc"], 0.7)["before_end_fraction"] for n in PAPER_CONDITIONS]
    grid = [conditions[n]["methods"][ACTIVE_METHOD]["active_fraction_at_20"] for n in REPERTOIRE]
    plain = [conditions[n]["methods"]["bootstrap-plain"]["active_fraction_at_20"] for n in REPERTOIRE]
    third = [conditions[n]["methods"]["smc"].get("third_of_reach_correct") for n in PAPER_CONDITIONS
             if not conditions[n]["switch"]]
    simple = conditions["simple/switch"]["smc_minus_ideal"]["0.7"]
    return [
        "| the paper | ours |", "|---|---|",
        f"| \"{PAPER['particles']}\" | {settings.particles} particles per clip |",
        f"| \"{PAPER['rule']}\" | the same rule (threshold 0.7, hold {settings.hold} frames = 200 ms) |",
        f"| \"{PAPER['faster']}\" (no human data here) | SMC − ideal observer at 0.7, mean over the four conditions: "
        f"{_num(float(np.nanmean(diffs)))} ms (per condition {', '.join(_num(d) for d in diffs)} ms) |",
        f"| \"{PAPER['simple_switch']}\" | simple/switch: SMC − ideal = {_num(simple['mean_ms'])} ± "
        f"{_num(simple['sem_ms'])} ms (positive: the switch-aware ideal observer is faster) |",
        f"| \"{PAPER['early']}\" | SMC decisions made before the movement ends: "
        f"{', '.join(f'{n} {_num(e, 2)}' for n, e in zip(PAPER_CONDITIONS, early))} |",
        f"| \"{PAPER['active']}\" | 121 candidate goals, frame {ACTIVE_FRAME}, paper's filter (bootstrap, prior "
        f"allocation, KL novelty): {', '.join(f'{100 * g:.1f}%' for g in grid)} (no-switch, switch); without novelty "
        f"{', '.join(f'{100 * g:.1f}%' for g in plain)} |",
        f"| (REFERENCES: humans name the target in ≥ 70% of reaches within the first third) | SMC posterior argmax "
        f"right one third into the reach: {', '.join(_num(t, 2) for t in third)} (simple, complex; no switch) |"]


def report(results: dict) -> str:
    settings, conditions = Settings(**{**results["parameters"]["settings"],
                                       "thresholds": tuple(results["parameters"]["settings"]["thresholds"])}), \
        results["conditions"]
    run = results["run"]
    lines = [
        "# Reproduction: Dindo, Zambuto & Pezzulo (2011), §3", "",
        f"`{' '.join(['motorsim', *run['command'][1:]]) if run['command'] else 'motorsim reproduce'}` — "
        f"{'quick run, ' if settings.quick else ''}{settings.clips} clips per condition, {settings.particles} "
        f"particles, seed {settings.seed}, {run['wall_time_s']:.0f} s wall time (commit {run['commit'] or '?'}"
        f"{' with uncommitted changes' if run.get('uncommitted_changes') else ''}). "
        "Every number below is in `results.json`, with the seeds and parameters that regenerate it.", "",
        "## Set-up, and what differs from the paper", "",
        "* **Clips**: synthetic human-like reaches (`demonstrators.human_reach`: minimum-jerk, lateral wobble, tremor, "
        "1 cm measurement noise) at 25 fps; no-switch clips 38 frames (1.5 s, the paper's mean), switch clips 56 "
        "frames so the corrective reach (switch at 35–55% of the movement) can finish. Simple = 2 targets, complex = "
        f"5 targets on an arc. {settings.clips} clips per condition (the paper: 30 clips over the four groups).",
        "* **SMC recognizer**: `msp.compile(reaching.build(targets), particles=P, novelty=msp.inference.KLNovelty())` "
        "with the compile defaults (Rao-Blackwellised, stratified slice 0). *Paper's bootstrap*: "
        "`proposal='bootstrap', allocation='prior'` with the same novelty detector.",
        "* **Ideal observer** (we have no participants): the exact posterior. Without a switch, `msp.exact` on the "
        "paper's model (a Kalman bank, one filter per goal). With a switch the static-goal posterior cannot follow "
        "the change and the IMM filter (`msp.exact(..., approximate=True)`) is only approximate, so we use the exact "
        "posterior of a model that allows one switch at an unknown frame: `intentions.SwitchTimeBank` over goal "
        f"sequences `[a]` and `[a, b]` (p(switch) = {sweep.SWITCH_PROBABILITY}, constant hazard, mean "
        f"{sweep.SWITCH_MEAN_S} s), one Kalman filter per (sequence, switch frame).",
        "* **Response time**: frames from the first frame until the final goal has led (above the threshold, unique "
        "maximum) for 5 consecutive frames, the run lying after the switch in switch clips; accuracy: the decision "
        "in force at the last frame is the final goal. Means are over the clips with a response.",
        "* **Active models**: the paper's count (models holding at least one particle) is only informative with many "
        "models, so it is measured on a table of 121 candidate goals (11 × 11 grid, 10 × 6 cm apart) with the "
        "paper's filter: bootstrap proposal and particles drawn from the prior. Stratified allocation (our default) "
        "starts every goal with particles by design, and a Rao-Blackwellised particle keeps far fewer goals "
        "eliminated, so for them \"active\" measures something else; both are shown for contrast.", "",
        "## Response times at threshold 0.7", "", *response_table(conditions), "",
        "## Filter − ideal observer across thresholds (ms, paired; Fig. 3 analogue)", "",
        *threshold_table(conditions, settings.thresholds), "",
        f"## Active models after {ACTIVE_FRAME} frames (share of models holding a particle, mean over clips)", "",
        *active_table(conditions), "",
        "## The paper's claims beside ours", "", *claims_table(conditions, settings), "",
        f"## Human-like inverse model ({settings.inverse}) beside the paper's potential field", "",
        "Same clips; each model's SMC recognizer and the exact ideal observer of that model (`docs/inverse.md`).", "",
        *human_like.table(conditions, settings.inverse), "",
        "## Reading the numbers", "",
        "* The ideal observer is exact for *its* model (potential-field reaches, one switch at most), not for the "
        "clips (minimum-jerk reaches with wobble), so a filter can respond faster or more accurately than it; the "
        "paired differences say how far the SMC recognizer is from the exact answer of the same generative model.",
        "* With no more goals than particles, stratified allocation plus Rao-Blackwellisation makes the default SMC "
        "a Kalman bank until resampling and novelty injections act: hence differences of 0 ± 0 without a switch.",
        "* A novelty injection redraws a fifth of the particles' goals from the prior, so every injection "
        "re-activates many models for a few frames; the injections/clip column counts them (no-switch clips "
        "included: those are false alarms). The resampling-only count is the bootstrap-plain column.",
        "* Response times are means over the clips with a response; the accuracy column gives the misses.", "",
        "## Figures", "",
        "* `fig2_posterior.png`: one complex/switch clip, SMC (solid) and ideal observer (dashed) posteriors with "
        "their decisions; below, over all complex/switch clips, the share whose decision in force is right (the "
        "paper's green curve for participants) or wrong/undecided (blue); the reach.",
        "* `fig3_response_times.png`: response time against threshold per condition; SMC − ideal observer.",
        "* `active_models.png`: share of models holding a particle over time, 121 goals and the paper's conditions.",
    ]
    return "\n".join(lines) + "\n"


# -- the command ----------------------------------------------------------------------------------------------------
def settings_from(args) -> Settings:
    base = QUICK if args.quick else Settings()
    changes = {"seed": args.seed, "inverse": None if getattr(args, "inverse", None) == "none" else
               getattr(args, "inverse", "second_order")}
    if args.clips is not None:
        changes.update(clips=args.clips, repertoire_clips=args.clips)
    if args.particles is not None:
        changes["particles"] = args.particles
    return replace(base, **changes)


def reproduce(settings: Settings, out: Path, scheduler=None, workers: int | None = None, progress: bool = True) -> dict:
    """Run the experiment, write ``results.json``, the figures and ``report.md`` to ``out``; return the results."""
    started = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    tasks = plan(settings)
    results = sweep.run_tasks(tasks, scheduler=scheduler, workers=workers, progress=progress, description="reproduce")
    conditions = aggregate(tasks, results)
    data = figure_data(tasks, results)
    draw_posterior(out / "fig2_posterior.png", data, settings.seed, settings.particles)
    draw_response_times(out / "fig3_response_times.png", conditions, settings.thresholds)
    draw_active(out / "active_models.png", conditions, REPERTOIRE, ACTIVE_METHOD)
    record = {"parameters": parameters(settings), "conditions": conditions, "figure2": data,
              "table": [row for task_result in results for row in
                        (sweep.summarise(task_result, t) for t in settings.thresholds)],
              "figures": ["fig2_posterior.png", "fig3_response_times.png", "active_models.png"],
              "run": {**provenance(), "scheduler": None if scheduler is None else str(scheduler),
                      "wall_time_s": time.perf_counter() - started}}
    jsonio.write(out / "results.json", record)   # strict JSON (RFC 8259): NaN -> null
    (out / "report.md").write_text(report(record))
    return record


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def add_parser(subparsers):
    parser = subparsers.add_parser("reproduce", help="reproduce the paper's experiment (results.json, figures, report)",
                                   description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="a small run: 10 clips per condition, 300 particles")
    parser.add_argument("--out", default="reproduce-out", help="output folder (default: reproduce-out)")
    parser.add_argument("--clips", type=_positive, default=None, help="clips per condition (default: 30; quick: 10)")
    parser.add_argument("--particles", type=_positive, default=None, help="SMC particles (default: 500; quick: 300)")
    parser.add_argument("--scheduler", default=None, help="Dask scheduler address (default: local process pool)")
    parser.add_argument("--workers", type=int, default=None,
                        help="local worker processes (default: one per core; 0: run in this process)")
    parser.add_argument("--seed", type=int, default=0, help="seed of clips and filters (default: 0)")
    parser.add_argument("--inverse", choices=["second_order", "minimum_jerk", "none"], default="second_order",
                        help="the human-like condition's inverse model (default: second_order; none: skip it)")
    parser.set_defaults(func=run)
    return parser


def run(args) -> int:
    settings = settings_from(args)
    out = output_folder(args.out, "reproduce")
    if out is None:
        return 1
    record = reproduce(settings, out, scheduler=args.scheduler, workers=args.workers)
    print("\n".join(response_table(record["conditions"])))
    print(f"wrote {out / 'results.json'}, {', '.join(record['figures'])} and report.md in "
          f"{record['run']['wall_time_s']:.1f} s")
    return 0


__all__ = ["QUICK", "Settings", "add_parser", "aggregate", "plan", "report", "reproduce", "run"]
