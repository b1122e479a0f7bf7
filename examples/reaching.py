"""The paper's reaching task through the Python API (Dindo, Zambuto & Pezzulo 2011, §3).

Five objects on a table; a human-like (minimum-jerk) reach toward one of them is
observed at 25 fps. Each object is a goal-directed action: an inverse model (a
potential field toward it) coupled with a forward model (kinematics). The
filter's posterior over the action ``i`` is read out with the paper's rule: a
goal is recognized once it stays above 0.7 for 5 frames (200 ms).

    python examples/reaching.py [--targets 5] [--goal 3] [--particles 500] [--seed 0] [--plot reach.png]
"""
import argparse

import motorsim_ppl as msp
from motorsim_ppl.models import demonstrators, reaching


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--targets", type=int, default=5)
    parser.add_argument("--goal", type=int, default=3)
    parser.add_argument("--particles", type=int, default=500)
    parser.add_argument("--frames", type=int, default=38)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--plot", default=None, help="write the posterior and the hand path to this PNG")
    args = parser.parse_args(argv)

    targets = demonstrators.layout(args.targets)                 # (K, 2) on an arc 0.4 m away
    clip = demonstrators.human_reach(targets, args.goal % args.targets, frames=args.frames, seed=args.seed)
    net = reaching.build(targets, gain=1.0, sigma_i=0.3, sigma_f=0.005, sigma_o=0.01)

    # The paper's filter: bootstrap proposal, 500 particles.
    smc = msp.compile(net, particles=args.particles, proposal="bootstrap", seed=args.seed)
    result = smc.run(clip.observations)
    exact = msp.exact(net).run(clip.observations)                # a bank of one Kalman filter per goal

    for label, posterior in (("SMC", result.marginal("i")), ("exact", exact.marginal("i"))):
        decision = msp.recognize(posterior, threshold=0.7, hold=5)
        if decision.winner is None:
            print(f"{label:>5}: no decision in {args.frames} frames")
        else:
            print(f"{label:>5}: recognized goal {decision.winner} at frame {decision.frame}, "
                  f"{decision.response_ms:.0f} ms (true goal {clip.final_goal})")
    total_variation = 0.5 * (result.marginal("i") - exact.marginal("i")).abs().sum(-1)
    active = result.active_models("i")
    print(f"mean TV(SMC, exact) = {float(total_variation.mean()):.3f}; models holding particles: "
          f"{int(active[0])} at frame 0, {int(active[-1])} at frame {args.frames - 1}")
    if args.plot:
        from motorsim_ppl.experiments.plots import new_figure, plot_posterior, plot_reach

        figure = new_figure(figsize=(8, 8))
        top, bottom = figure.subplots(2, 1)
        plot_posterior(top, result.marginal("i"), exact=exact.marginal("i"),
                       recognition=msp.recognize(result.marginal("i")))
        plot_reach(bottom, targets, path=clip.path, observations=clip.z, goal=clip.final_goal)
        figure.savefig(args.plot, dpi=100)
        print(f"wrote {args.plot}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
