"""The markdown section of ``benchmarks/run.py`` in ``BENCHMARKS.md``: ratios first, absolute times with the machine."""
from __future__ import annotations

from pathlib import Path

BEGIN, END = "<!-- benchmarks/run.py: begin -->", "<!-- benchmarks/run.py: end -->"


def _ms(seconds: float) -> str:
    return f"{1e3 * seconds:.1f} ms"


def _md_single(a: dict, threads_stage: dict) -> list:
    lines = ["### (a) One stream, 5 targets, 500 particles, 38 frames (median of interleaved repeats)", "",
             "| contender | wall per run | wall per frame | CPU per run |", "|---|---|---|---|"]
    for name, seconds in a["seconds"].items():
        lines.append(f"| {name} | {_ms(seconds)} | {1e3 * a['ms_per_frame'][name]:.0f} us | "
                     f"{_ms(a['cpu_seconds'][name])} |")
    lines += ["", f"**ours vs Pyro SMCFilter on `msp.to_pyro`: {a['speedup_vs_pyro']:.1f}x faster in wall time, "
              f"{a['cpu_speedup_vs_pyro']:.1f}x in CPU time** (target >= 15x, aim 30x). Against SMCFilter on the "
              f"same model hand-written in Pyro: {a['speedup_vs_pyro_native']:.1f}x wall, "
              f"{a['cpu_speedup_vs_pyro_native']:.1f}x CPU. Ours / naive torch loop: {a['ours_over_naive']:.2f} "
              f"wall, {a['cpu_ours_over_naive']:.2f} CPU. Ours / RNG bound: {a['ours_over_rng_bound']:.0f}x.", "",
              f"**fused backend (`backend=\"fused\"`) vs Pyro SMCFilter on `msp.to_pyro`: "
              f"{a['fused_speedup_vs_pyro']:.1f}x wall, {a['cpu_fused_speedup_vs_pyro']:.1f}x CPU**; fused / naive "
              f"torch loop: {a['fused_over_naive']:.2f} wall.", "",
              "Threads, same run: " + ", ".join(
                  f"{k}: {_ms(v)} wall, {_ms(threads_stage['cpu_seconds'][k])} CPU"
                  for k, v in threads_stage["seconds"].items()), ""]
    return lines


def _md_acceptance(a: dict) -> list:
    lines = ["### Issue 13: every method vs Pyro's SMCFilter, one stream, 5 targets, 500 particles, 38 frames", "",
             "| contender | what runs (`smc.method`, engine) | wall per run | speed-up vs Pyro (wall) | "
             "speed-up (CPU) | compile-stage planning |", "|---|---|---|---|---|---|"]
    for name, seconds in a["seconds"].items():
        if name == "pyro":
            lines.append(f"| Pyro SMCFilter on `msp.to_pyro` | | {_ms(seconds)} | 1.0x | 1.0x | |")
            continue
        lines.append(f"| {name} | {a['method'][name]}, {a['engine'][name]} | {_ms(seconds)} | "
                     f"**{a['speedup_vs_pyro'][name]:.1f}x** | {a['cpu_speedup_vs_pyro'][name]:.1f}x | "
                     f"{a['planning_ms'][name]:.1f} ms |")
    cold = a["cold_start"]
    lines += ["", "Targets: default >= 15x, bootstrap >= 20x, optimal >= 10x, Rao-Blackwellised (with and without "
              "novelty) >= 10x. `default` is `msp.compile(net)`: on this model (5 static goals, 500 particles) the "
              f"exact bank. Cold start in a fresh process: compile {_ms(cold['compile_s'])} + first run "
              f"{_ms(cold['first_run_s'])} = **{_ms(cold['compile_and_first_run_s'])}** ({cold['method']}; "
              "target <= 1 s).", ""]
    jit = a.get("jit_compile")
    if jit:
        lines += [f"`bootstrap_numba` is `proposal=\"bootstrap\", kernels=\"numba\"` (opt-in, `inference/jit/`). Its "
                  f"one-time cost, each in a fresh process (compile + first run): the first compile ever (empty numba "
                  f"cache) {_ms(jit['first_ever']['compile_and_first_run_s'])}, a warm start from the cache "
                  f"{_ms(jit['cached']['compile_and_first_run_s'])}; importing numba alone costs ~1 s, so the default "
                  f"`kernels=\"torch\"` never imports it.", ""]
    jit = a.get("jit_compile_rao_blackwell")
    if jit:
        lines += [f"`rao_blackwell_numba` is `rao_blackwellize=True, kernels=\"numba\"`; the same one-time cost: the "
                  f"first compile ever {_ms(jit['first_ever']['compile_and_first_run_s'])}, a warm start from the "
                  f"cache {_ms(jit['cached']['compile_and_first_run_s'])} (neither counted in the ratios above).", ""]
    return lines


