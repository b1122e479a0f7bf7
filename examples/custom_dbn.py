"""Declare your own DBN in twenty lines, filter it with SMC, and check it against exact inference.

A bead slides along a wire in one of three drift regimes (left, still, right);
we see only noisy positions and ask which regime is at work::

    s        ~ uniform over {left, still, right}, then persists
    x_0      ~ N(0, 0.1^2),      x_t ~ N(x_{t-1} + drift[s], 0.02^2),  drift = -1, 0, +1 cm
    y_t      ~ N(x_t, 0.1^2)                                        (observed)

The regime is static and the rest linear-Gaussian, so ``msp.exact`` finds an
exact engine (a bank of Kalman filters). Make the regime switch
(``--stay 0.95``: ``cpd.Sticky``) and exact inference is no longer admissible:
the example prints why and runs SMC alone.

    python examples/custom_dbn.py [--particles 2000] [--frames 60] [--seed 0] [--stay 0.95]
"""
import argparse

import motorsim_ppl as msp
from motorsim_ppl import cpd

REGIMES = ("left", "still", "right")


def build(stay=None) -> msp.DBN:
    net = msp.DBN("bead")
    net.node("s", msp.Discrete(3), init=cpd.Table([1 / 3, 1 / 3, 1 / 3]),
             cpd=cpd.Persist() if stay is None else cpd.Sticky(stay))
    net.node("x", msp.Real(1), init=cpd.LinearGaussian([], bias=[0.0], scale=0.1),
             cpd=cpd.LinearGaussian([1.0], bias=[[-0.01], [0.0], [0.01]], scale=0.02, given=["x[t-1]", "s"]))
    net.node("y", msp.Real(1), cpd=cpd.Gaussian(0.1, given=["x"]), observed=True)
    return net


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--particles", type=int, default=2000)
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--stay", type=float, default=None, help="make the regime switch (Sticky)")
    args = parser.parse_args(argv)
    net = build(args.stay)
    truth = msp.simulate(net, frames=args.frames, seed=args.seed, clamp=None if args.stay else {"s": 2})
    observations = {"y": truth["y"]}
    print(f"true regime at the last frame: {REGIMES[int(truth['s'][-1])]}")
    try:
        exact = msp.exact(net).run(observations)
        report("exact", exact.marginal("s"), exact.log_evidence)
    except msp.ModelError as why:
        exact = None
        print(f"no exact engine: {why}")
    # The defaults pick what fits: the exact bank for a static regime, else the best particle filter;
    # rao_blackwellize=True keeps the Rao-Blackwellised particle filter where the model admits it.
    options = ({"proposal": "bootstrap"}, {}, {} if args.stay else {"rao_blackwellize": True})
    for option in options[:2] if args.stay else options:
        smc = msp.compile(net, particles=args.particles, seed=args.seed, **option)
        result = smc.run(observations)
        report(f"SMC {smc.method}", result.marginal("s"), result.log_evidence, exact)
    return 0


def report(label, posterior, log_evidence, exact=None) -> None:
    last = ", ".join(f"{name} {p:.3f}" for name, p in zip(REGIMES, posterior[-1].tolist()))
    line = f"{label:>18}: p(s_T | y_0:T) = [{last}], log-evidence {float(log_evidence):.3f}"
    if exact is not None:
        total_variation = 0.5 * (posterior - exact.marginal("s")).abs().sum(-1)
        line += f", mean TV to exact {float(total_variation.mean()):.4f}"
    print(line)


if __name__ == "__main__":
    raise SystemExit(main())
