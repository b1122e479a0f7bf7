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
and any block under a hooked detector (one that reads no discrete node too, as a single configuration), is planned
``per_particle`` (``carry_per_particle``, ``block_layout``): an injected particle's Gaussian is ``N_x``, its own,
or what a hook returns, as on the per-node engine (``fused_novelty.place_gaussians``, ``fused_hooks.write_back``).
A detector running its own code (hooks, unplanned forms, not a ``NoveltyDetector``) does so on the CPU only: a
``ModelError`` on another device says why (``refuse_device``).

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


def carry_per_particle(kernels) -> None:
    """Plan the Rao-Blackwellised blocks ``per_particle`` (``fused_block``: the covariance ``(B, P, E, E)``, carried
    and resampled with the particles), so that an injected particle's Gaussian can be ``N_x`` itself, or whatever
    a hook returns. A block shared by the configurations gets its matrices stacked per configuration
    (``GaussianBlock.A`` ``(C, n, E)``); one that reads no discrete node is one configuration (``C = 1``, every
    particle's configuration 0: ``block_plan.zero_configuration``). A Rao-Blackwellised program has both slices'
    blocks: a model with no real node to integrate is planned with the bootstrap's kernels
    (``fused_plan.plan_program``), its detector and its gradient's replay too."""
    for block in stacked_per_configuration(kernels):
        block.per_particle = True


def stacked_per_configuration(kernels) -> tuple:
    """Both slices' blocks ``(first, step)``, a shared block's ``A``, ``Q`` and noise factor repeated for each
    configuration (``block_plan.per_configuration``; a varying block as it is), written back into ``kernels``:
    what a covariance per particle (``carry_per_particle``) and the optimal proposal's posteriors by configuration
    under hooks (``fused_hooks.write_back_optimal``) index by each particle's configuration."""
    for part in (kernels.first, kernels.step):
        if part.block is not None and not part.block.varies:
            part.block = per_configuration(part.block)
    return kernels.first.block, kernels.step.block


def overridden_hooks(detector) -> list:
    """The per-node engine hooks (``apply``, ``belief``) ``detector``'s class overrides (``apply`` for an object that
    is not a ``NoveltyDetector``: its ``apply`` is all the engine knows of it)."""
    if not isinstance(detector, NoveltyDetector):
        return ["apply"]
    return [hook for hook in ("apply", "belief") if getattr(type(detector), hook) is not getattr(NoveltyDetector, hook)]


def block_layout(kernels, hooks: bool) -> str:
    """How the blocks run under the detector (``hooks``: its own ``apply`` on the buffers viewed as particles):

    - ``"shared"``: as planned without it (one covariance per stream, or per stream and configuration of static
      parents): no block, or a shared block under the planned detector (the fast ``KLNovelty`` path);
    - ``"per_particle"``: Rao-Blackwellised, a covariance per particle (``carry_per_particle``), where the block
      varies across configurations or a hook reads and returns each particle's Gaussian;
    - ``"by_configuration"``: the optimal proposal with a varying block or under hooks, each particle's
      configuration's posterior, and a particle whose Gaussian changed drawn at once
      (``fused_novelty.draw_injected``, ``fused_hooks.write_back_optimal``; under hooks the blocks stacked).
    """
    blocks = [part.block for part in (kernels.first, kernels.step) if part.block is not None]
    if not blocks or not (hooks or any(block.varies for block in blocks)):
        return "shared"
    if kernels.method == "optimal":
        if hooks:
            stacked_per_configuration(kernels)
        return "by_configuration"
    carry_per_particle(kernels)   # Rao-Blackwellised: both slices have a block (``carry_per_particle``)
    return "per_particle"


