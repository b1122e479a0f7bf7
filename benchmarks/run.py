"""Speed and scale of the compiled SMC engine (issue 7), measured against its bounds in one run.

    python benchmarks/run.py [--quick] [--out BENCHMARKS.json] [--markdown BENCHMARKS.md] [--threads N]

Every figure is measured in the same process and the same minute as the
figures it is compared with, so the ratios hold on a loaded or a quiet machine
(the absolute numbers do not: they are printed with the load average).

(a) one stream, 5 targets, 500 particles, 38 frames: ``msp.compile(...).run``
    vs ``pyro.infer.SMCFilter`` on ``msp.to_pyro`` of the same DBN vs a naive
    hand-written torch loop of the same bootstrap filter vs the RNG bound
    (the time torch takes to draw the 4 normals per particle-step: u and x
    noise in 2-D); medians of interleaved repeats.
(b) 1,000 streams x 500 particles in one batched run: particle-steps per
    second as a fraction of the RNG bound's rate (the fastest of: a large
    buffer, the run's normals at its call sizes, and in L2-sized chunks).
(c) repertoire size: 5 -> 1,000 (-> 10,000) targets at 500 particles.
(d) scaling in particles (100 -> 100,000) and streams (1 -> 2,000), each in a
    fresh subprocess so its peak resident memory (``VmHWM``) is its own;
    the optimal and Rao-Blackwellised methods for reference.

Shapes: observations ``(B, T, 2)``; a particle-step is one particle advanced
by one frame; ``B`` streams x ``P`` particles x ``T`` frames per run.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

import motorsim_ppl as msp
from motorsim_ppl.experiments.compare import method_options
from motorsim_ppl.models import demonstrators, reaching

sys.path.insert(0, str(Path(__file__).resolve().parent))
from speed_report import BEGIN, END, markdown_section, update_markdown  # noqa: E402

FRAMES = 38
PARAMS = dict(reaching.DEFAULTS)
ROOT = Path(__file__).resolve().parent.parent


# -- inputs ---------------------------------------------------------------------------
def clips(targets: np.ndarray, streams: int, seed: int = 0) -> torch.Tensor:
    """Human-like reaches toward random targets: ``(B, T, 2)`` float32."""
    rng = np.random.default_rng(seed)
    goals = rng.integers(0, min(len(targets), 5), streams)
    return torch.stack([demonstrators.human_reach(targets, int(g), frames=FRAMES, seed=rng).z for g in goals])


def observations(z: torch.Tensor) -> dict:
    return {"z": z[0] if z.shape[0] == 1 else z}


# -- the contenders -------------------------------------------------------------------
def ours_fn(targets, z, particles, method="bootstrap", reference=True, kernels="torch"):
    """A full ``run`` (marginals, means and covariances per frame included); compiled once, outside the timing.

    ``reference=True``: the per-node reference engine (``msp.compile_reference``, ``inference/smc.py``);
    ``False``: whatever ``msp.compile`` runs for ``method`` (planned kernels where the model admits them).
    ``kernels="numba"``: the compiled kernels (``inference/jit/``), JIT-compiled in the warm-up call, outside
    the timing (``jit_compile`` reports that cost).
    """
    options = {} if kernels == "torch" else {"kernels": kernels}
    build = msp.compile_reference if reference else msp.compile
    smc = build(reaching.build(targets, **PARAMS), particles=particles, seed=0, **method_options(method), **options)
    obs = observations(z)
    return lambda: smc.run(obs)


def smcfilter_runner(model, guide, z, particles):
    """A closure running Pyro's ``SMCFilter`` over stream 0 of ``z``: ``init`` then ``step`` per frame."""
    import pyro
    from pyro.infer import SMCFilter

    frames = [{"z": z[0, t]} for t in range(z.shape[1])]

    def run():
        pyro.set_rng_seed(0)
        smc = SMCFilter(model, guide, num_particles=particles, max_plate_nesting=0)
        smc.init(frames[0])
        for frame in frames[1:]:
            smc.step(frame)
        return smc

    return run


