"""From labelled recordings to an online recogniser: ``models.demos.build``, ``msp.fit``, ``msp.recognize``.

Human-like reaches (minimum-jerk, varied speed and onset) toward a few targets
play the recordings; one internal model per target is learned from the
training reaches (a template tracked by an inverse model, with time warps and
noise levels), refined by ``msp.fit``, and a held-out reach is recognised
online with the paper's rule (0.7 for 5 frames).

    python examples/learn_from_demos.py [--targets 3] [--train 24] [--steps 20] [--particles 300] [--seed 0]
"""
import argparse

import numpy as np
import torch

import motorsim_ppl as msp
from motorsim_ppl.models import demonstrators, demos


def recordings(targets, count, seed):
    rng = np.random.default_rng(seed)
    goals = [k % len(targets) for k in range(count)]
    clips = [demonstrators.human_reach(targets, g, frames=int(rng.integers(34, 42)), seed=rng) for g in goals]
    return [c.z.numpy() for c in clips], goals


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--targets", type=int, default=3)
    parser.add_argument("--train", type=int, default=24)
    parser.add_argument("--test", type=int, default=6)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--particles", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    targets = demonstrators.layout(args.targets)
    train, labels = recordings(targets, args.train, args.seed)
    test, truth = recordings(targets, args.test, args.seed + 1)

    net = demos.build(train, labels, dt=1 / demonstrators.FPS)                 # one model per label
    fit = msp.fit(net, [{"z": z} for z in train], labels={"i": labels}, steps=args.steps,
                  particles=args.particles, seed=args.seed)                   # refine gains and noise
    print(f"msp.fit ({fit.engine}): log-evidence per frame {fit.history[0] / fit.frames:.3f} -> "
          f"{fit.log_evidence_per_frame:.3f} in {len(fit.history)} steps")
    smc = msp.compile(fit.net, particles=args.particles, seed=args.seed)
    correct = 0
    for z, goal in zip(test, truth):
        marginal = smc.run({"z": torch.as_tensor(z)}).marginal("i")
        decision = msp.recognize(marginal, threshold=0.7, hold=5)
        correct += int(decision.winner == goal)
        print(f"true goal {goal}: recognised {decision.winner} at frame {decision.frame} of {len(z)}")
    print(f"{correct}/{len(test)} recognised correctly")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
