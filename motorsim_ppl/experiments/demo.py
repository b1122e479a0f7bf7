"""``motorsim demo``: watch the reaching model recognise a human-like reach.

A minimum-jerk reach toward one of ``--targets`` objects (with ``--switch``, a
change of goal mid-reach) is filtered online by SMC on the paper's reaching
model and by the exact Kalman bank. The demo prints a per-frame summary and the
decision of the 0.7-for-5-frames rule, and writes ``DIR/demo.png`` (top: the
posterior of every goal over time, SMC solid, exact dashed, threshold and
decision marks; bottom: the hand path, targets and the particle cloud at a few
frames) and ``DIR/summary.json``.

The particle cloud shows ``x`` as the filter holds it: for ``bootstrap`` and
``optimal`` the particles' sampled positions; for the default
Rao-Blackwellised method, where each particle carries a Kalman mean and
covariance of ``x`` instead of a position, one draw from each particle's
Gaussian. Clouds are resampled by weight for display, so density is posterior
mass.

With ``--switch`` the filter gets ``novelty=msp.inference.KLNovelty()`` (paper
§2.3: re-inject particles when the observations leave the particle cloud) when
``msp.inference`` provides it, else none. The exact posterior is the Kalman bank
of the paper's static-goal model: it follows a switch only as far as a single
goal can explain the whole path.

Shapes: observations ``z`` ``(T, 2)``, posterior ``(T, K)``, clouds ``(P, 2)``.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

import motorsim_ppl as msp

from ..models import demonstrators, inverse, reaching
from ..readout.recognition import recognize
from . import jsonio, output_folder
from .plots import goal_colors, new_figure, plot_posterior, plot_reach

PROPOSALS = ("auto", "rao_blackwell", "optimal", "bootstrap")
CLOUD_FRAMES = 4
LONG_RUN = 200_000          # particles x frames above which a progress bar is shown


def _count(low: int, high: int | None = None):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < low or (high is not None and value > high):
            bound = f"between {low} and {high}" if high is not None else f"at least {low}"
            raise argparse.ArgumentTypeError(f"must be {bound}, got {value}")
        return value
    return parse


def add_parser(subparsers):
    parser = subparsers.add_parser("demo", help="recognise a simulated human reach (writes a figure)",
                                   description=__doc__.split("\n\n")[1], epilog="\n\n".join(__doc__.split("\n\n")[2:4]),
                                   formatter_class=argparse.RawTextHelpFormatter)
    parser.add_argument("--out", default="demo-out", help="output folder (default: demo-out)")
    parser.add_argument("--targets", type=_count(2, 10), default=5, help="number of targets, 2-10 (default: 5)")
    parser.add_argument("--switch", action=argparse.BooleanOptionalAction, default=False,
                        help="change goal mid-reach (default: no)")
    parser.add_argument("--particles", type=_count(1), default=500, help="SMC particles (default: 500)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the clip and the filter (default: 0)")
    parser.add_argument("--proposal", choices=PROPOSALS, default="auto",
                        help="SMC method; auto = the best the model admits (Rao-Blackwellised)")
    parser.add_argument("--frames", type=_count(2), default=None,
                        help="clip length in frames at 25 fps (default: 38, or 50 with --switch)")
    parser.add_argument("--inverse", choices=reaching.INVERSE_MODELS, default="potential",
                        help="the recognizer's inverse model (default: potential, the paper's);\n"
                             "speed.png shows the demonstrator's speed beside every model's")
    parser.add_argument("--intentions", action="store_true",
                        help="the intention hierarchy instead: one two-reach demonstration per intention,\n"
                             "intention posterior above the action posterior (intentions.png; use\n"
                             "--particles 2000 for the issue's setting)")
    parser.set_defaults(func=run)
    return parser


def make_clip(num_targets: int, switch: bool, seed: int, frames: int | None):
    """Targets ``(K, 2)`` and a human-like clip toward a goal drawn from ``seed`` (and a second goal)."""
    rng = np.random.default_rng(seed)
    targets = demonstrators.layout(num_targets)
    goal = int(rng.integers(num_targets))
    switch_to = int(rng.choice([k for k in range(num_targets) if k != goal])) if switch else None
    frames = frames or (50 if switch else 38)
    clip = demonstrators.human_reach(targets, goal, frames=frames, switch_to=switch_to, seed=rng)
    return targets, clip


def compile_filter(net, args):
    # The novelty hook is a one-line switch: on for goal switches once KLNovelty exists.
    novelty = msp.inference.KLNovelty() if args.switch and hasattr(msp.inference, "KLNovelty") else None
    options = {"auto": {}, "rao_blackwell": {"rao_blackwellize": True}}.get(args.proposal,
                                                                           {"proposal": args.proposal})
    return msp.compile(net, particles=args.particles, seed=args.seed, novelty=novelty, **options)


def particle_cloud(state, generator: np.random.Generator):
    """Positions ``(P, 2)`` and goals ``(P,)`` of the particles, resampled by weight for display."""
    particles = state.particles
    weights = torch.exp(state.log_weights[0]).double().numpy()
    goals = particles.values["i"][0].numpy()
    if "x" in particles.values:
        points = particles.values["x"][0].double().numpy()
    else:
        part = particles.layout["x"]
        mean = particles.gaussian[0][0][:, part].double()
        cov = particles.gaussian[1][0][:, part, part].double()
        jitter = 1e-12 * torch.eye(mean.shape[-1], dtype=torch.float64)
        noise = torch.as_tensor(generator.standard_normal(mean.shape))
        points = (mean + (torch.linalg.cholesky(cov + jitter) @ noise.unsqueeze(-1)).squeeze(-1)).numpy()
    index = generator.choice(len(weights), size=len(weights), p=weights / weights.sum())
    return points[index], goals[index]


def filter_online(smc, clip, cloud_frames, seed: int):
    """Run ``smc`` frame by frame; returns the posterior ``(T, K)``, active counts ``(T,)`` and clouds.

    The frames where novelty detection injected particles are kept in ``filter_online.injections``.
    """
    from tqdm.auto import tqdm

    frames = clip.z.shape[0]
    generator = np.random.default_rng(seed)
    state, posterior, active, clouds = smc.init(), [], [], []
    filter_online.injections = []
    steps = tqdm(range(frames), desc="smc", unit="frame", disable=smc.num_particles * frames < LONG_RUN)
    for t in steps:
        state = smc.step(state, {"z": clip.z[t]})
        info = getattr(state, "info", None) or {}   # the exact bank's state has no step info
        if info.get("injections"):
            filter_online.injections.append(t)
        marginal = state.marginal("i").double()
        posterior.append(marginal.numpy())
        active.append(int((marginal > 0).sum()))
        if t in cloud_frames:
            clouds.append((t, *particle_cloud(state, generator)))
    return np.stack(posterior), np.array(active), clouds


def describe(recognition, label: str) -> list[str]:
    if not recognition.decided:
        return [f"{label}: no decision (no goal stayed above {recognition.threshold:g} for "
                f"{recognition.hold} frames)"]
    lines = []
    for n, decision in enumerate(recognition.decisions):
        verb = "recognized" if n == 0 else "re-decided:"
        lines.append(f"{label}: {verb} goal {decision.action} at frame {decision.frame}, "
                     f"{decision.response_ms:.0f} ms")
    return lines


def frame_table(posterior, exact, active) -> list[str]:
    lines = ["frame    ms  smc goal  p(smc)  exact goal  p(exact)  active"]
    for t in range(posterior.shape[0]):
        k, e, ms = int(posterior[t].argmax()), int(exact[t].argmax()), round(t * 1000 / demonstrators.FPS)
        lines.append(f"{t:5d} {ms:5d} {k:9d} {posterior[t, k]:7.3f} {e:11d} {exact[t, e]:9.3f} {active[t]:7d}")
    return lines


def final_verdict(clip, recognition) -> str | None:
    """With a goal switch: whether SMC's last decision named the final goal, in words (``None`` without one)."""
    if clip.switch_frame is None:
        return None
    last = recognition.decisions[-1] if recognition.decisions else None
    if last is None:
        return f"SMC never decided; the final goal was {clip.final_goal}"
    if last.action == clip.final_goal:
        return f"SMC followed the switch: final decision goal {last.action} at frame {last.frame}"
    return f"SMC MISSED the final goal {clip.final_goal}: its last decision stayed on goal {last.action}"


