"""``msp.exact`` (the batched Kalman bank) against a plain numpy Kalman bank, in one run.

    python benchmarks/exact_bank.py [--repeats 30] [--markdown BENCHMARKS.md]

Two workloads of issue 13: one 38-frame reach over 5 targets, and 150 goals x 150
streams (38 frames each). Each engine is timed on ``run(observations)`` after its
construction (planning once per model is the point of the design; its cost is
reported beside). The baseline is the Kalman bank one writes in numpy in 30 lines:
a textbook filter on the hand position ``x`` (the control integrated out), batched
over goals and streams with broadcasting. Both must agree to 1e-9 on every
posterior, or the script fails. Also shown: the previous ``msp.exact`` bank (the
Rao-Blackwellised particle program with one particle per goal) and the bank's torch
backend (the differentiable one ``msp.fit`` uses). Median of repeats (the two
contenders of the ratio alternate), one torch and one BLAS thread.
"""
from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

# One BLAS thread, like torch below: on a small shared machine idle BLAS workers spinning
# between calls slow both contenders by several times, and unevenly.
for _variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from speed_report import update_markdown  # noqa: E402  (one section writer for every benchmark)

import motorsim_ppl as msp  # noqa: E402
from motorsim_ppl.compiler.exact_bank import KalmanBank  # noqa: E402
from motorsim_ppl.compiler.planning import plan_slices, stratified_allocation  # noqa: E402
from motorsim_ppl.inference.smc import SMCEngine  # noqa: E402
from motorsim_ppl.models import demonstrators, reaching  # noqa: E402

BEGIN, END = "<!-- benchmarks/exact_bank.py: begin -->", "<!-- benchmarks/exact_bank.py: end -->"
PARAMETERS = dict(gain=1.0, sigma_i=0.3, sigma_f=0.005, sigma_o=0.01, x0=(0.0, 0.0), sigma_0=0.02, dt=0.04)


def numpy_bank(z, targets, gain, sigma_i, sigma_f, sigma_o, x0, sigma_0, dt):
    """Plain numpy Kalman bank: ``z`` ``(B, T, D)`` -> ``p(goal | z_0:t)`` ``(B, T, K)``, log-evidence ``(B,)``."""
    streams, frames, dim = z.shape
    eye = np.eye(dim)
    F, Q, R = (1 - dt * gain) * eye, (dt**2 * sigma_i**2 + sigma_f**2) * eye, sigma_o**2 * eye
    drift = dt * gain * targets                                            # (K, D)
    num = len(targets)
    mean = np.broadcast_to(np.asarray(x0, dtype=np.float64), (streams, num, dim))
    cov = np.broadcast_to(sigma_0**2 * eye, (num, dim, dim))               # shared by the streams
    log_w = np.full((streams, num), -np.log(num))
    posterior, total = np.empty((streams, frames, num)), np.zeros(streams)
    for t in range(frames):
        if t > 0:
            mean = mean @ F.T + drift
            cov = F @ cov @ F.T + Q
        S = cov + R
        S_inv = np.linalg.inv(S)
        residual = z[:, t, None, :] - mean                                  # (B, K, D)
        _, log_det = np.linalg.slogdet(2 * np.pi * S)
        log_w = log_w - 0.5 * (np.einsum("bki,kij,bkj->bk", residual, S_inv, residual) + log_det)
        gain_matrix = cov @ S_inv
        mean = mean + np.einsum("kij,bkj->bki", gain_matrix, residual)
        cov = cov - gain_matrix @ S @ gain_matrix.transpose(0, 2, 1)
        top = log_w.max(-1, keepdims=True)
        norm = top + np.log(np.exp(log_w - top).sum(-1, keepdims=True))
        total += norm[:, 0]
        log_w = log_w - norm
        posterior[:, t] = np.exp(log_w)
    return posterior, total


def particle_bank(net):
    """The previous ``msp.exact`` bank: the Rao-Blackwellised program, one never-resampled particle per goal."""
    num = net.nodes["i"].space.card
    program = plan_slices(net, "rao_blackwell", dtype=torch.float64, allocation=stratified_allocation(net, num))
    return SMCEngine(program, num, ess_threshold=0.0, on_collapse="continue")


