"""Experiment sweeps: (condition x particles x threshold x method x seed) on a process pool or a Dask cluster.

A sweep is a list of independent ``Task`` s, one per ``(condition, method,
particles, seed)``: each generates its clips from its seed, filters them in one
batched run and scores every threshold on the same posteriors (a threshold
changes the decision rule, not the filter). Tasks run

* on a local ``concurrent.futures.ProcessPoolExecutor`` (default; ``workers=0``
  runs them in this process; workers are spawned, so a script calling
  ``sweep`` needs the ``if __name__ == "__main__":`` guard),
* on a Dask distributed cluster when given ``scheduler`` (an address such as
  ``tcp://host:8786`` or a ``distributed.Client``), through Dask's own
  ``concurrent.futures`` interface, ``Client.get_executor()``.

Either way a task is a pure function of its fields (clips from
``numpy.random.default_rng([seed, condition.code, clip])``, the filter from
``msp.compile(seed=seed)``, torch single-threaded), so the same seeds give the
same numbers on any executor. Results come back in task order and merge into
one table, a list of dicts, one row per ``(condition, particles, threshold,
method, seed)``, written as CSV and JSON by ``write_table``.

>>> from motorsim_ppl.experiments import sweep
>>> rows = sweep.sweep(["simple/no-switch"], particles=[50], thresholds=[0.7], methods=["smc"], seeds=[0],
...                    clips=2, workers=0, progress=False)
>>> [(row["condition"], row["method"], row["particles"], row["threshold"], row["accuracy"]) for row in rows]
[('simple/no-switch', 'smc', 50, 0.7, 1.0)]

Conditions (the paper's 2 x 2 design, §3, plus a large repertoire for counting
active models): ``simple`` = 2 targets, ``complex`` = 5 targets on an arc
(``demonstrators.layout``), ``grid`` = 121 targets on an 11 x 11 table grid
(10 cm x 6 cm apart, 0.2-0.8 m in front of the start);
``switch`` clips change goal at 35-55% of the movement (``human_reach``).
Methods: ``smc`` (``msp.compile`` defaults, Rao-Blackwellised, stratified
slice 0, with ``KLNovelty()``), ``bootstrap`` (the paper's filter: bootstrap
proposal, particles drawn from the prior, ``KLNovelty()``), ``bootstrap-plain``
(the same without novelty detection) and ``ideal`` (exact posterior, see
``ideal_observer``).

Shapes: clips ``z`` ``(B, T, 2)``, posteriors ``(B, T, K)``, active counts ``(B, T)``
(``B`` clips, ``T`` frames, ``K`` goals).
"""
from __future__ import annotations

import concurrent.futures
import contextlib
import csv
import math
import multiprocessing
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from ..errors import DegeneracyWarning, ModelError
from ..models import demonstrators, intentions, reaching
from ..readout.recognition import leaders, recognize
from . import jsonio
from .compare import add_particles_argument

FPS = demonstrators.FPS
HOLD = 5
THRESHOLDS = (0.5, 0.6, 0.7, 0.8, 0.9)
ACTIVE_FRAME = 20                     # the paper: "after approximately twenty time steps ... 5%"
SWITCH_PROBABILITY = 0.5              # ideal observer's prior that a clip contains a switch
SWITCH_MEAN_S = 0.6                   # ideal observer's mean time to a switch (constant hazard)
MAX_BANK_FILTERS = 20_000


@dataclass(frozen=True)
class Condition:
    """One experimental condition: ``num_targets`` goals, with or without a goal switch, ``frames`` per clip.

    ``code`` keys the condition's random stream (clip ``k`` of seed ``s`` comes
    from ``default_rng([s, code, k])``), so ``--clips 4`` is a prefix of ``--clips 30``.
    """

    name: str
    num_targets: int
    switch: bool
    frames: int
    code: int
    layout: str = "arc"

    def targets(self) -> np.ndarray:
        """Goal positions ``(K, 2)``: an arc in front of the start, or a grid over the table."""
        if self.layout == "grid":
            side = int(round(math.sqrt(self.num_targets)))
            xs, ys = np.linspace(-0.5, 0.5, side), np.linspace(0.2, 0.8, side)
            return np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)
        return demonstrators.layout(self.num_targets)