def plan_novelty(net: DBN, detector, program, kernels, device: str = "cpu") -> NoveltyPlan:
    """The ``NoveltyPlan`` of ``detector`` on the ``FusedProgram`` ``kernels`` (``program``: the per-node
    ``SlicePrograms``, read for the binding). Bad node names raise
    ``ModelError`` as on the per-node engine, and so does a detector that runs its own code on a device other
    than the CPU (``refuse_device``).

    What the planned detector cannot write as matrices and flat CDFs -- an observation of the state that reads
    another parent, a lagged one or has no ``linear_form`` (``Fn``), an action whose redraw CPD is not
    ``Table``/``Sticky`` (``unplanned_form``) -- runs the detector's own ``apply`` on the buffers viewed as
    particles, as a detector with its own hooks does (``inference/fused_hooks.py``): the per-node engine's code on
    the planned state."""
    if not isinstance(detector, NoveltyDetector):
        return duck_plan(net, detector, program, kernels, device)
    binding = detector.binding(program)
    threshold = detector.threshold_for(program)
    offsets, size, rows = state_layout(binding, kernels)
    hooks = [f"overrides {name}()" for name in overridden_hooks(detector)]
    unplanned = unplanned_form(binding, kernels)
    refuse_device(detector, hooks + ([unplanned] if unplanned else []), device)
    if unplanned is None:
        with torch.device(device):
            observation = observation_model(net, binding, offsets, size)
            redraws = action_redraws(net, binding, kernels)
        if redraws is None:
            unplanned = "redraws an action with no flat-CDF kernel"
            refuse_device(detector, [unplanned], device)
    if unplanned is not None:   # the hooks path runs the per-node code: it reads only the names and dimensions
        observation, redraws = unplanned_observations(net, binding, size), []
    hooked = bool(hooks) or unplanned is not None
    layout = block_layout(kernels, hooked)
    matrix, offset, noise, observed = observation
    fast = type(detector).score is KLNovelty.score and not hooked and layout == "shared"
    plan = NoveltyPlan(detector, threshold, torch.tensor(rows, dtype=torch.long, device=device), matrix, offset,
                       noise, observed, redraws, fast=fast, rao_blackwell=kernels.method == "rao_blackwell",
                       optimal=kernels.method == "optimal", per_particle=layout == "per_particle")
    if layout == "by_configuration":
        plan.blocks = (kernels.first.block, kernels.step.block)
    if hooked:   # (inference/fused_hooks.py) the detector's own apply/belief, on the buffers viewed as particles
        plan.hooks, plan.program, plan.kernels = True, program, kernels
    return plan


def differentiated(plan: NoveltyPlan, kernels) -> NoveltyPlan:
    """``plan`` for a run whose Params require gradients (``kernels.gradient``), as the replay
    (``inference/fused_gradient.py``) writes its injections again. (A detector running its own code is called
    again by the replay, ``fused_hooks_replay.py``.)

    Rao-Blackwellised, the blocks are planned ``per_particle`` (``carry_per_particle``) so that an injected
    particle's Gaussian is ``N_x`` itself, the per-node engine's estimator (``novelty._place_states``), smooth in the
    Params. The shared layout would draw its Kalman mean from the between-particle part of ``N_x``
    (``fused_novelty.draw_states``): a draw whose factor jumps where that spread is singular (fewer distinct goals
    than state dimensions, as after resampling), so the run is not differentiable there. The optimal proposal keeps
    its layout: shared, its posterior means spread with the sampled previous slice and its injected means are drawn
    as the run drew them (``fused_novelty_replay.replay_block``); by configuration (a varying block), an injected
    particle drawn at once into a zero-covariance configuration (``replay_configurations``)."""
    if plan.rao_blackwell and not plan.per_particle:
        carry_per_particle(kernels)
        plan.per_particle, plan.fast = True, False
    return plan


def state_layout(binding, kernels) -> tuple[dict, int, list]:
    """``({state: (start, stop)} in the detector's state vector, its size, the buffer rows of its coordinates)``."""
    offsets, start = {}, 0
    for name in binding.states:
        a, b = kernels.real_slots[name]
        offsets[name], start = (start, start + b - a), start + b - a
    return offsets, start, [row for name in binding.states for row in range(*kernels.real_slots[name])]


