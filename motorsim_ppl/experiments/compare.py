"""``msp.compare`` and ``motorsim compare``: SMC methods measured against a reference.

For every discrete latent node, every SMC method, particle count and seed, the
comparison records the per-frame total-variation distance and the KL divergence
of the filtering (or, with ``smooth``, smoothing) marginal to the reference's --
the exact engine by default, the IMM filter, any engine or a given result -- the
log-evidence error and the wall time of the run; it prints a table naming the
reference, saves CSV and strict JSON, and plots error against particles (one panel
per node, bars over seeds) and against time.

Examples
--------
>>> import numpy as np, motorsim_ppl as msp
>>> from motorsim_ppl import cpd
>>> net = msp.DBN("toy")
>>> net.node("h", msp.Discrete(2), init=cpd.Table([0.5, 0.5]),
...          cpd=cpd.Table([[0.9, 0.1], [0.2, 0.8]], given=["h[t-1]"]))
>>> net.node("o", msp.Discrete(2), cpd=cpd.Table([[0.8, 0.2], [0.3, 0.7]], given=["h"]), observed=True)
>>> result = msp.compare(net, {"o": np.array([0, 1, -1, 1])}, methods=["bootstrap"], particles=[50], seeds=2)
>>> [(row["method"], row["particles"], row["seed"]) for row in result.runs]
[('bootstrap', 50, 0), ('bootstrap', 50, 1)]

Definitions (per frame ``t``, node ``n`` with exact marginal ``p`` and SMC marginal ``q``):
``TV = 0.5 sum_k |p_k - q_k|``; ``KL(p || q) = sum_k p_k log(p_k / max(q_k, kl_floor))``
(a particle approximation puts exactly zero mass on values no particle holds, so
``q`` is floored to keep the KL finite; the floor is recorded); log-evidence
error ``log Z_smc - log Z_exact``. With ``B`` streams every figure is averaged
over streams. Frames where a node does not exist (``NaN``) are skipped.
Shapes: marginals ``(B, T, K)``; per-frame traces ``(T,)``.
"""
from __future__ import annotations

import argparse
import csv
import math
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..compiler.compile import compile as compile_smc
from ..compiler.exact import exact as exact_engine
from ..errors import DegeneracyWarning, ModelError
from ..graph.dbn import DBN
from ..graph.spaces import Discrete
from . import jsonio
from .problems import intention_hmm, load_problem

METHODS = ("bootstrap", "optimal", "rao_blackwell")
KNOWN_METHODS = METHODS + ("optimal_iid",)   # optimal_iid: the optimal proposal without SQMC (qmc=False)
COLUMNS = ("method", "particles", "seed", "node", "mean_tv", "max_tv", "mean_kl", "log_evidence_error",
           "wall_time_s", "degenerate")


def method_options(method: str) -> dict:
    """``msp.compile`` options of a method name."""
    if method == "rao_blackwell":
        return {"rao_blackwellize": True}
    if method in ("bootstrap", "optimal"):
        return {"proposal": method, "rao_blackwellize": False}
    if method == "optimal_iid":
        return {"proposal": "optimal", "rao_blackwellize": False, "qmc": False}
    raise ModelError(f"unknown method {method!r}; choose from {list(KNOWN_METHODS)}")


def _batched(marginal: torch.Tensor) -> np.ndarray:
    value = marginal.detach().double().cpu().numpy()
    return value if value.ndim == 3 else value[None]