def pyro_fn(targets, z, particles):
    """``SMCFilter`` over ``msp.to_pyro`` of the same DBN: ``init`` then ``step`` per frame, no summaries."""
    model, guide = msp.to_pyro(reaching.build(targets, **PARAMS))
    return smcfilter_runner(model, guide, z, particles)


class NativePyroReaching:
    """The reaching model written directly in Pyro (model and bootstrap guide in one), for reference.

    It shows what ``msp.to_pyro``'s generic wrapping costs on top of Pyro's own tracing.
    """

    def __init__(self, targets, observe: bool):
        self.targets, self.observe, p = torch.as_tensor(targets, dtype=torch.float32), observe, PARAMS
        self.x0 = torch.tensor(p["x0"], dtype=torch.float32)

    def init(self, state, frame):
        import pyro
        import pyro.distributions as dist

        p = PARAMS
        i = pyro.sample("i", dist.Categorical(torch.full((len(self.targets),), 1.0 / len(self.targets))))
        x = pyro.sample("x", dist.Normal(self.x0, p["sigma_0"]).to_event(1))
        if self.observe:
            pyro.sample("z", dist.Normal(x, p["sigma_o"]).to_event(1), obs=frame["z"])
            state["i"], state["x"] = i, x

    def step(self, state, frame):
        import pyro
        import pyro.distributions as dist

        p, i, x = PARAMS, state["i"], state["x"]
        u = pyro.sample("u", dist.Normal(p["gain"] * (self.targets[i] - x), p["sigma_i"]).to_event(1))
        x = pyro.sample("x", dist.Normal(x + p["dt"] * u, p["sigma_f"]).to_event(1))
        if self.observe:
            pyro.sample("z", dist.Normal(x, p["sigma_o"]).to_event(1), obs=frame["z"])
            state["x"], state["u"] = x, u


def pyro_native_fn(targets, z, particles):
    """``SMCFilter`` on the hand-written Pyro model: Pyro at its best on this task."""

    model, guide = NativePyroReaching(targets, True), NativePyroReaching(targets, False)
    return smcfilter_runner(model, guide, z, particles)


def naive_fn(targets, z, particles):
    """The same bootstrap filter written by hand in torch: the goal marginal per frame, systematic resampling."""
    g = torch.as_tensor(targets, dtype=torch.float32)
    p = PARAMS
    batch, frames, dim = z.shape
    log_norm = -dim * (math.log(p["sigma_o"]) + 0.5 * math.log(2 * math.pi))

    def log_lik(zt, x):
        return log_norm - 0.5 * (((zt.unsqueeze(1) - x) / p["sigma_o"]) ** 2).sum(-1)

    def run():
        gen = torch.Generator().manual_seed(0)
        i = torch.randint(len(g), (batch, particles), generator=gen)
        x = torch.tensor(p["x0"], dtype=torch.float32) + p["sigma_0"] * torch.randn(batch, particles, dim,
                                                                                    generator=gen)
        log_w, posterior = log_lik(z[:, 0], x), []
        grid = torch.arange(particles, dtype=torch.float32)
        for t in range(frames):
            if t:
                u = p["gain"] * (g[i] - x) + p["sigma_i"] * torch.randn(x.shape, generator=gen)
                x = x + p["dt"] * u + p["sigma_f"] * torch.randn(x.shape, generator=gen)
                log_w = log_w + log_lik(z[:, t], x)
            log_w = log_w - torch.logsumexp(log_w, -1, keepdim=True)
            w = log_w.exp()
            posterior.append(torch.zeros(batch, len(g)).scatter_add_(1, i, w))
            resample = (1.0 / (w * w).sum(-1) < 0.5 * particles).unsqueeze(-1)
            u_grid = (grid + torch.rand(batch, 1, generator=gen)) / particles
            ancestors = torch.searchsorted(w.cumsum(-1), u_grid).clamp_max(particles - 1)
            ancestors = torch.where(resample, ancestors, torch.arange(particles))
            i, x = i.gather(1, ancestors), x.gather(1, ancestors.unsqueeze(-1).expand_as(x))
            log_w = torch.where(resample, -math.log(particles), log_w)
        return torch.stack(posterior, 1)

    return run