# Switch clips are longer: the corrective reach starts mid-movement and lasts
# another 0.7-1.2 s, so 56 frames (2.24 s) let it finish; no-switch clips are the paper's 1.5 s.
CONDITIONS = {c.name: c for c in (
    Condition("simple/no-switch", 2, False, 38, 1),
    Condition("simple/switch", 2, True, 56, 2),
    Condition("complex/no-switch", 5, False, 38, 3),
    Condition("complex/switch", 5, True, 56, 4),
    Condition("grid/no-switch", 121, False, 38, 5, "grid"),
    Condition("grid/switch", 121, True, 56, 6, "grid"),
)}
PAPER_CONDITIONS = tuple(CONDITIONS)[:4]

METHODS = {
    "smc": {"options": {}, "novelty": True,
            "description": "msp.compile defaults (Rao-Blackwellised, stratified slice 0) + KLNovelty()"},
    "bootstrap": {"options": {"proposal": "bootstrap", "allocation": "prior"}, "novelty": True,
                  "description": "the paper's filter: bootstrap proposal, slice 0 from the prior, + KLNovelty()"},
    "bootstrap-plain": {"options": {"proposal": "bootstrap", "allocation": "prior"}, "novelty": False,
                        "description": "bootstrap proposal, slice 0 from the prior, no novelty detection"},
    "ideal": {"options": None, "novelty": False,
              "description": "exact posterior: Kalman bank (no switch) or switch-time Kalman bank (switch)"},
}


def condition(name: str) -> Condition:
    if name not in CONDITIONS:
        raise ModelError(f"unknown condition {name!r}; choose from {list(CONDITIONS)}")
    return CONDITIONS[name]


def make_clips(cond: Condition, count: int, seed: int, frames: int | None = None):
    """Targets ``(K, 2)`` and ``count`` human-like clips of ``cond``; clip ``k`` from ``default_rng([seed, code, k])``.

    Shapes: each clip's ``z`` ``(T, 2)``.
    """
    targets = cond.targets()
    clips = []
    for k in range(count):
        rng = np.random.default_rng([seed, cond.code, k])
        goal = int(rng.integers(cond.num_targets))
        switch_to = None
        if cond.switch:
            switch_to = int(rng.choice([g for g in range(cond.num_targets) if g != goal]))
        clips.append(demonstrators.human_reach(targets, goal, frames=frames or cond.frames, switch_to=switch_to,
                                               seed=rng))
    return targets, clips


def ideal_observer(cond: Condition, targets: np.ndarray, frames: int, inverse: str = "potential"):
    """The exact posterior of the goal: the ideal observer we compare SMC with (no human data here).

    No switch: ``msp.exact`` on the paper's model (a Kalman bank, one filter per
    goal; the goal persists). Switch: the static-goal posterior cannot follow a
    change of goal and the IMM filter is approximate, so the observer is the
    exact posterior of "at most one switch, at an unknown frame": intentions over
    sequences ``[a]`` and ``[a, b]`` (``p(switch) = SWITCH_PROBABILITY``, constant
    hazard with mean ``SWITCH_MEAN_S``) filtered by ``intentions.SwitchTimeBank``,
    one Kalman filter per ``(sequence, switch frame)``.
    """
    from ..compiler.exact import KalmanBank, exact

    if not cond.switch:
        net = reaching.build(targets, inverse=inverse)
        try:
            return exact(net)
        except ModelError:
            # The minimum-jerk clock is deterministic: one Kalman filter per (goal, duration, onset) is exact.
            return KalmanBank(net)
    num = len(targets)
    filters = num * num * (frames + 1)
    if filters > MAX_BANK_FILTERS:
        raise ModelError(f"condition {cond.name!r}: the switch-time ideal observer would need {filters} Kalman "
                         f"filters for {num} targets; use an SMC method for this condition")
    return switch_observer(targets, frames, inverse)


