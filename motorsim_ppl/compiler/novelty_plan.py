"""Plan a novelty detector for the planned-kernel engine (``inference/fused_novelty.py``).

The detector's ``Binding`` (``inference/belief.bind``: which actions are redrawn, which real
nodes are the state, which observed nodes measure it) is read off the per-node program, so
names and errors are the same on both engines; this module turns it into buffer rows, the
observation model's matrices ``z = H x + b + N(0, R)`` and one flat-CDF redraw kernel per
action (``fused_plan.discrete_kernels`` on its slice-0 CPD). What it cannot write that way (an observation
with a parent outside the state nodes or a lagged one, a non-linear observation model, a redraw CPD other than
``Table``/``Sticky``) runs the detector's own ``apply`` on the buffers viewed as particles, as a detector that
overrides the engine hooks ``apply`` or ``belief`` does (``inference/fused_hooks.py``; with the optimal proposal
the blocks stacked per configuration, ``fused_hooks.write_back_optimal``). Rao-Blackwellised, a
Gaussian block whose covariance differs across discrete configurations (``GaussianBlock.varies``),
and any block under a hooked detector, is planned ``per_particle`` (``carries_per_particle``): an injected
particle's Gaussian is ``N_x``, its own, or what a hook returns, as on the per-node engine
(``fused_novelty.place_gaussians``, ``fused_hooks.write_back``).

Shapes: ``H`` ``(O, D)``, ``b`` ``(O,)``, ``R`` ``(O, O)`` float64.
"""
from __future__ import annotations

import math

import torch

from ..errors import ModelError
from ..graph import cpd as cpds
from ..graph.dbn import DBN
from ..inference.fused_novelty import NoveltyPlan, uniform_redraw
from ..inference.novelty import KLNovelty, NoveltyDetector
from .block_plan import per_configuration
from .fused_plan import discrete_kernels

METHODS = ("bootstrap", "optimal", "rao_blackwell")   # the planned engine's methods that take a detector


def novelty_refusal(detector, method: str) -> str | None:
    """Why ``detector`` cannot run on the planned kernels with ``method`` (``None`` when it can)."""
    if method not in METHODS:
        return f"novelty with method {method!r}"
    return None


def carries_per_particle(kernels) -> bool:
    """Plan the Rao-Blackwellised blocks ``per_particle`` (``fused_block``: the covariance ``(B, P, E, E)``, carried
    and resampled with the particles), so that an injected particle's Gaussian can be ``N_x`` itself, or whatever
    a hook returns; ``False`` where the later slice has no block. A block shared by the configurations gets its
    matrices stacked per configuration (``GaussianBlock.A`` ``(C, n, E)``); one that reads no discrete node is
    one configuration (``C = 1``, every particle's configuration 0: ``block_plan.zero_configuration``)."""
    step = kernels.step.block
    if step is None:
        return False
    for part in (kernels.first, kernels.step):
        if part.block is not None:
            part.block = per_configuration(part.block) if not part.block.varies else part.block
            part.block.per_particle = True
    return True


def overridden_hooks(detector) -> list:
    """The per-node engine hooks (``apply``, ``belief``) ``detector``'s class overrides (``apply`` for an object that
    is not a ``NoveltyDetector``: its ``apply`` is all the engine knows of it)."""
    if not isinstance(detector, NoveltyDetector):
        return ["apply"]
    return [hook for hook in ("apply", "belief") if getattr(type(detector), hook) is not getattr(NoveltyDetector, hook)]


def plan_novelty(net: DBN, detector, program, kernels, device: str = "cpu") -> NoveltyPlan | None:
    """The ``NoveltyPlan`` of ``detector`` on the ``FusedProgram`` ``kernels`` (``program``: the per-node
    ``SlicePrograms``, read for the binding), or ``None`` when it cannot run on them. Bad node names raise
    ``ModelError`` as on the per-node engine.

    What the planned detector cannot write as matrices and flat CDFs -- an observation of the state that reads
    another parent, a lagged one or has no ``linear_form`` (``Fn``), an action whose redraw CPD is not
    ``Table``/``Sticky`` -- runs the detector's own ``apply`` on the buffers viewed as particles, as a detector
    with its own hooks does (``inference/fused_hooks.py``): the per-node engine's code on the planned state."""
    if not isinstance(detector, NoveltyDetector):
        return duck_plan(net, detector, program, kernels, device)
    binding = detector.binding(program)
    threshold = detector.threshold_for(program)
    hooks = bool(overridden_hooks(detector))
    blocks = [part.block for part in (kernels.first, kernels.step) if part.block is not None]
    offsets, start = {}, 0
    for name in binding.states:
        a, b = kernels.real_slots[name]
        offsets[name], start = (start, start + b - a), start + b - a
    rows = [row for name in binding.states for row in range(*kernels.real_slots[name])]
    with torch.device(device):
        observation = observation_model(net, binding, offsets, start)
        redraws = action_redraws(net, binding, kernels)
    unplanned = observation is None or redraws is None   # (then the hooks path runs the per-node code)
    hooks = hooks or unplanned
    varies = any(block.varies for block in blocks)
    optimal_varying = varies and kernels.method == "optimal" and not hooks   # (``fused_novelty.draw_injected``)
    # The optimal proposal under hooks: the blocks stacked per configuration, so that a particle whose Gaussian a
    # hook changed can be drawn at once and put in a zero configuration (``fused_hooks.write_back_optimal``).
    optimal_hooks = hooks and kernels.method == "optimal" and bool(blocks)
    per_particle = (varies or (hooks and bool(blocks))) and not optimal_varying and not optimal_hooks
    if per_particle and (kernels.method != "rao_blackwell" or not carries_per_particle(kernels)):
        return None
    if hooks and device != "cpu":   # the hooks run the per-node CPDs, on the CPU
        return None
    if optimal_hooks:
        for part in (kernels.first, kernels.step):
            if part.block is not None and not part.block.varies:
                part.block = per_configuration(part.block)
    if unplanned:
        observation = unplanned_observations(net, binding, start)
    matrix, offset, noise, observed = observation
    fast = type(detector).score is KLNovelty.score and not hooks and not per_particle and not optimal_varying
    plan = NoveltyPlan(detector, threshold, torch.tensor(rows, dtype=torch.long, device=device), matrix, offset,
                       noise, observed, redraws or [], fast=fast, rao_blackwell=kernels.method == "rao_blackwell",
                       optimal=kernels.method == "optimal", per_particle=per_particle)
    if optimal_varying or optimal_hooks:
        plan.blocks = (kernels.first.block, kernels.step.block)
    if hooks:   # (inference/fused_hooks.py) the detector's own apply/belief, on the buffers viewed as particles
        plan.hooks, plan.program, plan.kernels = True, program, kernels
    return plan