def unplanned_form(binding, kernels) -> str | None:
    """What of the detector has no planned form (its own ``apply`` then runs on the buffers viewed as particles), in
    words: an observation of the states that reads another parent or a lagged one or has no ``linear_form``, an
    action whose redraw CPD is not ``Table``/``Sticky``; ``None`` where both are planned."""
    for name, cpd in binding.observations:
        if not hasattr(cpd, "linear_form"):
            return f"observes the states through {name!r}, a {type(cpd).__name__} CPD without a linear form"
        for ref in cpd.parents:
            if ref.lag or ref.name not in binding.states:
                return f"observes the states through {name!r}, which also reads {ref!s} (not a state node at [t])"
    for name in binding.actions:
        cpd = binding.action_cpds[name]
        if name not in kernels.constants and cpd is not None and not isinstance(cpd, (cpds.Table, cpds.Sticky)):
            return f"redraws {name!r} from its {type(cpd).__name__} CPD (not Table/Sticky)"
    return None


def refuse_device(detector, reasons: list, device: str) -> None:
    """``ModelError`` where the detector runs its own code (``reasons``: why, in words) and ``device`` is not the
    CPU: its ``apply`` / ``belief`` are the per-node engine's code, run on the buffers viewed as the per-node
    engine's particles with the per-node program's CPDs, which the planned engine does on the CPU only."""
    if not reasons or device == "cpu":
        return
    raise ModelError(
        f"device={device!r}: novelty={type(detector).__name__} {' and '.join(reasons)}, so its own apply() runs "
        f"(the per-node engine's code, on the buffers viewed as particles, with the per-node program's CPDs), "
        f"which the planned engine does on the CPU only; compile with device='cpu'")


def duck_plan(net: DBN, detector, program, kernels, device: str = "cpu") -> NoveltyPlan:
    """The ``NoveltyPlan`` of a ``novelty=`` that is not a ``NoveltyDetector`` (any object with the per-node engine's
    ``binding(program)`` and ``apply(program, particles, log_weights, frame, generator, state, log_increment=)``):
    its ``apply`` on the buffers viewed as particles every frame, handed every observed and input node of the
    frame, what it returns always written back, and its whole ``info`` carried as the next frame's
    ``state.info`` (``fused_hooks.duck_step``); the blocks laid out as under a hooked detector (``block_layout``).
    ``ModelError`` on a device other than the CPU (``refuse_device``)."""
    refuse_device(detector, ["is not a NoveltyDetector (its apply() is all the engine knows of it)"], device)
    layout = block_layout(kernels, hooks=True)
    observed = [(name, getattr(net.nodes[name].space, "dim", 1)) for name in kernels.observed_real]
    empty = torch.zeros(0, dtype=torch.long)
    zeros = torch.zeros(0, 0, dtype=torch.float64)
    optimal = layout == "by_configuration"
    plan = NoveltyPlan(detector, math.nan, empty, zeros, torch.zeros(0, dtype=torch.float64), zeros, observed, [],
                       rao_blackwell=kernels.method == "rao_blackwell", optimal=optimal,
                       per_particle=layout == "per_particle", duck=True)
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
    """``(H, b, R, [(name, dim)])`` of the observed nodes that measure the states (each a ``linear_form`` of the
    state nodes at ``[t]``: ``unplanned_form`` says where not)."""
    blocks, observed = [], []
    for name, cpd in binding.observations:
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
    """``[(slot, name, fn)]``: each action's slice-0 redraw on the planned layout (a ``Table``/``Sticky``: the others
    are ``unplanned_form``), or ``None`` when one has no flat-CDF kernel."""
    spaces = {n: node.space for n, node in net.nodes.items()}
    redraws = []
    for name in binding.actions:
        if name in kernels.constants:
            continue
        cpd = binding.action_cpds[name]
        if cpd is None:
            fn = uniform_redraw(name, binding.cards[name])
        else:
            try:
                fn = discrete_kernels(name, cpd, spaces, kernels.constants)[0]
            except ModelError:
                return None
        redraws.append((kernels.discrete_slots[name], name, fn))
    return redraws
