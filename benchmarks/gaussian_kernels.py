"""Speed of the square-root Gaussian kernels against the covariance-form ones they replaced (issue 18).

    python benchmarks/gaussian_kernels.py [--repeats 7] [--particles 500] [--streams 1] [--markdown BENCHMARKS.md]

The baseline is the pre-issue-18 algorithm (``block_moments`` with an explicit
``(I - M)^{-1}``, then ``condition`` by ``cholesky_inverse`` and a covariance
subtraction), copied below verbatim and run on the same assembled block
(``SlicePrograms._block_system``), so the ratio isolates the kernels. Both are
timed in the same process, interleaved, on the paper's reaching model (5
targets, human-like minimum-jerk reaches, 38 frames): the Rao-Blackwellised
filter, the optimal proposal (SQMC) and the IMM filter's per-mode Kalman step
(all on the per-node engine, ``msp.compile_reference``). Medians of
``--repeats`` runs; ratio = new / baseline (<= 1.1 is the target).
"""
from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch
from speed_report import update_markdown  # noqa: E402  (one section writer for every benchmark)

import motorsim_ppl as msp
from motorsim_ppl.compiler import programs
from motorsim_ppl.compiler.exact import imm_approximate
from motorsim_ppl.inference.gaussian import BlockPosterior, shared
from motorsim_ppl.models import demonstrators, reaching

ROOT = Path(__file__).resolve().parent.parent
BEGIN, END = "<!-- gaussian-kernels:begin -->", "<!-- gaussian-kernels:end -->"


# -- the baseline: the covariance-form kernels before issue 18 ------------------------------
def baseline_block_moments(M, C, c, noise_var, prev_mean=None, prev_cov=None):
    c = c.double()
    num = c.shape[-1]
    eye = torch.eye(num, dtype=torch.float64, device=c.device)
    lower = eye - M.double()
    inverse = torch.linalg.solve_triangular(lower, eye.expand_as(lower), upper=False, unitriangular=True)
    drive_mean = c
    drive_cov = torch.diag_embed(noise_var.double())
    if prev_mean is not None:
        C = C.double()
        drive_mean = drive_mean + (C @ prev_mean.double().unsqueeze(-1)).squeeze(-1)
        drive_cov = drive_cov + C @ prev_cov.double() @ C.transpose(-1, -2)
    mean = (inverse @ drive_mean.unsqueeze(-1)).squeeze(-1) if inverse.dim() > 2 else drive_mean @ inverse.T
    cov = inverse @ drive_cov @ inverse.transpose(-1, -2)
    return mean, 0.5 * (cov + cov.transpose(-1, -2))


def baseline_condition(mean, cov, latent_index, observed_index, value, present):
    latent = mean[..., latent_index]
    present = present.to(torch.bool)
    value = torch.where(present, value.double(), torch.zeros((), dtype=torch.float64))
    pair = present.unsqueeze(-1) & present.unsqueeze(-2)
    eye = torch.eye(len(observed_index), dtype=torch.float64, device=mean.device)
    s_oo = torch.where(pair, cov[..., observed_index, :][..., :, observed_index], eye)
    s_ao = cov[..., latent_index, :][..., :, observed_index] * present.unsqueeze(-2)
    residual = (value - mean[..., observed_index]) * present
    chol, info = torch.linalg.cholesky_ex(s_oo)
    if bool((info > 0).any()):
        chol = torch.linalg.cholesky(s_oo + 1e-12 * eye)
    precision = torch.cholesky_inverse(chol)
    solved = precision @ residual.unsqueeze(-1)
    gain_t = precision @ s_ao.transpose(-1, -2)
    post_mean = latent + (s_ao @ solved).squeeze(-1)
    post_cov = cov[..., latent_index, :][..., :, latent_index] - s_ao @ gain_t
    post_cov = 0.5 * (post_cov + post_cov.transpose(-1, -2))
    log_det = 2 * torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)
    quad = (residual.unsqueeze(-1) * solved).sum((-1, -2))
    count = present.double().sum(-1)
    return BlockPosterior(post_mean, post_cov, -0.5 * (quad + log_det + count * math.log(2 * math.pi)))


def baseline_block(self, plan, values, previous, frame, shape, generator):
    """``SlicePrograms._block`` with the baseline kernels (diagonal noise: the reaching model's)."""
    M, C, c, G = self._block_system(plan, values, previous, shape)
    noise_var = torch.diagonal(G, dim1=-2, dim2=-1) ** 2
    carried = previous.gaussian if self.method == "rao_blackwell" else None
    carried = (carried[0], shared(carried[1], 2)) if carried is not None else (None, None)
    mean, cov = baseline_block_moments(M, C, c, noise_var, *carried)
    observed = [n for n in plan.block if n in plan.observed]
    obs_value = torch.cat([frame[n][0] for n in observed], -1).unsqueeze(1)
    obs_present = torch.cat([frame[n][1] for n in observed], -1).unsqueeze(1)
    posterior = baseline_condition(mean, cov, plan.latent_index, plan.observed_index, obs_value, obs_present)
    for name in observed:
        values[name] = frame[name][0].unsqueeze(1).expand(*shape, -1)
    post_cov = posterior.cov.expand(*posterior.mean.shape, posterior.mean.shape[-1])
    return (posterior.mean, post_cov), posterior.log_likelihood, None