def rng_rate(numel: int = 4_000_000, repeats: int = 9, cpu: bool = False) -> float:
    """The RNG bound in particle-steps per second: float32 ``normal_`` on a large buffer / 4 normals each.

    ``cpu``: per second of this process's CPU time instead of wall time.
    """
    buffer, gen = torch.empty(numel), torch.Generator().manual_seed(0)
    buffer.normal_(generator=gen)
    clock = time.process_time if cpu else time.perf_counter
    times = []
    for _ in range(repeats):
        start = clock()
        buffer.normal_(generator=gen)
        times.append(clock() - start)
    return numel / 4 / statistics.median(times)


def rng_at_call_size_fn(streams, particles, frames=FRAMES):
    """The normals of one run drawn at the engine's call sizes (two ``(B, P, 2)`` draws per frame)."""
    gen = torch.Generator().manual_seed(0)

    def run():
        for _ in range(frames):
            torch.randn(streams, particles, 2, generator=gen)
            torch.randn(streams, particles, 2, generator=gen)

    return run


def rng_chunked_fn(streams, particles, frames=FRAMES, chunk=1 << 16):
    """The normals of one run drawn into one reused ``(4, B, P)`` buffer, ``chunk`` at a time (``chunk``
    float32 fit in L2; torch's draw of a multiple of 16 normals gives the bits of one call)."""
    gen, buffer = torch.Generator().manual_seed(0), torch.empty(4, streams, particles)
    parts = buffer.view(-1).split(chunk)

    def run():
        for _ in range(frames):
            for part in parts:
                part.normal_(generator=gen)

    return run


# -- timing ---------------------------------------------------------------------------
def interleaved(fns: dict, repeats: int, cpu: dict | None = None) -> dict:
    """Median wall seconds per call of each function, the calls interleaved round-robin after one warm-up each.

    ``cpu``, when given, receives the median CPU seconds of this process per call: on a
    machine shared with other jobs, wall time also counts the time spent descheduled.
    """
    for fn in fns.values():
        fn()
    times: dict = {name: [] for name in fns}
    cpu_times: dict = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            start, start_cpu = time.perf_counter(), time.process_time()
            fn()
            times[name].append(time.perf_counter() - start)
            cpu_times[name].append(time.process_time() - start_cpu)
    if cpu is not None:
        cpu.update({name: statistics.median(ts) for name, ts in cpu_times.items()})
    return {name: statistics.median(ts) for name, ts in times.items()}


def single_stream(repeats: int) -> dict:
    """(a): ours (the per-node bootstrap) and fused (bootstrap on planned kernels) vs Pyro vs naive vs RNG."""
    targets, particles = demonstrators.layout(5), 500
    z = clips(targets, 1)
    fns = {"ours": ours_fn(targets, z, particles), "fused": ours_fn(targets, z, particles, reference=False),
           "pyro": pyro_fn(targets, z, particles),
           "pyro_native": pyro_native_fn(targets, z, particles), "naive_torch": naive_fn(targets, z, particles),
           "rng_call_size": rng_at_call_size_fn(1, particles)}
    cpu: dict = {}
    seconds = interleaved(fns, repeats, cpu)
    seconds["rng_bound"] = particles * FRAMES / rng_rate()
    cpu["rng_bound"] = particles * FRAMES / rng_rate(cpu=True)
    out = {"seconds": seconds, "cpu_seconds": cpu, "ms_per_frame": {k: 1e3 * v / FRAMES for k, v in seconds.items()},
           "cpu_speedup_vs_pyro": cpu["pyro"] / cpu["ours"],
           "cpu_speedup_vs_pyro_native": cpu["pyro_native"] / cpu["ours"],
           "cpu_ours_over_naive": cpu["ours"] / cpu["naive_torch"],
           "fused_speedup_vs_pyro": seconds["pyro"] / seconds["fused"],
           "cpu_fused_speedup_vs_pyro": cpu["pyro"] / cpu["fused"],
           "fused_over_naive": seconds["fused"] / seconds["naive_torch"],
           "speedup_vs_pyro": seconds["pyro"] / seconds["ours"],
           "speedup_vs_pyro_native": seconds["pyro_native"] / seconds["ours"],
           "ours_over_naive": seconds["ours"] / seconds["naive_torch"],
           "ours_over_rng_bound": seconds["ours"] / seconds["rng_bound"],
           "ours_over_rng_call_size": seconds["ours"] / seconds["rng_call_size"]}
    return out