def switch_observer(targets: np.ndarray, frames: int, inverse: str = "potential") -> intentions.SwitchTimeBank:
    """The exact observer of at most one goal switch: a switch-time bank over sequences ``[a]`` and ``[a, b]``
    (``p(switch) = SWITCH_PROBABILITY``, constant hazard with mean ``SWITCH_MEAN_S``) with inverse model
    ``inverse``, for clips of at most ``frames`` frames."""
    num = len(targets)
    sequences = {str(a): [a] for a in range(num)}
    sequences.update({f"{a}>{b}": [a, b] for a in range(num) for b in range(num) if a != b})
    prior = np.array([(1 - SWITCH_PROBABILITY) / num] * num + [SWITCH_PROBABILITY / (num * (num - 1))]
                     * (num * (num - 1)))
    net = intentions.build(targets, sequences, prior=prior, progress="hazard", segment_duration=SWITCH_MEAN_S,
                           inverse=inverse)
    return intentions.SwitchTimeBank(net, frames)


def smc_filter(method: str, targets: np.ndarray, particles: int, seed: int, inverse: str = "potential"):
    """``msp.compile`` of the reaching model with ``method`` 's options (``METHODS``)."""
    from .. import inference
    from ..compiler.compile import compile as compile_smc

    spec = METHODS[method]
    novelty = inference.KLNovelty() if spec["novelty"] else None
    return compile_smc(reaching.build(targets, inverse=inverse), particles=particles, seed=seed, novelty=novelty,
                       **spec["options"])


@dataclass(frozen=True)
class Task:
    """One unit of a sweep: ``clips`` clips of ``condition``, filtered by ``method``, scored at every threshold."""

    condition: str
    method: str
    particles: int
    seed: int
    clips: int
    thresholds: tuple = THRESHOLDS
    hold: int = HOLD
    frames: int | None = None
    keep_posteriors: bool = False
    inverse: str = "potential"        # the recognizer's inverse model (reaching.INVERSE_MODELS)

    def check(self) -> Task:
        condition(self.condition)
        if self.method not in METHODS:
            raise ModelError(f"unknown method {self.method!r}; choose from {list(METHODS)}")
        if self.inverse not in reaching.INVERSE_MODELS:
            raise ModelError(f"unknown inverse model {self.inverse!r}; choose from {list(reaching.INVERSE_MODELS)}")
        if self.clips < 1 or self.particles < 1:
            raise ModelError(f"task needs clips >= 1 and particles >= 1, got clips={self.clips}, "
                             f"particles={self.particles}")
        for threshold in self.thresholds:
            if not 0.0 <= threshold < 1.0:
                raise ModelError(f"threshold must lie in [0, 1), got {threshold!r}")
        return self


def response_frame(leader: np.ndarray, goal: int, hold: int, start: int = 0) -> int | None:
    """First frame at which ``goal`` has led for ``hold`` consecutive frames, all at or after ``start``.

    The paper's response time (§3): the correct model above the threshold for
    five consecutive frames. For a switch clip ``start`` is the switch frame and
    ``goal`` the new goal, so a lucky early decision does not count.
    """
    run = 0
    for t in range(start, len(leader)):
        run = run + 1 if leader[t] == goal else 0
        if run >= hold:
            return t
    return None


def score_clips(posterior: np.ndarray, clips, thresholds, hold: int) -> dict:
    """Per threshold: response frame (``None``: never), and whether the decision in force at the end is right.

    Shapes: posterior ``(B, T, K)``.
    """
    responses, correct = {}, {}
    for threshold in thresholds:
        lead = leaders(posterior, threshold)
        key = f"{threshold:g}"
        responses[key] = [response_frame(lead[b], clip.final_goal, hold, clip.switch_frame or 0)
                          for b, clip in enumerate(clips)]
        correct[key] = []
        for b, clip in enumerate(clips):
            last = recognize(posterior[b], threshold, hold, FPS).last
            correct[key].append(last is not None and last.action == clip.final_goal)
    return {"responses": responses, "correct": correct}


