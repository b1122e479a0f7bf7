"""``motorsim live``: serve the live recognition page on http://127.0.0.1:PORT (see ``motorsim_ppl/live``)."""
from __future__ import annotations

import argparse

import torch

ENGINES = {"auto": {}, "smc": {"rao_blackwellize": True}, "bootstrap": {"proposal": "bootstrap"}}


def add_parser(subparsers):
    parser = subparsers.add_parser(
        "live", help="a local page: move the mouse toward a target and watch the goal posterior live",
        description="Serve a page on 127.0.0.1 that draws the targets; move the pointer from the start disc "
                    "toward one and the goal posterior (and the intention layer's) updates at 25 fps, with the "
                    "decision marked when the 0.7-for-5-frames rule fires. One filter per browser tab.\n"
                    "Exit codes: 0 stopped (Ctrl-C), 2 bad arguments or model.",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--port", type=int, default=8765, help="port on 127.0.0.1 (default: 8765)")
    parser.add_argument("--model", default="reaching",
                        help="reaching (5 targets, default), intentions, a targets .csv or a DBN spec .json")
    parser.add_argument("--particles", type=int, default=500, help="SMC particles per filter (default: 500)")
    parser.add_argument("--seed", type=int, default=0, help="SMC seed (default: 0)")
    parser.add_argument("--engine", choices=tuple(ENGINES), default="auto",
                        help="auto: what msp.compile picks (the exact Kalman bank for the reaching model); smc: "
                             "the Rao-Blackwellised particle filter; bootstrap: the paper's bootstrap filter")
    parser.set_defaults(func=run, model_error_exit=2)
    return parser


def run(args) -> int:
    from ..errors import ModelError
    from ..live import HOST, load_model, make_server

    if args.particles < 1:
        raise ModelError(f"--particles must be positive, got {args.particles}")
    torch.set_num_threads(1)   # many small filters: threads per step cost more than they give
    model = load_model(args.model, particles=args.particles, seed=args.seed, options=ENGINES[args.engine])
    server = make_server(model, port=args.port, log_level="info")
    print(f"motorsim live: http://{HOST}:{args.port}/  ({model.smc.method}, {args.particles} particles, "
          f"{len(model.labels)} targets; Ctrl-C stops)", flush=True)
    server.run()
    return 0