ACCEPTANCE = ("default", "bootstrap", "bootstrap_numba", "optimal", "optimal_iid", "rao_blackwell",
              "rao_blackwell_novelty", "rao_blackwell_numba")


def contender_options(name: str) -> dict:
    """``msp.compile`` options of an acceptance contender (``default``: none at all)."""
    if name == "default":
        return {}
    if name == "rao_blackwell_novelty":
        return {"rao_blackwellize": True, "novelty": msp.inference.KLNovelty()}
    if name.endswith("_numba"):   # the opt-in compiled kernels (inference/jit/), their compile time in jit_compile()
        return {**method_options(name[:-len("_numba")]), "kernels": "numba"}
    return method_options(name)


def planning_ms(targets, particles: int, options: dict, repeats: int = 5) -> float:
    """Median compile-stage wall time in ms (``smc.planning_ms``: analysis and kernel planning)."""
    net = reaching.build(targets, **PARAMS)
    return statistics.median(msp.compile(net, particles=particles, seed=0, **options).planning_ms
                             for _ in range(repeats))


def acceptance(repeats: int) -> dict:
    """Issue 13's single-stream ratios: every method vs Pyro's SMCFilter on ``msp.to_pyro``, in one run."""
    targets, particles = demonstrators.layout(5), 500
    z = clips(targets, 1)
    net, obs = reaching.build(targets, **PARAMS), observations(z)
    compiled = {name: msp.compile(net, particles=particles, seed=0, **contender_options(name)) for name in ACCEPTANCE}
    fns = {name: (lambda smc=smc: smc.run(obs)) for name, smc in compiled.items()}
    fns["pyro"] = pyro_fn(targets, z, particles)
    cpu: dict = {}
    seconds = interleaved(fns, repeats, cpu)
    return {"seconds": seconds, "cpu_seconds": cpu,
            "method": {name: smc.method for name, smc in compiled.items()},
            "engine": {name: type(smc.engine).__name__ for name, smc in compiled.items()},
            "planning_ms": {name: planning_ms(targets, particles, contender_options(name)) for name in ACCEPTANCE},
            "speedup_vs_pyro": {name: seconds["pyro"] / seconds[name] for name in ACCEPTANCE},
            "cpu_speedup_vs_pyro": {name: cpu["pyro"] / cpu[name] for name in ACCEPTANCE},
            "cold_start": in_subprocess({"cold_start": True}, 1), "jit_compile": jit_compile(),
            "jit_compile_rao_blackwell": jit_compile("rao_blackwell")}


def jit_compile(method: str = "bootstrap") -> dict:
    """``kernels="numba"``'s one-time cost for ``method``, each in a fresh process: the first compile ever (an empty
    numba cache: numba compiles the kernels) and a warm start (the cache that run left: numba loads them), as
    ``cold_start``."""
    import tempfile

    with tempfile.TemporaryDirectory() as cache:
        environment = {**os.environ, "NUMBA_CACHE_DIR": cache}
        return {label: in_subprocess({"cold_start": True, "kernels": "numba", "method": method}, 1, environment)
                for label in ("first_ever", "cached")}