def clip_record(clip, seed: int, cond: Condition, index: int) -> dict:
    return {"index": index, "seed": [seed, cond.code, index], "goal": int(clip.goal[0]), "final_goal": clip.final_goal,
            "switch_frame": clip.switch_frame, "onset_frame": clip.onset_frame, "end_frame": clip.end_frame,
            "frames": int(clip.z.shape[0]), **{k: None if v is None else float(v) for k, v in clip.info.items()}}


def run_task(task: Task) -> dict:
    """Generate, filter and score one task; a pure function of ``task`` (safe on any executor).

    Returns ``task`` (as a dict), ``clips`` (one record each), ``responses`` and
    ``correct`` per threshold, ``active`` ``(B, T)`` models holding a particle (SMC
    only), ``posterior`` ``(B, T, K)`` when ``keep_posteriors``, ``engine``,
    ``injections`` and ``wall_time_s``.
    """
    task.check()
    # One thread: bit-identical across executors, and no oversubscription when workers share the cores.
    torch.set_num_threads(1)
    started = time.perf_counter()
    cond = condition(task.condition)
    targets, clips = make_clips(cond, task.clips, task.seed, task.frames)
    z = torch.stack([clip.z for clip in clips])
    active, injections, degenerate = None, 0, 0
    if task.method == "ideal":
        engine = ideal_observer(cond, targets, z.shape[1], task.inverse)
        result = engine.run({"z": z})
        name = engine.method
    else:
        smc = smc_filter(task.method, targets, task.particles, task.seed, task.inverse)
        with warnings.catch_warnings():
            # A sweep measures filters, failing ones included: degeneracy is counted, not raised.
            warnings.simplefilter("ignore", DegeneracyWarning)
            result = smc.run({"z": z})
        degenerate = int(result.diagnostics.flags.sum())
        active = result.active_models("i").numpy().astype(np.int64)
        injections, name = len(result.injections), smc.method
    posterior = result.marginal("i").double().numpy()
    out = {"task": asdict(task), "clips": [clip_record(c, task.seed, cond, k) for k, c in enumerate(clips)],
           **score_clips(posterior, clips, task.thresholds, task.hold), "active": active, "engine": name,
           "num_targets": cond.num_targets, "injections": injections,
           "degenerate_streams": degenerate,
           "posterior": posterior.astype(np.float32) if task.keep_posteriors else None}
    out["wall_time_s"] = time.perf_counter() - started
    return out


def summarise(result: dict, threshold: float) -> dict:
    """One table row: the task's keys plus response times, accuracy and active-model fraction at ``threshold``."""
    task, key = result["task"], f"{threshold:g}"
    responses = result["responses"][key]
    decided = [r for r in responses if r is not None]
    ms = np.array(decided, dtype=np.float64) * 1000.0 / FPS
    before_end = [r is not None and r <= c["end_frame"] for r, c in zip(responses, result["clips"])]
    active = result["active"]
    fraction = math.nan
    if active is not None and active.shape[1] > ACTIVE_FRAME:
        fraction = float(active[:, ACTIVE_FRAME].mean() / result["num_targets"])
    return {"condition": task["condition"], "particles": task["particles"] if task["method"] != "ideal" else 0,
            "threshold": threshold, "method": task["method"], "seed": task["seed"], "clips": len(responses),
            "mean_response_frames": float(np.mean(decided)) if decided else math.nan,
            "mean_response_ms": float(ms.mean()) if decided else math.nan,
            "sem_response_ms": float(ms.std(ddof=1) / math.sqrt(len(ms))) if len(ms) > 1 else math.nan,
            "decided_fraction": len(decided) / len(responses),
            "accuracy": float(np.mean(result["correct"][key])),
            "before_end_fraction": float(np.mean(before_end)),
            f"active_fraction_at_{ACTIVE_FRAME}": fraction, "injections": result["injections"],
            "engine": result["engine"], "wall_time_s": round(result["wall_time_s"], 3)}


