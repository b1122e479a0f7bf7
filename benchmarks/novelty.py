"""Novelty detection on human-like feints (issue 5): every detector against the Sticky baseline.

    python benchmarks/novelty.py [--clips 100] [--targets 2 5] [--methods rao_blackwell bootstrap optimal optimal_iid]
                                 [--detectors none sticky kl particle_kl surprise ess] [--frames 55]
                                 [--markdown BENCHMARKS.md] [--json novelty.json]

For each number of targets, ``--clips`` human-like reaches whose goal changes
between 35% and 55% of the movement (``demonstrators.human_reach(switch_to=...)``,
the new goal uniform among the others) and as many without a change, all
filtered with 500 particles as ``B`` independent streams of one run. Clips are
``--frames`` long (55 frames, 2.2 s, holds the corrective movement, which ends
by 1.98 s, plus a rest; the paper's 38-frame clips cut many corrections short).

Figures per (targets, method, detector):

* recovery: share of feints whose *last* decision of the 0.7-for-5-frames rule
  is the new goal; latency: frames from the switch to that decision (median);
* static accuracy: share of reaches without a change whose last decision is the goal;
* false alarms: detector firings per frame on the reaches without a change;
* time per step: one stream, milliseconds per frame (median of 3 runs), on this machine.

Shapes: observations ``(B, T, 2)``, posteriors ``(B, T, K)``.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch
from speed_report import update_markdown  # one section writer for every benchmark

import motorsim_ppl as msp
from motorsim_ppl.experiments.compare import method_options
from motorsim_ppl.models import demonstrators, reaching

BEGIN, END = "<!-- benchmarks/novelty.py: begin -->", "<!-- benchmarks/novelty.py: end -->"
PARTICLES = 500
STAY = 0.95


# -- inputs ---------------------------------------------------------------------------
def clip_set(num_targets: int, count: int, switch: bool, seed: int, frames: int = 55):
    """``count`` human-like reaches among ``num_targets`` targets: ``(targets, clips)``."""
    return demonstrators.clip_set(num_targets, count, switch, seed, frames)


def detector(name: str):
    """A fresh detector with its default settings (``None`` for the baselines)."""
    from motorsim_ppl.inference import novelty

    return None if name in ("none", "sticky") else novelty.DETECTORS[name]()


def last_decisions(posterior) -> list:
    """The last decision per stream of the 0.7-for-5-frames rule: ``[(action, frame) or None]``."""
    recognize = getattr(msp, "recognize", None)
    if recognize is None:
        from motorsim_ppl.readout.recognition import recognize
    return [None if r.last is None else (r.last.action, r.last.frame) for r in recognize(posterior, 0.7, 5)]


# -- one condition ------------------------------------------------------------------------
def compile_for(targets, method: str, name: str, seed: int = 0):
    net = reaching.build(targets, stay=STAY if name == "sticky" else None)
    return msp.compile(net, particles=PARTICLES, seed=seed, novelty=detector(name), **method_options(method))


def evaluate(targets, feints, statics, method: str, name: str, seed: int = 0) -> dict:
    """The figures of one (method, detector) on the given clips (see the module docstring)."""
    feint = compile_for(targets, method, name, seed).run({"z": torch.stack([c.z for c in feints])})
    static = compile_for(targets, method, name, seed + 1).run({"z": torch.stack([c.z for c in statics])})
    recovered, latency = [], []
    for decision, clip in zip(last_decisions(feint.marginal("i")), feints):
        hit = decision is not None and decision[0] == clip.final_goal
        recovered.append(hit)
        if hit:
            latency.append(decision[1] - clip.switch_frame)
    correct = [d is not None and d[0] == c.final_goal for d, c in zip(last_decisions(static.marginal("i")), statics)]
    fired = static.extras.get("novelty_fired")
    false_alarms = float(fired[:, 1:].double().mean()) if fired is not None else 0.0
    return {"targets": len(targets), "frames": int(feints[0].z.shape[0]), "method": method, "detector": name,
            "clips": len(feints),
            "recovery": float(np.mean(recovered)), "latency_median": float(np.median(latency)) if latency else None,
            "latency_mean": float(np.mean(latency)) if latency else None, "static_accuracy": float(np.mean(correct)),
            "false_alarm_rate": false_alarms, "injections_per_feint": len(feint.injections) / len(feints),
            "active_models_end": float(feint.active_models("i")[:, -1].double().mean()),
            "ms_per_step": step_time(targets, method, name, feints[0])}


def reference(num_targets: int, frames: int, clips: int, seed: int = 0) -> list:
    """Rows for the exact static-goal posterior and the IMM filter on a Sticky goal, on the benchmark's clips."""
    targets, feints = clip_set(num_targets, clips, True, seed, frames)
    _, statics = clip_set(num_targets, clips, False, seed + 1000, frames)
    rows = []
    for method, net in (("exact", reaching.build(targets)), ("imm", reaching.build(targets, stay=STAY))):
        engine = msp.exact(net, approximate=method == "imm")
        feint, static = (engine.run({"z": torch.stack([c.z for c in cc])}) for cc in (feints, statics))
        decided = last_decisions(feint.marginal("i"))
        hits = [d is not None and d[0] == c.final_goal for d, c in zip(decided, feints)]
        latency = [d[1] - c.switch_frame for d, c, h in zip(decided, feints, hits) if h]
        static_decided = last_decisions(static.marginal("i"))
        correct = [d is not None and d[0] == c.final_goal for d, c in zip(static_decided, statics)]
        rows.append({"targets": num_targets, "frames": frames, "method": method, "detector": "-", "clips": clips,
                     "recovery": float(np.mean(hits)), "latency_median": float(np.median(latency)) if latency else None,
                     "static_accuracy": float(np.mean(correct)), "false_alarm_rate": 0.0,
                     "injections_per_feint": 0.0, "ms_per_step": float("nan")})
    return rows