def cold_start(kernels: str = "torch", method: str = "bootstrap") -> dict:
    """In a fresh process (torch and the package imported): ``msp.compile`` of the reaching model plus its first
    ``run``, the one-time costs included."""
    targets = demonstrators.layout(5)
    z = clips(targets, 1, seed=5)
    start = time.perf_counter()
    options = {} if kernels == "torch" else {**method_options(method), "kernels": kernels}
    smc = msp.compile(reaching.build(targets, **PARAMS), particles=500, seed=0, **options)
    compiled = time.perf_counter()
    smc.run(observations(z))
    done = time.perf_counter()
    return {"method": smc.method, "compile_s": compiled - start, "first_run_s": done - compiled,
            "compile_and_first_run_s": done - start}


def threads(repeats: int) -> dict:
    """The single-stream run under 1 thread and under the default count, interleaved."""
    targets, default = demonstrators.layout(5), torch.get_num_threads()
    run = ours_fn(targets, clips(targets, 1), 500)

    def under(count):
        def timed():
            torch.set_num_threads(count)
            try:
                run()
            finally:
                torch.set_num_threads(default)
        return timed

    counts = sorted({1, os.cpu_count() or 1, default})
    cpu: dict = {}
    seconds = interleaved({f"threads_{c}": under(c) for c in counts}, repeats, cpu)
    return {"seconds": seconds, "cpu_seconds": cpu, "default_threads": default}


def batched(streams: int, repeats: int) -> dict:
    """(b): ``streams`` x 500 particles in one run; particle-steps per second over the RNG bound's rate."""
    targets, particles = demonstrators.layout(5), 500
    z = clips(targets, streams, seed=1)
    numba = msp.compile(reaching.build(targets, **PARAMS), particles=particles, seed=0, proposal="bootstrap",
                        kernels="numba")
    fns = {"ours": ours_fn(targets, z, particles), "fused": ours_fn(targets, z, particles, reference=False),
           "fused_numba": lambda: numba.run(observations(z)),
           "rao_blackwell": ours_fn(targets, z, particles, "rao_blackwell", reference=False),
           "rao_blackwell_numba": ours_fn(targets, z, particles, "rao_blackwell", reference=False, kernels="numba"),
           "naive_torch": naive_fn(targets, z, particles), "rng_call_size": rng_at_call_size_fn(streams, particles),
           "rng_chunked": rng_chunked_fn(streams, particles)}
    cpu: dict = {}
    seconds = interleaved(fns, repeats, cpu)
    steps = streams * particles * FRAMES
    # ``rng_call_size`` and ``rng_chunked`` draw the run's 4 normals per particle-step interleaved with the
    # contenders: the bound is the fastest of them and the large-buffer rate, so neither a quiet moment nor
    # a slow way of drawing can flatter the ratio (drawing in L2-sized chunks, as the planned kernels do,
    # is ~1.3x faster than two (B, P, 2) calls at this size).
    rate = max(rng_rate(), steps / seconds["rng_call_size"], steps / seconds["rng_chunked"])
    cpu_rate = max(rng_rate(cpu=True), steps / cpu["rng_call_size"], steps / cpu["rng_chunked"])
    rates = {k: steps / v for k, v in seconds.items()}
    return {"streams": streams, "particles": particles, "frames": FRAMES, "seconds": seconds, "cpu_seconds": cpu,
            "particle_steps_per_s": rates, "rng_bound_particle_steps_per_s": rate,
            "ours_fraction_of_rng_bound": rates["ours"] / rate,
            "naive_fraction_of_rng_bound": rates["naive_torch"] / rate,
            "fused_fraction_of_rng_bound": rates["fused"] / rate,
            "fused_numba_fraction_of_rng_bound": rates["fused_numba"] / rate,
            "cpu_fused_numba_fraction_of_rng_bound": steps / cpu["fused_numba"] / cpu_rate,
            "rao_blackwell_fraction_of_rng_bound": rates["rao_blackwell"] / rate,
            "cpu_rao_blackwell_fraction_of_rng_bound": steps / cpu["rao_blackwell"] / cpu_rate,
            "rao_blackwell_numba_fraction_of_rng_bound": rates["rao_blackwell_numba"] / rate,
            "cpu_rao_blackwell_numba_fraction_of_rng_bound": steps / cpu["rao_blackwell_numba"] / cpu_rate,
            "cpu_fused_fraction_of_rng_bound": steps / cpu["fused"] / cpu_rate,
            "cpu_rng_bound_particle_steps_per_s": cpu_rate,
            "cpu_ours_fraction_of_rng_bound": steps / cpu["ours"] / cpu_rate,
            "cpu_naive_fraction_of_rng_bound": steps / cpu["naive_torch"] / cpu_rate}