def third_of_reach(result: dict) -> float | None:
    """Share of clips whose posterior argmax is the goal one third into the movement (no-switch clips).

    Humans name the target correctly in >= 70% of reaches within the first third
    (Pérez-D'Arpino & Shah 2015); this is the filter's analogue, without the
    decision rule's 200 ms hold.
    """
    if any(c["switch_frame"] is not None for c in result["clips"]):
        return None
    posterior, hits = result["posterior"], []
    for b, clip in enumerate(result["clips"]):
        frame = min(posterior.shape[1] - 1, int(round((clip["onset"] + clip["duration"] / 3) * FPS)))
        hits.append(int(posterior[b, frame].argmax()) == clip["goal"])
    return float(np.mean(hits))


def difference(first: dict, second: dict) -> dict:
    """Paired ``first - second`` response times per threshold, over clips where both responded."""
    out = {}
    for key, responses in first["response_frames"].items():
        pairs = [(a, b) for a, b in zip(responses, second["response_frames"][key]) if a is not None and b is not None]
        frames = np.array([a - b for a, b in pairs], dtype=np.float64)
        ms = frames * 1000.0 / FPS
        out[key] = {"mean_frames": float(frames.mean()) if pairs else math.nan,
                    "mean_ms": float(ms.mean()) if pairs else math.nan,
                    "sem_ms": float(ms.std(ddof=1) / math.sqrt(len(ms))) if len(ms) > 1 else math.nan,
                    "paired_clips": len(pairs)}
    return out


def correct_rate(posterior: np.ndarray, goals: list[np.ndarray], threshold: float) -> list:
    """Per frame, the share of clips whose decision in force is the goal of that frame (Fig. 2's green curve).

    Shapes: posterior ``(B, T, K)``, ``goals`` ``B`` arrays ``(T,)`` (``clip.goal``); returns ``T`` floats.
    """
    hits = np.zeros(posterior.shape[:2])
    for b in range(posterior.shape[0]):
        recognition = recognize(posterior[b], threshold, HOLD, FPS)
        for t in range(posterior.shape[1]):
            decision = recognition.decision_at(t)
            hits[b, t] = decision is not None and decision.action == goals[b][t]
    return hits.mean(0).tolist()


@contextlib.contextmanager
def open_executor(scheduler=None, workers: int | None = None):
    """A ``concurrent.futures.Executor``: Dask's (``scheduler`` given), a process pool, or ``None`` (``workers=0``).

    ``scheduler`` is a scheduler address (the client is opened and closed here)
    or a ``distributed.Client`` (left open for its owner).
    """
    if scheduler is not None:
        if hasattr(scheduler, "get_executor"):
            yield scheduler.get_executor()
            return
        from distributed import Client

        with Client(scheduler) as client:
            yield client.get_executor()
        return
    if workers == 0:
        yield None
        return
    # spawn, not fork: a forked torch may inherit locked thread pools from the parent.
    context = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
        yield pool


def run_tasks(tasks, scheduler=None, workers: int | None = None, progress: bool = True,
              description: str = "sweep") -> list[dict]:
    """Run ``tasks`` (``run_task``) on the chosen executor; results in task order, a tqdm bar as they finish."""
    from tqdm.auto import tqdm

    tasks = [task.check() for task in tasks]
    results: list = [None] * len(tasks)
    with open_executor(scheduler, workers) as executor, \
            tqdm(total=len(tasks), desc=description, unit="task", disable=not progress) as bar:
        if executor is None:
            for n, task in enumerate(tasks):
                results[n] = run_task(task)
                bar.update()
        else:
            futures = {executor.submit(run_task, task): n for n, task in enumerate(tasks)}
            for future in concurrent.futures.as_completed(futures):
                results[futures[future]] = future.result()
                bar.update()
    return results