def step_time(targets, method: str, name: str, clip, repeats: int = 3) -> float:
    """Milliseconds per frame for one stream (median of ``repeats`` runs)."""
    times = []
    for _ in range(repeats):
        smc = compile_for(targets, method, name)
        start = time.perf_counter()
        smc.run({"z": clip.z})
        times.append(1000 * (time.perf_counter() - start) / clip.z.shape[0])
    return statistics.median(times)


def interleaved_times(rows: list, repeats: int = 5) -> None:
    """Re-time every row's (method, detector) on one 5-target feint, interleaved so all share the load."""
    targets, clips = clip_set(5, 1, True, 99, 55)
    samples: dict = {(row["method"], row["detector"]): [] for row in rows}
    for _ in range(repeats):
        for method, name in samples:
            samples[(method, name)].append(step_time(targets, method, name, clips[0], repeats=1))
    for row in rows:
        row["ms_per_step"] = statistics.median(samples[(row["method"], row["detector"])])


# -- calibration --------------------------------------------------------------------------------
def calibrate(methods, names, clips: int = 50, frames: int = 55, seed: int = 7, quantile: float = 0.99) -> list:
    """Each detector's score quantile on reaches without a change, with injection switched off.

    The clips (2 and 5 targets, ``clips`` each) use their own seed, apart from the
    benchmark's; the ``quantile`` of the per-frame scores (frame 0 excluded) is the
    threshold at which the detector would fire on ``1 - quantile`` of such frames.
    """
    from motorsim_ppl.inference import novelty

    rows = []
    sets = [clip_set(k, clips, False, seed + k, frames) for k in (2, 5)]
    for method in methods:
        for name in names:
            scores = []
            for targets, statics in sets:
                probe = novelty.DETECTORS[name](threshold=float("inf"))
                net = reaching.build(targets)
                smc = msp.compile(net, particles=PARTICLES, seed=seed, novelty=probe, **method_options(method))
                trace = smc.run({"z": torch.stack([c.z for c in statics])}).extras["novelty_score"][:, 1:]
                scores.append(trace[torch.isfinite(trace)])
            pooled = torch.cat(scores).numpy()
            rows.append({"method": method, "detector": name, "quantile": quantile,
                         "threshold": float(np.quantile(pooled, quantile)),
                         "median": float(np.median(pooled))})
            print(rows[-1], flush=True)
    return rows