def repertoire(sizes: list, repeats: int) -> dict:
    """(c): time per single-stream run with ``K`` targets at 500 particles, relative to ``K = 5``."""
    z = clips(demonstrators.layout(5), 1, seed=2)
    fns = {f"K={k}": ours_fn(demonstrators.layout(k), z, 500) for k in sizes}
    cpu: dict = {}
    seconds = interleaved(fns, repeats, cpu)
    base, cpu_base = seconds[f"K={sizes[0]}"], cpu[f"K={sizes[0]}"]
    return {"seconds": seconds, "ratio_to_smallest": {k: v / base for k, v in seconds.items()},
            "cpu_seconds": cpu, "cpu_ratio_to_smallest": {k: v / cpu_base for k, v in cpu.items()}}


class TowardTheObservation:
    """A user proposal (``docs/guides/proposal.md``): ``u_t ~ N((z_t - x_{t-1}) / dt, scale^2)`` per particle."""

    num_particles = None   # set by msp.compile

    def __init__(self, dt: float = 0.04, scale: float = 0.4):
        self.dt, self.scale = dt, scale

    def __call__(self, t, previous, frame, generator):
        if t == 0:
            return {}
        z, present = frame["z"]
        x = previous["x"]
        target = (z.unsqueeze(1).to(x.dtype) - x) / self.dt
        target = torch.where(present.all(-1).reshape(-1, 1, 1), target, torch.zeros_like(target))
        u = target + self.scale * torch.randn(x.shape, generator=generator, dtype=x.dtype)
        log_q = torch.distributions.Normal(target, self.scale).log_prob(u).sum(-1).double()
        return {"u": (u, log_q)}


class ControlGuide:
    """The same proposal as a Pyro guide (``docs/guides/pyro_guide.md``'s protocol, ``SMCFilter``'s)."""

    def __init__(self, dt: float = 0.04, scale: float = 0.4):
        self.dt, self.scale = dt, scale

    def init(self, state, obs):
        pass

    def step(self, state, obs):
        import pyro
        import pyro.distributions as dist

        pyro.sample("u", dist.Normal((obs["z"] - state["x"]) / self.dt, self.scale).to_event(1))


def proposal_fn(targets, z, particles, proposal, reference=False):
    """A ``run`` with a user proposal or Pyro guide (the planned kernels, or ``msp.compile_reference``)."""
    build = msp.compile_reference if reference else msp.compile
    smc = build(reaching.build(targets, **PARAMS), particles=particles, seed=0, proposal=proposal)
    obs = observations(z)
    return lambda: smc.run(obs)


PROPOSALS = ("proposal", "proposal_per_node", "pyro_guide", "pyro_guide_per_node")