def frame_errors(exact: torch.Tensor, estimate: torch.Tensor, kl_floor: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame TV and KL(exact || estimate), averaged over streams: ``(T,)`` each (NaN where undefined)."""
    p, q = _batched(exact), _batched(estimate)
    tv = 0.5 * np.abs(p - q).sum(-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        terms = np.where(p > 0, p * (np.log(p) - np.log(np.maximum(q, kl_floor))), 0.0)
    kl = np.where(np.isnan(p).any(-1), np.nan, np.maximum(terms.sum(-1), 0.0))   # >= 0 up to round-off
    tv = np.where(np.isnan(p).any(-1), np.nan, tv)
    return tv.mean(0), kl.mean(0)


def _nan_stat(values: np.ndarray, how) -> float:
    finite = values[~np.isnan(values)]
    return float(how(finite)) if finite.size else math.nan


@dataclass
class Comparison:
    """Everything ``compare`` measured; ``runs`` has one row per (method, particles, seed, node)."""

    net_name: str
    exact_method: str
    exact_log_evidence: float
    exact_wall_time_s: float
    kl_floor: float
    runs: list = field(default_factory=list)
    traces: list = field(default_factory=list)        # per-frame tv / kl per run and node
    skipped: dict = field(default_factory=dict)       # method -> why it cannot run on this net
    reference_kind: str = "exact"                     # "exact" | "imm" | "engine" | "result"
    reference_description: str = ""
    smoothed: bool = False                            # smoothing marginals compared instead of filtering ones

    @property
    def reference_method(self) -> str:
        return self.exact_method

    def summary(self) -> list[dict]:
        """Rows aggregated over seeds: means, and the seeds' standard deviations (the figure's error bars)."""
        groups: dict = {}
        for row in self.runs:
            groups.setdefault((row["method"], row["particles"], row["node"]), []).append(row)
        out = []
        for (method, particles, node), rows in groups.items():
            tv = np.array([r["mean_tv"] for r in rows])
            log_error = np.array([abs(r["log_evidence_error"]) for r in rows])
            spread = (lambda v: float(v.std(ddof=1))) if len(rows) > 1 else (lambda v: 0.0)
            out.append({"method": method, "particles": particles, "node": node, "seeds": len(rows),
                        "mean_tv": float(tv.mean()), "sd_tv": spread(tv), "min_tv": float(tv.min()),
                        "max_tv_over_seeds": float(tv.max()), "min_abs_log_evidence_error": float(log_error.min()),
                        "max_abs_log_evidence_error": float(log_error.max()),
                        "mean_kl": float(np.mean([r["mean_kl"] for r in rows])),
                        "abs_log_evidence_error": float(log_error.mean()), "sd_abs_log_evidence_error": spread(
                            log_error),
                        "wall_time_s": float(np.mean([r["wall_time_s"] for r in rows])),
                        "degenerate": float(np.mean([r.get("degenerate", 0.0) for r in rows]))})
        return out

    def reference_line(self) -> str:
        """``reference: <which>, log-evidence <value>, <seconds>`` -- the table's first line."""
        wall = "" if not math.isfinite(self.exact_wall_time_s) else f", {self.exact_wall_time_s:.3f} s"
        marginals = "smoothing p(n_t | obs_0:T-1)" if self.smoothed else "filtering p(n_t | obs_0:t)"
        return (f"reference: {self.reference_description or self.exact_method}, log-evidence "
                f"{self.exact_log_evidence:.6g}{wall}; marginals compared: {marginals}")

    def table(self) -> str:
        """The summary as an aligned text table; ``degenerate``: share of seeds whose filter degenerated."""
        header = f"{'method':<14}{'particles':>10}{'node':>8}{'seeds':>6}{'mean TV':>11}{'sd TV':>9}" \
                 f"{'mean KL':>11}{'|dlogZ|':>10}{'time s':>9}{'degen.':>8}"
        lines = [self.reference_line(), header, "-" * len(header)]
        for row in self.summary():
            lines.append(f"{row['method']:<14}{row['particles']:>10}{row['node']:>8}{row['seeds']:>6}"
                         f"{row['mean_tv']:>11.4g}{row['sd_tv']:>9.2g}{row['mean_kl']:>11.4g}"
                         f"{row['abs_log_evidence_error']:>10.4g}{row['wall_time_s']:>9.3f}{row['degenerate']:>8.2f}")
        for method, reason in self.skipped.items():
            lines.append(f"skipped {method}: {reason}")
        return "\n".join(lines)

    def to_csv(self, path) -> Path:
        path = Path(path)
        with path.open("w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=COLUMNS)
            writer.writeheader()
            writer.writerows(self.runs)
        return path

    def to_json(self, path) -> Path:
        """Strict JSON (``NaN`` written as ``null``); ``reference`` says what the errors are measured against."""
        reference = {"kind": self.reference_kind, "description": self.reference_description,
                     "method": self.exact_method, "log_evidence": self.exact_log_evidence,
                     "wall_time_s": self.exact_wall_time_s, "smoothed": self.smoothed}
        record = {"net": self.net_name, "reference": reference, "exact": reference,
                  "kl_floor": self.kl_floor, "runs": self.runs, "summary": self.summary(),
                  "traces": self.traces, "skipped": self.skipped}
        return jsonio.write(path, record)

    def plot(self, path) -> Path:
        """One panel per node (TV vs particles), then |log-evidence error| vs particles and TV vs wall time.

        Markers are the means over seeds, error bars run from the lowest to the highest seed (a
        standard deviation bar cannot be drawn below zero on a log axis); the x ticks are the
        particle counts themselves (no minor labels).
        """
        from .plots import comparison_figure

        figure = comparison_figure(self.summary(), self._title())
        figure.savefig(path, dpi=110)
        return Path(path)

    def _title(self) -> str:
        what = "smoothing" if self.smoothed else "filtering"
        seeds = max((r["seeds"] for r in self.summary()), default=0)
        return (f"{self.net_name}: SMC {what} vs {self.reference_description or self.exact_method}\n"
                f"markers: mean over {seeds} seeds; bars: lowest to highest seed")

    def save(self, folder, plot: bool = True) -> dict:
        """Write ``compare.csv``, ``compare.json`` and (with ``plot``) ``compare.png`` into ``folder``."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        paths = {"csv": self.to_csv(folder / "compare.csv"), "json": self.to_json(folder / "compare.json")}
        if plot:
            paths["png"] = self.plot(folder / "compare.png")
        return paths


def _seeds(seeds) -> list[int]:
    if isinstance(seeds, int) and not isinstance(seeds, bool):
        if seeds < 1:
            raise ModelError(f"seeds must be a positive count or a list of seeds, got {seeds!r}")
        return list(range(seeds))
    values = [int(s) for s in seeds]
    if not values:
        raise ModelError("seeds is empty; give a count (e.g. 3) or a list of seeds")
    return values


def _check_arguments(net, methods, particles) -> tuple[list, list]:
    if not isinstance(net, DBN):
        raise ModelError(f"compare() needs an msp.DBN, got {type(net).__name__}")
    methods = [methods] if isinstance(methods, str) else list(methods)
    for method in methods:
        method_options(method)
    particles = [particles] if isinstance(particles, int) else list(particles)
    bad = [p for p in particles if not isinstance(p, int) or isinstance(p, bool) or p < 1]
    if bad or not particles:
        raise ModelError(f"particles must be a list of positive integers, got {particles!r}")
    return methods, particles


def _one_run(net, observations, method, num_particles, seed, reference, nodes, kl_floor, dtype, progress,
             smooth=False):
    smc = compile_smc(net, particles=num_particles, seed=seed, dtype=dtype, **method_options(method))
    started = time.perf_counter()
    with warnings.catch_warnings():
        # A comparison measures filters, failing ones included: degeneracy goes into the table.
        warnings.simplefilter("ignore", DegeneracyWarning)
        result = (smc.smooth if smooth else smc.run)(observations, progress=progress)
    wall = time.perf_counter() - started
    degenerate = float(result.diagnostics.flags.double().mean())
    log_error = float((result.log_evidence.double() - reference.log_evidence.double()).mean())
    rows, traces = [], []
    for node in nodes:
        tv, kl = frame_errors(reference.marginal(node), result.marginal(node), kl_floor)
        key = {"method": method, "particles": num_particles, "seed": seed, "node": node}
        rows.append({**key, "mean_tv": _nan_stat(tv, np.mean), "max_tv": _nan_stat(tv, np.max),
                     "mean_kl": _nan_stat(kl, np.mean), "log_evidence_error": log_error, "wall_time_s": wall,
                     "degenerate": degenerate})
        traces.append({**key, "tv": tv, "kl": kl})
    return rows, traces


def resolve_reference(net: DBN, observations: dict, reference, smooth: bool) -> tuple:
    """``(result, kind, description, wall seconds)`` of the reference a comparison measures against.

    ``reference``: ``"exact"`` (``msp.exact(net)``), ``"imm"`` (the IMM filter, an approximate baseline for
    switching models), an engine with ``run`` (and ``smooth`` when ``smooth``) such as a long
    ``msp.compile(...)`` run or another library wrapped in a class, or a ``FilterResult`` already computed.
    """
    from ..compiler.exact import imm_approximate
    from ..inference.results import FilterResult

    if isinstance(reference, FilterResult):
        return reference, "result", f"a given result (method {reference.method!r})", math.nan
    if isinstance(reference, str):
        if reference == "exact":
            engine, kind = exact_engine(net), "exact"
        elif reference == "imm":
            engine, kind = imm_approximate(net), "imm"
        else:
            raise ModelError(f"unknown reference {reference!r}; give 'exact', 'imm', an engine with run() or a "
                             f"FilterResult")
    elif callable(getattr(reference, "run", None)):
        engine, kind = reference, "engine"
    else:
        raise ModelError(f"reference must be 'exact', 'imm', an engine with run() or a FilterResult, got "
                         f"{type(reference).__name__}")
    if smooth and not callable(getattr(engine, "smooth", None)):
        raise ModelError(f"reference {type(engine).__name__} has no smooth(); compare(smooth=True) needs smoothed "
                         f"reference marginals (msp.exact(net) has them for discrete models)")
    started = time.perf_counter()
    result = engine.smooth(observations) if smooth else engine.run(observations)
    wall = time.perf_counter() - started
    name = getattr(engine, "method", None) or getattr(result, "method", "?")
    shown = repr(engine) if type(engine).__repr__ is not object.__repr__ else f"{type(engine).__name__} ({name})"
    description = {"exact": f"exact ({name})", "imm": f"IMM filter ({name}, approximate)"}.get(
        kind, f"engine {shown}")
    return result, kind, description, wall


def compare(net: DBN, observations: dict, methods=METHODS, particles=(100, 1000), seeds=3, dtype=torch.float32,
            kl_floor: float = 1e-10, progress: bool = False, reference="exact", smooth: bool = False) -> Comparison:
    """Run every SMC method at every particle count and seed against a reference.

    Parameters
    ----------
    methods : names among ``"bootstrap"``, ``"optimal"`` (SQMC), ``"optimal_iid"`` (``qmc=False``),
        ``"rao_blackwell"``; a method the declaration does not admit is skipped and its reason recorded.
    particles : particle counts ``P``; seeds : a count (seeds ``0..n-1``) or a list.
    dtype : the SMC filters' float type (the exact engine runs in float64).
    reference : ``"exact"`` (``msp.exact(net)``, the default), ``"imm"`` (the IMM filter, for switching
        ``Sticky`` models that have no exact engine), an engine with ``run(observations)`` (e.g. a
        100,000-particle ``msp.compile``), or a ``FilterResult``; the table names it.
    smooth : compare smoothing marginals ``p(n_t | obs_0:T-1)`` (``CompiledSMC.smooth`` against the
        reference's ``smooth``) instead of filtering ones.

    Returns
    -------
    Comparison
        with ``table()``, ``to_csv``, ``to_json``, ``plot`` and ``save``.

    Raises
    ------
    ModelError
        when the reference cannot be built (e.g. no exact engine, naming the node in the way).
    """
    methods, particles = _check_arguments(net, methods, particles)
    seeds = _seeds(seeds)
    reference_result, kind, description, reference_wall = resolve_reference(net, observations, reference, smooth)
    # A node with one value (e.g. a single context) has nothing to get wrong.
    nodes = [n for n in net.validate().latent
             if isinstance(net.nodes[n].space, Discrete) and net.nodes[n].space.card > 1
             and n in reference_result.marginals]
    if not nodes:
        raise ModelError(f"DBN {net.name!r} has no discrete latent node with a reference marginal to compare")
    comparison = Comparison(net.name, getattr(reference_result, "method", kind),
                            float(reference_result.log_evidence.double().mean()), reference_wall, kl_floor,
                            reference_kind=kind, reference_description=description, smoothed=smooth)
    real_latents = any(not isinstance(net.nodes[n].space, Discrete) for n in net.validate().latent)
    for method in methods:
        if method != "bootstrap" and not real_latents:
            comparison.skipped[method] = "no real latent nodes, so the method is the bootstrap filter"
            continue
        try:
            compile_smc(net, particles=1, **method_options(method))
        except ModelError as error:
            comparison.skipped[method] = str(error)
            continue
        for num_particles in particles:
            for seed in seeds:
                rows, traces = _one_run(net, observations, method, num_particles, seed, reference_result, nodes,
                                        kl_floor, dtype, progress, smooth)
                comparison.runs += rows
                comparison.traces += traces
    if not comparison.runs:
        raise ModelError(f"no method could run on DBN {net.name!r}: {comparison.skipped}")
    return comparison


# ---------------------------------------------------------------------------------
# The command line
# ---------------------------------------------------------------------------------
def _csv_list(kind):
    def parse(text: str) -> list:
        try:
            values = [kind(v) for v in text.split(",") if v.strip()]
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a comma-separated list, got {text!r}") from None
        if not values:
            raise argparse.ArgumentTypeError("the list is empty")
        return values
    return parse


def _positive_counts(text: str) -> list:
    values = _csv_list(int)(text)
    if any(v < 1 for v in values):
        raise argparse.ArgumentTypeError(f"particle counts must be positive, got {text!r}")
    return values


class _Counts(argparse.Action):
    """``--particles 100,1000`` and ``--particles 100 1000`` (and mixtures) give the same list."""

    def __call__(self, parser, namespace, values, option_string=None):
        counts = []
        for value in values:
            try:
                counts += _positive_counts(value)
            except argparse.ArgumentTypeError as error:
                parser.error(f"{option_string}: {error}")
        setattr(namespace, self.dest, counts)


def add_particles_argument(parser, default: list):
    """The ``--particles`` option shared by ``motorsim compare`` and ``motorsim sweep``."""
    parser.add_argument("--particles", nargs="+", action=_Counts, default=list(default), metavar="P",
                        help=f"particle counts, space- or comma-separated (default: "
                             f"{' '.join(str(p) for p in default)})")


def _methods(text: str) -> list:
    values = _csv_list(str)(text)
    unknown = [v for v in values if v not in KNOWN_METHODS]
    if unknown:
        raise argparse.ArgumentTypeError(f"unknown method(s) {unknown}; choose from {','.join(KNOWN_METHODS)}")
    return values


def add_parser(subparsers):
    parser = subparsers.add_parser(
        "compare", help="SMC methods vs exact inference: TV, KL, log-evidence error, time (table, CSV, JSON, plot)",
        description="Run SMC methods at several particle counts and seeds against the exact engine of the same "
                    "DBN, print a table and write compare.csv, compare.json and compare.png to --out.\n"
                    "Exit codes: 0 done, 1 model or inference error (e.g. no exact engine), 2 bad arguments.",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", choices=("reaching", "hmm", "switching"), default="reaching",
                        help="built-in model: the paper's reaching task (Kalman bank), a discrete intention -> "
                             "action HMM (discrete forward) or the reaching task with a Sticky goal (switching; "
                             "compared against the IMM filter); ignored with --spec")
    parser.add_argument("--spec", default=None, help="a DBN spec saved with DBN.save (JSON) instead of --model")
    parser.add_argument("--observations", default=None,
                        help="a .npz or .json file {observed node: array}; default: simulated from the model "
                             "(reaching: a human-like reach)")
    parser.add_argument("--targets", type=int, default=3, help="reaching: number of targets (default: 3)")
    parser.add_argument("--frames", type=int, default=38, help="frames to simulate (default: 38)")
    parser.add_argument("--missing", type=float, default=0.2, help="fraction of frames made missing (default: 0.2)")
    parser.add_argument("--methods", type=_methods, default=list(METHODS),
                        help=f"comma-separated, from {','.join(KNOWN_METHODS)} (default: {','.join(METHODS)})")
    add_particles_argument(parser, [100, 300, 1000])
    parser.add_argument("--reference", choices=("exact", "imm"), default=None,
                        help="what the errors are measured against: the exact engine, or the IMM filter "
                             "(approximate; for switching models). Default: exact, or imm for --model switching")
    parser.add_argument("--smooth", action="store_true",
                        help="compare smoothing marginals p(n_t | all frames) (particle genealogy vs exact "
                             "forward-backward) instead of filtering ones")
    parser.add_argument("--seeds", type=int, default=3, help="filter seeds per setting (default: 3)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the simulated observations (default: 0)")
    parser.add_argument("--out", default="compare-out", help="output folder (default: compare-out)")
    parser.add_argument("--plot", action=argparse.BooleanOptionalAction, default=True, help="write compare.png")
    parser.set_defaults(func=run)
    return parser


def run(args) -> int:
    for name, value, low in (("--frames", args.frames, 1), ("--seeds", args.seeds, 1), ("--targets", args.targets, 1)):
        if value < low:
            raise ModelError(f"{name} must be at least {low}, got {value}")
    if not 0.0 <= args.missing < 1.0:
        raise ModelError(f"--missing must lie in [0, 1), got {args.missing}")
    net, observations = load_problem(args)
    reference = args.reference or ("imm" if args.model == "switching" and args.spec is None else "exact")
    comparison = compare(net, observations, methods=args.methods, particles=args.particles, seeds=args.seeds,
                         reference=reference, smooth=args.smooth)
    print(comparison.table())
    try:
        paths = comparison.save(args.out, plot=args.plot)
    except OSError as error:
        raise ModelError(f"cannot write to --out {args.out}: {error}") from None
    print("wrote " + ", ".join(str(p) for p in paths.values()))
    return 0


__all__ = ["Comparison", "compare", "frame_errors", "intention_hmm", "method_options"]