def _workload(num_targets: int, streams: int, frames: int, seed: int):
    targets = (demonstrators.layout(num_targets) if num_targets <= 12 else
               np.random.default_rng(seed).uniform(-0.3, 0.3, size=(num_targets, 2)) + np.array([0.0, 0.35]))
    targets = np.asarray(targets, dtype=np.float64)
    rng = np.random.default_rng(seed)
    clips = [demonstrators.human_reach(targets, int(rng.integers(num_targets)), frames=frames, seed=seed + b).z
             for b in range(streams)]
    z = torch.stack([c.double() for c in clips])
    return targets, z


def _time(function, repeats: int) -> list:
    out = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        out.append(time.perf_counter() - start)
    return out


def measure_workload(num_targets: int, streams: int, frames: int, repeats: int, seed: int, previous: bool) -> dict:
    targets, z = _workload(num_targets, streams, frames, seed)
    net = reaching.build(targets, **PARAMETERS)
    msp.exact(reaching.build(demonstrators.layout(2))).run({"z": z[0, :3, :]})   # imports, not planning
    start = time.perf_counter()
    bank = msp.exact(net)
    plan_ms = 1e3 * (time.perf_counter() - start)
    torch_bank = KalmanBank(net, backend="torch")
    observations = {"z": z if streams > 1 else z[0]}
    z_np = z.numpy()
    ours = bank.run(observations).marginal("i").numpy().reshape(streams, frames, num_targets)
    reference, evidence = numpy_bank(z_np, targets, **PARAMETERS)
    difference = float(np.abs(ours - reference).max())
    evidence_difference = float(np.abs(bank.run(observations).log_evidence.numpy() - evidence).max())
    # The ratio's two contenders alternate (each runs first half the time) with nothing else in
    # between: a 100 ms torch engine run just before would leave either one with cold caches.
    pair = {"exact": lambda: bank.run(observations), "numpy": lambda: numpy_bank(z_np, targets, **PARAMETERS)}
    times: dict = {name: [] for name in pair}
    for repeat in range(repeats):
        for name in (("exact", "numpy") if repeat % 2 == 0 else ("numpy", "exact")):
            times[name] += _time(pair[name], 1)
    others = {"torch": lambda: torch_bank.run(observations)}
    if previous:
        old = particle_bank(net)
        others["previous"] = lambda: old.run(observations)
    for name, function in others.items():
        times[name] = _time(function, max(3, repeats // 4))
    median = {name: 1e3 * float(np.median(values)) for name, values in times.items()}
    return {"targets": num_targets, "streams": streams, "frames": frames, "plan_ms": plan_ms,
            "difference": difference, "evidence_difference": evidence_difference,
            **{f"{name}_ms": value for name, value in median.items()},
            "ratio": median["exact"] / median["numpy"]}


def _alternating(fast, slow, observations: dict, repeats: int) -> dict:
    """Median ms of ``run(observations)`` for ``{"batched": fast, "program": slow}``, the two alternating."""
    times = {"batched": [], "program": []}
    for repeat in range(repeats):
        for name, engine in ((("batched", fast), ("program", slow)) if repeat % 2 == 0 else
                             (("program", slow), ("batched", fast))):
            times[name] += _time(lambda engine=engine: engine.run(observations), 1)
    return {name: 1e3 * float(np.median(values)) for name, values in times.items()}


def measure_imm(repeats: int, seed: int) -> dict:
    """The IMM filter on a Sticky 5-target model: batched numpy (IMMBank) against the torch program IMM."""
    from motorsim_ppl.compiler.exact import imm_approximate

    targets, z = _workload(5, 1, 38, seed)
    net = reaching.build(targets, stay=0.95, **PARAMETERS)
    fast, slow = imm_approximate(net), imm_approximate(net, batched=False)
    observations = {"z": z[0]}
    difference = float((fast.run(observations).marginal("i") - slow.run(observations).marginal("i")).abs().max())
    median = _alternating(fast, slow, observations, repeats)
    return {"imm_batched_ms": median["batched"], "imm_program_ms": median["program"], "imm_difference": difference}


def cued_regime_net(cue: bool = True, lagged: bool = False, variant: str = ""):
    """A static goal ``g`` (2) and a regime input ``k`` (3) that picks the dynamics, noise and offset of ``x`` frame by
    frame (``lagged``: ``x_t`` reads ``k[t-1]``), and an observed cue ``c ~ p(c | g, k)``: a discrete node reading
    the input. ``variant="both_lags"``: an observed ``w_t`` given ``x_t, k[t-1]`` beside ``x_t`` given ``k``;
    ``"prior"``: ``g_0`` given ``k_0``. ``msp.exact`` ran the first three on ``ProgramBank`` (one
    Rao-Blackwellised particle per goal) and refused the prior before the batched bank planned them."""
    from motorsim_ppl import cpd

    rng = np.random.default_rng(0)
    net = msp.DBN("cued-regimes")
    net.node("k", msp.Discrete(3), input=True)
    prior = cpd.Table([0.4, 0.6])
    if variant == "prior":
        prior = cpd.Table([[0.4, 0.6], [0.9, 0.1], [0.2, 0.8]], given=["k"])
    net.node("g", msp.Discrete(2), init=prior)
    A = 0.6 + 0.4 * rng.random((2, 3, 2, 2)) * np.array([[1.0, 0.2], [-0.2, 1.0]])
    scale = np.array([[0.2, 0.5, 1.0], [0.3, 0.1, 0.7]])[..., None] * np.ones(2)
    net.node("x", msp.Real(2), init=cpd.LinearGaussian([], bias=np.zeros(2), scale=1.0),
             cpd=cpd.LinearGaussian([A], bias=rng.normal(size=(2, 3, 2)), scale=scale,
                                    given=["x[t-1]", "g", "k[t-1]" if lagged else "k"]))
    net.node("z", msp.Real(2), cpd=cpd.Gaussian(0.4, given=["x"]), observed=True)
    if variant == "both_lags":
        net.node("w", msp.Real(1), cpd=cpd.LinearGaussian([np.ones((1, 2))], bias=np.array([[0.5], [-0.4], [1.1]]),
                                                           scale=[0.3, 0.6, 0.2], given=["x", "k[t-1]"]), observed=True)
    if cue:
        net.node("c", msp.Discrete(3), cpd=cpd.Table(rng.dirichlet(np.ones(3), size=(2, 3)), given=["g", "k"]),
                 observed=True)
    return net


def measure_discrete_reader(repeats: int, seed: int, streams: int = 100, frames: int = 200,
                            lagged: bool = False, variant: str = "") -> dict:
    """``msp.exact`` on ``cued_regime_net`` (the batched bank) against ``ProgramBank``, each stream its own input
    sequence; both exact, so they must agree."""
    from motorsim_ppl.compiler.program_bank import ProgramBank

    rng = np.random.default_rng(seed)
    observations = {"k": torch.tensor(rng.integers(0, 3, size=(streams, frames))),
                    "z": torch.tensor(rng.normal(size=(streams, frames, 2)) * 2.0),
                    "c": torch.tensor(rng.integers(0, 3, size=(streams, frames)))}
    if variant == "both_lags":
        observations["w"] = torch.tensor(rng.normal(size=(streams, frames, 1)))
    fast, slow = (make(cued_regime_net(lagged=lagged, variant=variant)) for make in (msp.exact, ProgramBank))
    assert isinstance(fast, KalmanBank)
    ours, theirs = fast.run(observations), slow.run(observations)
    difference = float((ours.log_evidence - theirs.log_evidence).abs().max())
    median = _alternating(fast, slow, observations, repeats)
    return {"reader_batched_ms": median["batched"], "reader_program_ms": median["program"],
            "reader_difference": difference, "reader_streams": streams, "reader_frames": frames, "lagged": lagged,
            "variant": variant}


def markdown_section(rows: list, machine: str, imm: dict | None = None, readers: tuple = ()) -> str:
    lines = [BEGIN, "## Exact Kalman bank at numpy speed (`benchmarks/exact_bank.py`, issue 13)", "",
             "`msp.exact(net).run(obs)` on the reaching model against a plain numpy Kalman bank written in the "
             "benchmark (batched over goals and streams), measured in the same run; median of alternating repeats, "
             "one torch and one BLAS thread. Ratio = `msp.exact` / numpy (target <= 1.0).", "",
             "| workload | `msp.exact` ms | numpy bank ms | **ratio** | torch backend ms | previous bank ms | "
             "planning ms | max posterior diff | log-evidence diff |", "|---|---|---|---|---|---|---|---|---|"]
    for row in rows:
        previous = f"{row['previous_ms']:.1f}" if "previous_ms" in row else "-"
        lines.append(f"| {row['targets']} goals x {row['streams']} stream(s), {row['frames']} frames | "
                     f"{row['exact_ms']:.3f} | {row['numpy_ms']:.3f} | **{row['ratio']:.2f}** | "
                     f"{row['torch_ms']:.2f} | {previous} | {row['plan_ms']:.1f} | {row['difference']:.1e} | "
                     f"{row['evidence_difference']:.1e} |")
    lines += ["", "The covariance half of the recursion does not depend on the data, so it runs once per class "
              "(goals sharing a gain, streams sharing a missing pattern: one filter here) and stops at its fixed "
              "point; the mean half is one batched product per frame. `previous bank` is the bank `msp.exact` "
              f"ran before (the Rao-Blackwellised particle program, one particle per goal). Machine: {machine}.",
              ""]
    if imm is not None:
        lines += [f"IMM filter (approximate; `msp.exact(net, approximate=True)`, 5 goals with `stay=0.95`, 38 "
                  f"frames): the batched numpy IMM on the bank's maps takes {imm['imm_batched_ms']:.1f} ms against "
                  f"{imm['imm_program_ms']:.1f} ms for the previous torch-program IMM "
                  f"(**{imm['imm_program_ms'] / imm['imm_batched_ms']:.1f}x** faster), same marginals to "
                  f"{imm['imm_difference']:.1e}.", ""]
    for reader in readers:
        read = {"both_lags": "`w_t` reading `k[t-1]` beside `x_t` reading `k`, and ",
                "prior": "`g_0` given `k_0`, "}.get(reader["variant"], "`x_t` reading `k[t-1]` and " if reader["lagged"]
                                                    else "")
        before = "which could not enumerate it before" if reader["variant"] == "prior" else "which ran it before"
        lines += [f"A discrete input read by an observed discrete node ({read}a cue `p(c | g, k)` beside the "
                  f"regime's maps; "
                  f"{reader['reader_streams']} streams with their own input sequences, {reader['reader_frames']} "
                  f"frames): the batched bank takes {reader['reader_batched_ms']:.1f} ms against "
                  f"{reader['reader_program_ms']:.1f} ms for `ProgramBank`, {before} "
                  f"(**{reader['reader_program_ms'] / reader['reader_batched_ms']:.1f}x**), log-evidence to "
                  f"{reader['reader_difference']:.1e}.", ""]
    lines += [END]
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--markdown", type=Path, default=None, help="update this file's section (BENCHMARKS.md)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    rows = [measure_workload(5, 1, 38, args.repeats, args.seed, previous=True),
            measure_workload(150, 150, 38, max(3, args.repeats // 6), args.seed, previous=True)]
    imm = measure_imm(max(5, args.repeats // 4), args.seed)
    readers = tuple(measure_discrete_reader(max(3, args.repeats // 6), args.seed, lagged=lagged, variant=variant)
                    for lagged, variant in ((False, ""), (True, ""), (False, "both_lags"), (False, "prior")))
    for row in [*rows, imm, *readers]:
        print({k: float(f"{v:.4g}") if isinstance(v, float) else v for k, v in row.items()})
    machine = f"{platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__}, numpy {np.__version__}"
    if any(row["difference"] > 1e-9 or row["evidence_difference"] > 1e-7 for row in rows) or any(
            reader["reader_difference"] > 1e-9 for reader in readers):
        print("msp.exact disagrees with the numpy bank")
        return 1
    if args.markdown:
        update_markdown(args.markdown, markdown_section(rows, machine, imm, readers), BEGIN, END)
        print(f"updated {args.markdown}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