def draw(path: Path, targets, clip, posterior, exact, recognition, exact_recognition, clouds, title: str,
         injections=()):
    colors = goal_colors(len(targets))
    figure = new_figure(figsize=(8.5, 9.5))
    top, bottom = figure.subplots(2, 1, height_ratios=[1.0, 1.4])
    plot_posterior(top, posterior, exact=exact, threshold=recognition.threshold, recognition=recognition,
                   exact_recognition=exact_recognition, switch_frame=clip.switch_frame, colors=colors)
    for n, frame in enumerate(injections):   # novelty detection re-injected particles here
        top.plot(frame, -0.015, marker="^", color="k", ms=6, ls="none", clip_on=False,
                 label="novelty injection" if n == 0 else None)
    if injections:
        top.legend(loc="center left", fontsize=8, frameon=False, bbox_to_anchor=(1.0, 0.5))
    verdict = final_verdict(clip, recognition)
    if verdict is not None:
        missed = "MISSED" in verdict or "never" in verdict
        top.text(0.01, 0.97, verdict, transform=top.transAxes, fontsize=9, va="top",
                 color="firebrick" if missed else "darkgreen", weight="bold" if missed else "normal")
    top.set_title(title, fontsize=10)
    switch_to = clip.final_goal if clip.switch_frame is not None else None
    plot_reach(bottom, targets, path=clip.path, observations=clip.z, clouds=clouds, goal=int(clip.goal[0]),
               switch_to=switch_to, colors=colors, start=clip.path[0])
    figure.savefig(path, dpi=110)