def methods(repeats: int) -> dict:
    """Bootstrap, optimal (SQMC and i.i.d.), Rao-Blackwellised runs and a user proposal (a callable, a Pyro guide;
    planned and per-node), one stream, 5 targets, 500 particles, with Pyro's SMCFilter on the same model."""
    targets = demonstrators.layout(5)
    z = clips(targets, 1)
    fns = {m: ours_fn(targets, z, 500, m) for m in ("bootstrap", "optimal", "optimal_iid", "rao_blackwell")}
    fns["bootstrap_planned"] = ours_fn(targets, z, 500, "bootstrap", reference=False)
    fns["proposal"] = proposal_fn(targets, z, 500, TowardTheObservation())
    fns["proposal_per_node"] = proposal_fn(targets, z, 500, TowardTheObservation(), reference=True)
    fns["pyro_guide"] = proposal_fn(targets, z, 500, ControlGuide())
    fns["pyro_guide_per_node"] = proposal_fn(targets, z, 500, ControlGuide(), reference=True)
    fns["pyro"] = pyro_fn(targets, z, 500)
    cpu: dict = {}
    seconds = interleaved(fns, repeats, cpu)
    return {"seconds": seconds, "ratio_to_bootstrap": {k: v / seconds["bootstrap"] for k, v in seconds.items()},
            "cpu_seconds": cpu, "speedup_vs_pyro": {k: seconds["pyro"] / v for k, v in seconds.items()},
            "cpu_speedup_vs_pyro": {k: cpu["pyro"] / v for k, v in cpu.items()}}


def breakdown(streams: int, repeats: int) -> dict:
    """Where a bootstrap run's time goes: the program's propagate and summarise, the resampling scheme, the rest.

    "engine rest" is the SMC engine's own work (normalisation, ESS, gathering the
    resampled particles, the generator state, the state records) and the result's assembly.
    """
    targets = demonstrators.layout(5)
    # the per-node engine: the one with parts to time
    smc = msp.compile_reference(reaching.build(targets, **PARAMS), particles=500, seed=0, proposal="bootstrap")
    obs, spent = observations(clips(targets, streams, seed=4)), {}

    def timed(label, fn):
        def wrapped(*args, **kwargs):
            start = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                spent[label] = spent.get(label, 0.0) + time.perf_counter() - start
        return wrapped

    program = smc.engine.program
    program.propagate = timed("propagate", program.propagate)
    program.summarise = timed("summarise", program.summarise)
    smc.engine.resample_fn = timed("resampling scheme", smc.engine.resample_fn)
    smc.run(obs)
    spent.clear()
    start = time.perf_counter()
    for _ in range(repeats):
        smc.run(obs)
    total = (time.perf_counter() - start) / repeats
    parts = {k: v / repeats for k, v in spent.items()}
    parts["engine rest"] = total - sum(parts.values())
    return {"streams": streams, "seconds_per_run": total,
            "us_per_frame": {k: 1e6 * v / FRAMES for k, v in parts.items()},
            "share": {k: v / total for k, v in parts.items()}}


# -- scaling in subprocesses (peak memory) --------------------------------------------
def peak_resident_mib() -> float:
    """This process's peak resident memory in MiB.

    ``VmHWM`` (Linux) belongs to the address space, so a fresh subprocess starts
    from zero; ``ru_maxrss`` would inherit the parent's peak across ``exec``.
    """
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def worker(config: dict) -> dict:
    """One configuration in this (fresh) process: seconds per run and peak resident memory."""
    targets = demonstrators.layout(config.get("targets", 5))
    ours_fn(targets, clips(targets, 1, seed=3), 100, config.get("method", "bootstrap"))()   # one-time costs
    z = clips(targets, config["streams"], seed=3)
    before = peak_resident_mib()
    run = ours_fn(targets, z, config["particles"], config.get("method", "bootstrap"))
    times, cpu_times = [], []
    for _ in range(config.get("repeats", 1)):
        start, start_cpu = time.perf_counter(), time.process_time()
        run()
        times.append(time.perf_counter() - start)
        cpu_times.append(time.process_time() - start_cpu)
    peak = peak_resident_mib()
    steps = config["streams"] * config["particles"] * FRAMES
    seconds = min(times)
    return {**config, "seconds": seconds, "cpu_seconds": min(cpu_times), "particle_steps_per_s": steps / seconds,
            "peak_rss_mib": peak, "run_rss_increase_mib": peak - before}