def _md_batched(b: dict) -> list:
    lines = [f"### (b) {b['streams']} streams x {b['particles']} particles, one batched run", "",
             "| contender | wall per run | particle-steps/s (wall) | fraction of RNG bound (wall) | CPU per run | "
             "fraction of RNG bound (CPU) |", "|---|---|---|---|---|---|"]
    steps = b["streams"] * b["particles"] * b.get("frames", 38)
    for name, seconds in b["seconds"].items():
        rate, cpu = b["particle_steps_per_s"][name], b["cpu_seconds"][name]
        lines.append(f"| {name} | {_ms(seconds)} | {rate:.3g} | {rate / b['rng_bound_particle_steps_per_s']:.2f} | "
                     f"{_ms(cpu)} | {steps / cpu / b['cpu_rng_bound_particle_steps_per_s']:.2f} |")
    lines += ["", f"RNG bound (the fastest of a large buffer, the run's normals at its call sizes and in L2-sized "
              f"chunks): {b['rng_bound_particle_steps_per_s']:.3g} particle-steps/s wall, "
              f"{b['cpu_rng_bound_particle_steps_per_s']:.3g} per CPU second. **ours: "
              f"{b['ours_fraction_of_rng_bound']:.2f} of the bound (wall), {b['cpu_ours_fraction_of_rng_bound']:.2f} "
              f"(CPU)** (target >= 0.30, aim 0.5). **fused backend: {b['fused_fraction_of_rng_bound']:.2f} "
              f"(wall), {b['cpu_fused_fraction_of_rng_bound']:.2f} (CPU)**. **bootstrap on numba kernels "
              f"(`kernels=\"numba\"`): {b.get('fused_numba_fraction_of_rng_bound', float('nan')):.2f} (wall), "
              f"{b.get('cpu_fused_numba_fraction_of_rng_bound', float('nan')):.2f} (CPU)**. "
              f"**Rao-Blackwellised (planned kernels): "
              f"{b.get('rao_blackwell_fraction_of_rng_bound', float('nan')):.2f} (wall), "
              f"{b.get('cpu_rao_blackwell_fraction_of_rng_bound', float('nan')):.2f} (CPU)**. **Rao-Blackwellised on "
              f"numba kernels (`kernels=\"numba\"`): "
              f"{b.get('rao_blackwell_numba_fraction_of_rng_bound', float('nan')):.2f} (wall), "
              f"{b.get('cpu_rao_blackwell_numba_fraction_of_rng_bound', float('nan')):.2f} (CPU)**. Issue 13's "
              f"targets: "
              f"bootstrap >= 0.40, Rao-Blackwellised >= 0.30. (`ours` is the per-node engine, `fused` the "
              f"bootstrap on planned kernels, what `proposal=\"bootstrap\"` runs.)", ""]
    return lines


def _md_repertoire(c: dict) -> list:
    lines = ["### (c) Repertoire size, one stream, 500 particles", "",
             "| targets | wall per run | ratio to 5 | CPU per run | CPU ratio to 5 |", "|---|---|---|---|---|"]
    lines += [f"| {k[2:]} | {_ms(v)} | {c['ratio_to_smallest'][k]:.2f} | {_ms(c['cpu_seconds'][k])} | "
              f"{c['cpu_ratio_to_smallest'][k]:.2f} |" for k, v in c["seconds"].items()]
    return lines + ["", "Target: 1,000 targets at most 1.5x the time of 5 (aim 1.2x).", ""]