# -- timing ---------------------------------------------------------------------------------
def engines(particles: int):
    net = reaching.build(demonstrators.layout(5), **reaching.DEFAULTS)
    # msp.compile_reference: the per-node engine (programs.py), which runs these kernels; the planned-kernel
    # engine that msp.compile picks by default for float32 runs its own block algebra (fused_block.py).
    return {
        "rao_blackwell": msp.compile_reference(net, particles=particles, seed=0, rao_blackwellize=True),
        "optimal (SQMC)": msp.compile_reference(net, particles=particles, seed=0, proposal="optimal"),
        # msp.exact's batched bank (exact_bank.py, issue 13) mirrors this algorithm in its own module and has its
        # own benchmark (benchmarks/exact_bank.py); the IMM filter's per-mode step runs these kernels.
        "IMM (per-mode Kalman step)": imm_approximate(net),
    }


def observations(streams: int) -> dict:
    rng = np.random.default_rng(0)
    targets = demonstrators.layout(5)
    z = torch.stack([demonstrators.human_reach(targets, int(g), frames=38, seed=rng).z
                     for g in rng.integers(0, 5, streams)])
    return {"z": z if streams > 1 else z[0]}


def check_engines(engines_: dict) -> None:
    """Every engine timed here must run ``SlicePrograms`` (else the baseline swap would time nothing)."""
    for label, engine in engines_.items():
        program = getattr(getattr(engine, "engine", engine), "program", None)
        if not isinstance(program, programs.SlicePrograms):
            raise SystemExit(f"{label}: runs {type(engine).__name__}, not the per-node SlicePrograms")


def timed(engine, obs, kernels: str) -> tuple[float, torch.Tensor]:
    original = programs.SlicePrograms._block
    if kernels == "baseline":
        programs.SlicePrograms._block = baseline_block
    try:
        start = time.perf_counter()
        result = engine.run(obs)
        return time.perf_counter() - start, torch.as_tensor(result.log_evidence)
    finally:
        programs.SlicePrograms._block = original


def measure(repeats: int, particles: int, streams: int) -> list[dict]:
    obs, rows, chosen = observations(streams), [], engines(particles)
    check_engines(chosen)
    for label, engine in chosen.items():
        times = {"square-root": [], "baseline": []}
        evidence = {}
        for _ in range(repeats):
            for kernels in times:   # interleaved: load drifts hit both alike
                seconds, evidence[kernels] = timed(engine, obs, kernels)
                times[kernels].append(seconds)
        new, old = statistics.median(times["square-root"]), statistics.median(times["baseline"])
        rows.append({"method": label, "square_root_ms": 1e3 * new, "baseline_ms": 1e3 * old, "ratio": new / old,
                     "log_evidence_difference": float((evidence["square-root"] - evidence["baseline"]).abs().max())})
    return rows


def markdown(rows: list[dict], args) -> str:
    lines = [BEGIN, "## Square-root Gaussian kernels vs the covariance-form baseline (issue 18)", "",
             f"`python benchmarks/gaussian_kernels.py --repeats {args.repeats} --particles {args.particles} "
             f"--streams {args.streams}`: reaching model, 5 targets, 38 frames, {args.particles} particles, "
             f"{args.streams} stream(s), 1 torch thread, load average {os.getloadavg()[0]:.1f}; medians of "
             f"{args.repeats} interleaved runs in one process.", "",
             "| method | square-root (ms) | baseline (ms) | ratio | max abs log-evidence difference |",
             "|---|---:|---:|---:|---:|"]
    for row in rows:
        lines.append(f"| {row['method']} | {row['square_root_ms']:.1f} | {row['baseline_ms']:.1f} | "
                     f"{row['ratio']:.3f} | {row['log_evidence_difference']:.1e} |")
    return "\n".join(lines + ["", END])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--particles", type=int, default=500)
    parser.add_argument("--streams", type=int, default=1)
    parser.add_argument("--markdown", type=Path, default=None, help="update this file's section (BENCHMARKS.md)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    rows = measure(args.repeats, args.particles, args.streams)
    section = markdown(rows, args)
    print(section)
    if args.markdown is not None:
        update_markdown(args.markdown, section, BEGIN, END)
    return 0


if __name__ == "__main__":
    sys.exit(main())
