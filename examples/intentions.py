"""Recognise a distal intention from a sequence of reaches, and stack a layer of your own on top.

Four intentions over four objects on a table; "pour" and "drink" both start by
reaching object 0, so only the second reach tells them apart, while "give" and
"store" are given away by their first reach::

    situation  (optional, --situation)  p(situation)            a layer written below, in 10 lines
    j          intention                p(j | situation)        static
    s_t, d_t   progress, time on step   duration hazard         discrete: the reaching block stays exact
    i_t        action                   = sequences[j][s_t]
    u, x, z    reaching layer           potential field toward targets[i_t], kinematics, noisy hand

A human-like demonstration (minimum-jerk reach, 200 ms dwell, second reach) is
filtered by SMC on the stacked network; ``--exact`` adds the exact answer of
the switch-time Kalman bank (``msp.exact`` refuses the model: ``s`` changes
over time, so its Kalman bank does not apply).

    python examples/intentions.py [--intention pour] [--particles 2000] [--seed 0] [--exact] [--situation]
"""
import argparse

import numpy as np

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.graph.layers import Layer, stack
from motorsim_ppl.models import demonstrators, intentions

SEQUENCES = {"pour": [0, 2], "drink": [0, 1], "give": [1, 3], "store": [2, 0]}
SITUATIONS = ("guest at the table", "tidying up")
INTENTIONS_GIVEN_SITUATION = np.array([[0.4, 0.4, 0.15, 0.05],     # a guest: pour or drink, rarely store
                                       [0.1, 0.1, 0.2, 0.6]])      # tidying up: mostly store


class Situation(Layer):
    """A new layer type: a static situation whose value is the context of the intention layer below."""

    interface = "c"

    def declare(self, scope):
        scope.node("c", msp.Discrete(len(SITUATIONS)), init=cpd.Table(np.full(len(SITUATIONS), 0.5)))


def build(situation: bool):
    targets = demonstrators.layout(len(SEQUENCES))
    if not situation:
        return targets, intentions.build(targets, SEQUENCES)
    upper = intentions.IntentionLayer(SEQUENCES, len(targets), prior=INTENTIONS_GIVEN_SITUATION)
    lower = intentions.ReachingLayer(targets)
    return targets, stack(Situation("scene"), upper, lower, name="scene-intentions", namespaces=["scene", "", ""])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--intention", choices=list(SEQUENCES), default="pour")
    parser.add_argument("--particles", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--exact", action="store_true", help="also run the exact switch-time Kalman bank")
    parser.add_argument("--situation", action="store_true", help="stack a situation layer on top")
    args = parser.parse_args(argv)
    targets, net = build(args.situation)
    clip = demonstrators.sequence_reach(targets, SEQUENCES[args.intention], dwell=0.2, seed=args.seed)
    first_end = clip.info["segment_ends"][0]
    print(f"demonstration of {args.intention!r} {SEQUENCES[args.intention]}: {clip.z.shape[0]} frames, "
          f"first reach ends at frame {first_end}; nodes {sorted(net.nodes)}")
    smc = msp.compile(net, particles=args.particles, seed=args.seed)
    result = smc.run(clip.observations)
    report(f"SMC ({smc.method}, {args.particles} particles)", result.marginal("j"), first_end)
    if args.situation:
        print("  p(situation | z) at the end: " + ", ".join(
            f"{name} {p:.2f}" for name, p in zip(SITUATIONS, result.marginal("scene.c")[-1].tolist())))
    if args.exact and not args.situation:
        try:
            msp.exact(net)
        except msp.ModelError as why:
            print(f"msp.exact: {why}")
        exact = intentions.SwitchTimeBank(net, clip.z.shape[0]).run(clip.observations)
        report("exact switch-time bank", exact.marginal("j"), first_end)
        error = (result.marginal("j") - exact.marginal("j")).abs().max()
        print(f"  max |SMC - exact| over frames and intentions: {float(error):.3f}")
    return 0


def report(label, posterior, first_end: int) -> None:
    names = list(SEQUENCES)
    recognition = msp.recognize(posterior, threshold=0.7, hold=5)
    decisions = ", ".join(f"{names[d.action]} at frame {d.frame}" for d in recognition.decisions) or "none"
    at_end = ", ".join(f"{n} {p:.2f}" for n, p in zip(names, posterior[first_end].tolist()))
    print(f"{label}: decisions {decisions}")
    print(f"  p(j | z) when the first reach ends: {at_end}")


if __name__ == "__main__":
    raise SystemExit(main())