def _md_scaling(rows: dict, methods_stage: dict) -> list:
    lines = ["### (d) Scaling (each row a fresh process; best of its repeats; peak RSS includes torch itself)", "",
             "| streams | particles | wall per run | CPU per run | particle-steps/s (wall) | peak RSS | "
             "RSS increase in run |", "|---|---|---|---|---|---|---|"]
    for row in rows["particles"] + rows["streams"]:
        lines.append(f"| {row['streams']} | {row['particles']} | {_ms(row['seconds'])} | {_ms(row['cpu_seconds'])} | "
                     f"{row['particle_steps_per_s']:.3g} | {row['peak_rss_mib']:.0f} MiB | "
                     f"{row['run_rss_increase_mib']:.0f} MiB |")
    lines += ["", "Methods (one stream, 500 particles): " + ", ".join(
        f"{k}: {_ms(v)} wall, {_ms(methods_stage['cpu_seconds'][k])} CPU "
        f"({methods_stage['ratio_to_bootstrap'][k]:.1f}x bootstrap)" for k, v in methods_stage["seconds"].items()), ""]
    if "cpu_speedup_vs_pyro" in methods_stage:
        lines += ["User proposals vs Pyro's SMCFilter, same run (CPU time; wall in brackets): " + ", ".join(
            f"{k}: {methods_stage['cpu_speedup_vs_pyro'][k]:.1f}x ({methods_stage['speedup_vs_pyro'][k]:.1f}x)"
            for k in methods_stage["seconds"] if k.startswith(("proposal", "pyro_guide", "bootstrap"))), ""]
    return lines


def _md_breakdown(stage: dict) -> list:
    one, many = stage["single"], stage["batched"]
    lines = ["### Where a bootstrap run's wall time goes (500 particles)", "",
             "| part | 1 stream: us/frame | share | 1,000 streams: ms/frame | share |", "|---|---|---|---|---|"]
    for part in one["us_per_frame"]:
        lines.append(f"| {part} | {one['us_per_frame'][part]:.0f} | {one['share'][part]:.0%} | "
                     f"{many['us_per_frame'].get(part, 0) / 1e3:.1f} | {many['share'].get(part, 0):.0%} |")
    return lines + [""]


def markdown_section(results: dict) -> str:
    """The benchmark section of ``BENCHMARKS.md``: ratios first, absolute times with the machine."""
    m = results["machine"]
    lines = [BEGIN, "## Speed and scale (`benchmarks/run.py`, issue 7)", "",
             f"Commit {m['commit']}. Machine: {m['cpu']}, {m['cores']} cores, torch {m['torch']}, "
             f"{m['threads']} torch thread(s), "
             f"Python {m['python']}; load average {m['load_average_1min']:.1f} at start, "
             f"{m['load_average_1min_end']:.1f} at end. The machine is shared: compare ratios, not times; CPU "
             f"time (this process's) is the fairer figure when the load exceeds the cores.", ""]
    if "acceptance" in results:
        lines += _md_acceptance(results["acceptance"])
    # `run.py --only ... --markdown FILE` writes the stages it ran; the full run writes them all.
    if "single_stream" in results and "threads" in results:
        lines += _md_single(results["single_stream"], results["threads"])
    if "batched" in results:
        lines += _md_batched(results["batched"])
    if "repertoire" in results:
        lines += _md_repertoire(results["repertoire"])
    if "scaling" in results and "methods" in results:
        lines += _md_scaling(results["scaling"], results["methods"])
    if "breakdown" in results:
        lines += _md_breakdown(results["breakdown"])
    return "\n".join(lines + [END]) + "\n"


def update_markdown(path: Path, section: str, begin: str = BEGIN, end: str = END) -> None:
    """Replace this script's section of ``path`` (between the markers), leaving other sections alone."""
    text = path.read_text() if path.exists() else "# Benchmarks\n\n"
    if begin in text and end in text:
        head, rest = text.split(begin, 1)
        text = head + section.rstrip("\n") + rest.split(end, 1)[1]
    else:
        text = text.rstrip("\n") + "\n\n" + section
    path.write_text(text)