# -- report ----------------------------------------------------------------------------------
def table(rows: list) -> str:
    head = ("| targets | frames | method | detector | recovery | latency (frames, median) | static accuracy | "
            "false alarms / frame | injections / feint | ms / step |\n|---|---|---|---|---|---|---|---|---|---|\n")
    lines = []
    for r in rows:
        latency = "-" if r["latency_median"] is None else f"{r['latency_median']:.0f}"
        timing = "-" if math.isnan(r["ms_per_step"]) else f"{r['ms_per_step']:.1f}"
        lines.append(f"| {r['targets']} | {r.get('frames', 55)} | {r['method']} | {r['detector']} | "
                     f"{r['recovery']:.2f} | {latency} | "
                     f"{r['static_accuracy']:.2f} | {r['false_alarm_rate']:.3f} | {r['injections_per_feint']:.1f} | "
                     f"{timing} |")
    return head + "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--clips", type=int, default=100)
    parser.add_argument("--frames", type=int, default=55)
    parser.add_argument("--targets", type=int, nargs="+", default=[2, 5])
    parser.add_argument("--methods", nargs="+", default=["rao_blackwell", "bootstrap", "optimal"])
    parser.add_argument("--detectors", nargs="+", default=["none", "sticky", "kl", "particle_kl", "surprise", "ess"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--markdown", type=Path, default=None)
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--calibrate", action="store_true", help="print each detector's calibrated threshold")
    parser.add_argument("--render", type=Path, nargs="+", default=None,
                        help="only render the rows of earlier --json files into the table")
    parser.add_argument("--retime", action="store_true", help="with --render: re-time all rows interleaved")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.render:
        rows = [row for path in args.render for row in json.loads(path.read_text())]
        if args.retime:
            interleaved_times(rows)
        keys = sorted({(r["targets"], r.get("frames", 55)) for r in rows})
        rows += [row for targets, frames in keys for row in reference(targets, frames, rows[0]["clips"])]
        header = f"{rows[0]['clips']} feints and as many reaches without a change per row"
        if args.retime:
            header += "; ms / step re-timed on one 5-target feint, all rows interleaved"
        return report(rows, args, header=header)
    if args.calibrate:
        names = [n for n in args.detectors if n not in ("none", "sticky")]
        rows = calibrate(args.methods, names, frames=args.frames)
        if args.json:
            args.json.write_text(json.dumps(rows, indent=1))
        return 0
    rows = []
    for num_targets in args.targets:
        targets, feints = clip_set(num_targets, args.clips, True, args.seed, args.frames)
        _, statics = clip_set(num_targets, args.clips, False, args.seed + 1000, args.frames)
        for method in args.methods:
            for name in args.detectors:
                rows.append(evaluate(targets, feints, statics, method, name, args.seed))
                print(table(rows[-1:]).splitlines()[-1], flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return report(rows, args, header=f"{args.clips} feints and {args.clips} reaches without a change per row, "
                                     f"{args.frames} frames")


def report(rows: list, args, header: str) -> int:
    text = (f"### Novelty detection on human-like feints (`benchmarks/novelty.py`)\n\n{header}, {PARTICLES} "
            f"particles, Sticky stay={STAY}; timed with load average {os.getloadavg()[0]:.1f} and "
            f"{torch.get_num_threads()} torch thread(s).\n\n"
            "Recovery: feints whose last 0.7-for-5-frames decision is the new goal; latency: frames from the "
            "switch to it (negative: decided before the switch); static accuracy: reaches without a change "
            "whose last decision is the goal; false alarms: detector firings per frame on those. Detectors "
            "run with their calibrated defaults (`docs/novelty.md`); `none` is the paper's static-goal filter, "
            "`sticky` the switching transition `cpd.Sticky` it rejects. Reference rows, no particles: `exact` "
            "is the exact static-goal posterior (Kalman bank), `imm` the IMM filter on the Sticky goal.\n\n")
    for frames in sorted({r.get("frames", 55) for r in rows}, key=lambda f: (f != 55, f)):
        text += f"#### {frames}-frame clips\n\n{table([r for r in rows if r.get('frames', 55) == frames])}\n"
    print(text)
    if args.markdown:
        update_markdown(args.markdown, f"{BEGIN}\n{text}{END}\n", BEGIN, END)
    return 0


if __name__ == "__main__":
    sys.exit(main())