def run(args) -> int:
    if args.intentions:
        from .intentions_demo import run_intentions_demo

        return run_intentions_demo(args)
    started = time.perf_counter()
    out = output_folder(args.out, "demo")
    if out is None:
        return 1
    targets, clip = make_clip(args.targets, args.switch, args.seed, args.frames)
    net = reaching.build(targets, inverse=args.inverse)
    smc = compile_filter(net, args)
    frames = clip.z.shape[0]
    cloud_frames = set(np.linspace(1, max(1, min(frames - 1, clip.end_frame)), CLOUD_FRAMES).round().astype(int))
    posterior, active, clouds = filter_online(smc, clip, cloud_frames, args.seed)
    exact = msp.exact(net).run(clip.observations).marginal("i").numpy()
    recognition, exact_recognition = recognize(posterior), recognize(exact)
    truth = f"true goal {int(clip.goal[0])}"
    if clip.switch_frame is not None:
        truth += f", switching to {clip.final_goal} at frame {clip.switch_frame}"
    print("\n".join(frame_table(posterior, exact, active)))
    print(f"{args.targets} targets, {truth}; SMC {smc.method} with {args.particles} particles"
          f"{' + novelty' if smc.engine.novelty is not None else ''}")
    print("\n".join(describe(recognition, "smc") + describe(exact_recognition, "exact")))
    title = (f"{args.targets} targets, {truth}; {args.inverse} inverse model\nSMC ({smc.method}, "
             f"{args.particles} particles) solid, exact dashed")
    verdict = final_verdict(clip, recognition)
    if verdict is not None:
        print(verdict)
    draw(out / "demo.png", targets, clip, posterior, exact, recognition, exact_recognition, clouds, title,
         injections=filter_online.injections)
    draw_speed(out / "speed.png", targets, clip, args.inverse)
    summary = summary_record(args, smc, clip, recognition, exact_recognition, posterior, exact)
    jsonio.write(out / "summary.json", summary, indent=2)   # strict JSON: NaN -> null
    print(f"wrote {out / 'demo.png'}, {out / 'speed.png'} and {out / 'summary.json'} in "
          f"{time.perf_counter() - started:.1f} s")
    return 0