def build_tasks(conditions, particles, methods, seeds, clips: int, thresholds=THRESHOLDS, hold: int = HOLD,
                frames: int | None = None) -> list[Task]:
    """The product ``conditions x methods x particles x seeds``; ``ideal`` ignores particles (one task each)."""
    tasks, seen = [], set()
    for name in conditions:
        for method in methods:
            for count in particles:
                for seed in seeds:
                    task = Task(name, method, 1 if method == "ideal" else int(count), int(seed), int(clips),
                                tuple(float(t) for t in thresholds), int(hold), frames).check()
                    if task not in seen:
                        seen.add(task)
                        tasks.append(task)
    return tasks


def sweep(conditions, particles, thresholds, methods, seeds, clips: int = 10, scheduler=None,
          workers: int | None = None, progress: bool = True, hold: int = HOLD, frames: int | None = None) -> list[dict]:
    """Run the sweep and merge it into one table: a row per (condition, particles, threshold, method, seed)."""
    tasks = build_tasks(conditions, particles, methods, seeds, clips, thresholds, hold, frames)
    results = run_tasks(tasks, scheduler=scheduler, workers=workers, progress=progress)
    return [summarise(result, threshold) for result in results for threshold in result["task"]["thresholds"]]


def write_table(rows: list[dict], out: Path, stem: str = "sweep", meta: dict | None = None) -> tuple[Path, Path]:
    """``out/stem.csv`` and ``out/stem.json`` (the rows plus ``meta``: seeds, options, command)."""
    out.mkdir(parents=True, exist_ok=True)
    columns = list(rows[0]) if rows else []
    csv_path, json_path = out / f"{stem}.csv", out / f"{stem}.json"
    with csv_path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns)
        writer.writeheader()
        writer.writerows(rows)
    jsonio.write(json_path, {"meta": meta or {}, "rows": rows})   # strict JSON: NaN -> null
    return csv_path, json_path


def json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def add_parser(subparsers):
    parser = subparsers.add_parser("sweep", help="run (condition x particles x threshold x method x seed) sweeps",
                                   description=__doc__.split("\n\n")[0])
    parser.add_argument("--conditions", nargs="+", default=list(PAPER_CONDITIONS), choices=list(CONDITIONS))
    add_particles_argument(parser, [100, 500])
    parser.add_argument("--thresholds", nargs="+", type=float, default=list(THRESHOLDS))
    parser.add_argument("--methods", nargs="+", default=["smc", "ideal"], choices=list(METHODS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    parser.add_argument("--clips", type=int, default=10, help="clips per condition and seed (default: 10)")
    parser.add_argument("--workers", type=int, default=None,
                        help="local processes (default: one per core; 0: run in this process)")
    parser.add_argument("--scheduler", default=None, help="Dask scheduler address, e.g. tcp://host:8786")
    parser.add_argument("--out", default="sweep-out", help="output folder for sweep.csv / sweep.json")
    parser.set_defaults(func=run)
    return parser


def run(args) -> int:
    started = time.perf_counter()
    rows = sweep(args.conditions, args.particles, args.thresholds, args.methods, args.seeds, clips=args.clips,
                 scheduler=args.scheduler, workers=args.workers)
    meta = {key: getattr(args, key) for key in ("conditions", "particles", "thresholds", "methods", "seeds", "clips",
                                                 "scheduler")}
    meta["wall_time_s"] = time.perf_counter() - started
    csv_path, json_path = write_table(rows, Path(args.out), meta=meta)
    print(f"{len(rows)} rows -> {csv_path}, {json_path} in {meta['wall_time_s']:.1f} s")
    return 0


__all__ = ["CONDITIONS", "Condition", "METHODS", "Task", "build_tasks", "correct_rate", "difference", "ideal_observer",
           "make_clips", "open_executor", "response_frame", "run_task", "run_tasks", "score_clips", "summarise",
           "sweep", "third_of_reach", "write_table"]