def duck_plan(net: DBN, detector, program, kernels, device: str = "cpu") -> NoveltyPlan | None:
    """The ``NoveltyPlan`` of a ``novelty=`` that is not a ``NoveltyDetector`` (any object with the per-node engine's
    ``binding(program)`` and ``apply(program, particles, log_weights, frame, generator, state, log_increment=)``):
    its ``apply`` on the buffers viewed as particles every frame, handed every observed and input node of the
    frame, what it returns always written back, and its whole ``info`` carried as the next frame's
    ``state.info`` (``fused_hooks.hooked_step``); the optimal proposal's blocks stacked per configuration, as for
    a hooked detector (``fused_hooks.write_back_optimal``). ``None`` where the hooks cannot run (a device,
    Rao-Blackwellised blocks that cannot be planned per particle)."""
    if device != "cpu":
        return None
    blocks = any(part.block is not None for part in (kernels.first, kernels.step))
    optimal = kernels.method == "optimal" and blocks
    if optimal:
        for part in (kernels.first, kernels.step):
            if part.block is not None and not part.block.varies:
                part.block = per_configuration(part.block)
    elif blocks and not carries_per_particle(kernels):
        return None
    observed = [(name, getattr(net.nodes[name].space, "dim", 1)) for name in kernels.observed_real]
    empty = torch.zeros(0, dtype=torch.long)
    zeros = torch.zeros(0, 0, dtype=torch.float64)
    plan = NoveltyPlan(detector, math.nan, empty, zeros, torch.zeros(0, dtype=torch.float64), zeros, observed, [],
                       rao_blackwell=kernels.method == "rao_blackwell", optimal=optimal,
                       per_particle=blocks and not optimal, duck=True)
    plan.hooks, plan.program, plan.kernels = True, program, kernels
    if optimal:
        plan.blocks = (kernels.first.block, kernels.step.block)
    return plan


def unplanned_observations(net: DBN, binding, size: int):
    """``(H, b, R, [(name, dim)])`` placeholders (zeros) for an observation model without a planned form: the hooks
    path reads only the names and dimensions (``fused_hooks.frame_of``)."""
    observed = [(name, net.nodes[name].space.dim) for name, _ in binding.observations]
    dim = sum(d for _, d in observed)
    zeros = torch.zeros(dim, size, dtype=torch.float64), torch.zeros(dim, dtype=torch.float64)
    return zeros[0], zeros[1], torch.zeros(dim, dim, dtype=torch.float64), observed


def observation_model(net: DBN, binding, offsets: dict, size: int):
    """``(H, b, R, [(name, dim)])`` of the observed nodes that measure the states, or ``None`` when one of them
    reads a parent other than the state nodes or has no linear form (``Fn``)."""
    blocks, observed = [], []
    for name, cpd in binding.observations:
        if not hasattr(cpd, "linear_form") or any(ref.name not in offsets or ref.lag for ref in cpd.parents):
            return None
        dim = net.nodes[name].space.dim
        parents = [torch.zeros(offsets[ref.name][1] - offsets[ref.name][0], dtype=torch.float64)
                   for ref in cpd.parents]
        form = cpd.cast(torch.float64).linear_form(parents)
        matrix = torch.zeros(dim, size, dtype=torch.float64)
        for index, weight in form.weights.items():
            a, b = offsets[cpd.parents[index].name]
            matrix[:, a:b] += weight.double().expand(dim, b - a)
        # The per-node belief reads the noise as independent with these scales (belief._linear_observation).
        blocks.append((matrix, form.bias.double().expand(dim), form.scale.double().expand(dim) ** 2))
        observed.append((name, dim))
    matrix = torch.cat([m for m, _, _ in blocks], 0)
    offset = torch.cat([b for _, b, _ in blocks], 0)
    noise = torch.diag(torch.cat([r for _, _, r in blocks], 0))
    return matrix, offset, noise, observed


def action_redraws(net: DBN, binding, kernels):
    """``[(slot, name, fn)]``: each action's slice-0 redraw on the planned layout, or ``None`` when one has no
    flat-CDF kernel."""
    spaces = {n: node.space for n, node in net.nodes.items()}
    redraws = []
    for name in binding.actions:
        if name in kernels.constants:
            continue
        cpd = binding.action_cpds[name]
        if cpd is None:
            fn = uniform_redraw(name, binding.cards[name])
        elif isinstance(cpd, (cpds.Table, cpds.Sticky)):
            try:
                fn = discrete_kernels(name, cpd, spaces, kernels.constants)[0]
            except ModelError:
                return None
        else:
            return None
        redraws.append((kernels.discrete_slots[name], name, fn))
    return redraws