def speed_profiles(targets, clip, frames: int | None = None) -> dict:
    """Speed ``(T - 1,)`` in m/s of the demonstrator's true path and of every inverse model's noise-free path
    toward the clip's first goal (minimum jerk: the grid's middle duration and onset).

    The true path carries the demonstrator's i.i.d. tremor (2 mm a frame, ~0.07 m/s of speed noise),
    so it is averaged over 5 frames (edges padded) before differencing.
    """
    frames = frames or clip.z.shape[0]
    hand = inverse.Hand(np.asarray(targets, dtype=np.float64), np.asarray(clip.path[0]), 0.0, 0.0, 0.0,
                        1 / demonstrators.FPS)
    padded = np.pad(clip.path[:frames], ((2, 2), (0, 0)), mode="edge")
    paths = {"demonstrator": np.stack([padded[t:t + 5].mean(0) for t in range(frames)])}
    for name in reaching.INVERSE_MODELS:
        paths[name] = inverse.inverse_model(name).mean_path(hand, int(clip.goal[0]), frames)
    return {name: np.linalg.norm(np.diff(path, axis=0), axis=-1) * demonstrators.FPS for name, path in paths.items()}


def draw_speed(path: Path, targets, clip, chosen: str):
    """The demonstrator's speed profile beside each inverse model's prediction (the chosen one bold)."""
    speeds = speed_profiles(targets, clip)
    figure = new_figure(figsize=(7.5, 4.0))
    axis = figure.subplots()
    times = (np.arange(1, clip.z.shape[0]) - 0.5) / demonstrators.FPS
    styles = {"demonstrator": dict(color="black", lw=2.5, label="demonstrator (true path, 5-frame mean)"),
              "potential": dict(color="tab:red", ls="--", label="potential field (paper)"),
              "second_order": dict(color="tab:blue", ls="-.", label="second order"),
              "minimum_jerk": dict(color="tab:green", ls=":", label="minimum jerk (Hoff & Arbib)")}
    for name, speed in speeds.items():
        style = dict(styles[name])
        style["lw"] = style.get("lw", 2.5 if name == chosen else 1.4)
        if name == chosen:
            style["label"] += " (recognizer)"
        axis.plot(times, speed, **style)
    if clip.switch_frame is not None:
        axis.axvline(clip.switch_frame / demonstrators.FPS, color="grey", lw=0.8, ls="--", label="goal switch")
    axis.set_xlabel("time (s)")
    axis.set_ylabel("hand speed (m/s)")
    axis.set_title(f"speed toward goal {int(clip.goal[0])}: demonstrator vs each inverse model's noise-free "
                   f"prediction", fontsize=9)
    axis.legend(fontsize=8)
    figure.savefig(path, dpi=110)


def summary_record(args, smc, clip, recognition, exact_recognition, posterior, exact) -> dict:
    def decisions(result):
        return [{"goal": d.action, "frame": d.frame, "ms": d.response_ms} for d in result.decisions]

    total_variation = 0.5 * np.abs(posterior - exact).sum(-1)
    return {"targets": args.targets, "particles": args.particles, "seed": args.seed, "method": smc.method,
            "inverse": args.inverse,
            "novelty": smc.engine.novelty is not None, "frames": int(clip.z.shape[0]),
            "true_goal": int(clip.goal[0]), "final_goal": clip.final_goal, "switch_frame": clip.switch_frame,
            "smc_decisions": decisions(recognition), "exact_decisions": decisions(exact_recognition),
            "mean_total_variation": float(total_variation.mean())}


__all__ = ["add_parser", "draw_speed", "make_clip", "particle_cloud", "run", "speed_profiles"]