def in_subprocess(config: dict, threads_count: int, environment: dict | None = None) -> dict:
    command = [sys.executable, __file__, "--worker", json.dumps(config), "--threads", str(threads_count)]
    done = subprocess.run(command, capture_output=True, text=True, check=True, env=environment)
    return json.loads(done.stdout.strip().splitlines()[-1])


def scaling(quick: bool, threads_count: int) -> dict:
    """(d): particles 100 -> 100,000 (one stream) and streams 1 -> 2,000 (500 particles)."""
    particle_counts = [100, 10_000, 100_000] if quick else [100, 1_000, 10_000, 100_000]
    stream_counts = [1, 100, 2_000] if quick else [1, 10, 100, 1_000, 2_000]
    repeats = 1 if quick else 3
    rows = {"particles": [], "streams": []}
    for count in particle_counts:
        rows["particles"].append(in_subprocess({"streams": 1, "particles": count, "repeats": repeats},
                                               threads_count))
    for count in stream_counts:
        rows["streams"].append(in_subprocess({"streams": count, "particles": 500,
                                              "repeats": 1 if count >= 1000 else repeats}, threads_count))
    return rows


# -- report ---------------------------------------------------------------------------
def machine() -> dict:
    model = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        commit = subprocess.run(["git", "describe", "--always", "--dirty"], cwd=ROOT, capture_output=True,
                                text=True, timeout=10).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        commit = "unknown"
    return {"cpu": model, "cores": os.cpu_count(), "torch": torch.__version__, "threads": torch.get_num_threads(),
            "commit": commit,
            "python": platform.python_version(), "load_average_1min": os.getloadavg()[0]}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats and sizes (a couple of minutes)")
    parser.add_argument("--out", type=Path, default=None, help="write the figures as JSON")
    parser.add_argument("--markdown", type=Path, default=None,
                        help="update this file's benchmark section (default: BENCHMARKS.md unless --quick)")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    parser.add_argument("--only", default=None, help="comma-separated stages to run (default: all)")
    parser.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.worker:
        config = json.loads(args.worker)
        print(json.dumps(cold_start(config.get("kernels", "torch"), config.get("method", "bootstrap"))
                         if config.get("cold_start") else worker(config)))
        return 0
    repeats = 5 if args.quick else 15
    results = {"machine": machine(), "quick": args.quick}
    stages = [("acceptance", lambda: acceptance(repeats)), ("single_stream", lambda: single_stream(repeats)),
              ("threads", lambda: threads(3 if args.quick else 7)),
              ("batched", lambda: batched(1000, 2 if args.quick else 5)),
              ("breakdown", lambda: {"single": breakdown(1, repeats), "batched": breakdown(1000, 1)}),
              ("repertoire", lambda: repertoire([5, 1000] if args.quick else [5, 100, 1000, 10_000], repeats)),
              ("methods", lambda: methods(3 if args.quick else repeats)),
              ("scaling", lambda: scaling(args.quick, torch.get_num_threads()))]
    chosen = set(args.only.split(",")) if args.only else {name for name, _ in stages}
    for name, stage in stages:
        if name not in chosen:
            continue
        start = time.perf_counter()
        results[name] = stage()
        print(f"[{name}: {time.perf_counter() - start:.1f} s]", file=sys.stderr, flush=True)
    results["machine"]["load_average_1min_end"] = os.getloadavg()[0]
    if not args.only:
        print(markdown_section(results))
    if args.out:
        args.out.write_text(json.dumps(results, indent=2) + "\n")
    markdown = args.markdown or (None if args.quick or args.only else ROOT / "BENCHMARKS.md")
    if markdown:
        update_markdown(markdown, markdown_section(results), BEGIN, END)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
