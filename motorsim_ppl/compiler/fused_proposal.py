"""Plan a user proposal or Pyro guide on the bootstrap kernels (``inference/fused_proposal.py`` runs it).

``msp.compile(net, proposal=fn)`` builds the bootstrap program with every latent carried through
resampling (``fused_plan.plan_program(propose=True)``: the proposal may read any of them at ``[t-1]``)
and attaches a ``ProposalPlan``: per slice, the latents the proposal may write and each one's density
``log p(x | parents)``, planned as the kernels plan an observation of it, so the weight's ``p`` is
the planned model's own:

* Table / Sticky: the flat log-table of ``fused_plan.discrete_kernels``;
* Gaussian, LinearGaussian, Attractor, Kinematic: ``fused_plan.real_kernels``' diagonal (or, with
  ``cov=``/``scale_tril=``, full) Gaussian density with its constant;
* Persist, a zero-noise (deterministic) node, ``Fn`` and other families: the CPD's ``log_prob`` on the
  batched parents (``fused_callable.callable_kernels``), as the per-node engine computes it.

Shapes: as ``fused_plan``: real values ``(D, B, P)``, discrete ``(B, P)``.
"""
from __future__ import annotations

import torch

from ..errors import ModelError
from ..graph import cpd as cpds
from ..graph.dbn import DBN
from ..graph.spaces import Discrete
from ..inference.fused import FusedProgram
from ..inference.fused_proposal import ProposalPlan, ProposalSlice
from ..inference.proposals import ProposalTarget
from .fused_callable import callable_kernels
from .fused_plan import SUPPORTED, discrete_kernels, real_kernels
from .fused_replay import detached


def attach_proposal(net: DBN, program: FusedProgram, proposal, allocated=()) -> FusedProgram:
    """``program`` (planned with ``propose=True``) with ``proposal`` as its ``ProposalPlan``.

    ``allocated``: the nodes the stratified allocation spreads over their values at frame 0.
    """
    structure = net.validate()
    fixed = frozenset(allocated) - set(program.constants)
    slices = []
    for part, order, first in ((program.first, structure.slice0, True), (program.step, structure.step_order, False)):
        if len(part.kernel_nodes) != len(part.kernels):
            raise ModelError(f"DBN {net.name!r}: a slice's kernels do not each name their node, so a proposal "
                             f"cannot take their place (msp.compile_reference(net, ...) runs it per node)")
        slices.append(_plan_slice(net, order, first, program, fixed if first else frozenset()))
    latent = frozenset(structure.latent)
    program.proposal = ProposalPlan(proposal, slices[0], slices[1], latent, fixed)
    return program


def _plan_slice(net: DBN, order, first: bool, program: FusedProgram, fixed: frozenset) -> ProposalSlice:
    spaces = {n: node.space for n, node in net.nodes.items()}
    targets, densities, nodes = {}, {}, []
    for name in order:
        node = net.nodes[name]
        if node.observed:
            continue
        discrete = isinstance(node.space, Discrete)
        nodes.append((name, not discrete))
        if node.input or name in fixed:
            continue
        targets[name] = ProposalTarget(name, () if discrete else (node.space.dim,),
                                       node.space.card if discrete else None)
        if name in program.constants:
            densities[name] = None   # one value: log p = 0, and the range check holds it there
            continue
        cpd = node.slice0_cpd() if first else node.step_cpd()
        densities[name] = node_density(name, cpd, spaces, program.constants, program.dtype)
    return ProposalSlice(targets, densities, tuple(nodes))


def node_density(name: str, cpd, spaces, constants, dtype=torch.float32) -> tuple:
    """``(fn(current, previous, value) -> (density, scale), constant)``: ``log p = scale * density + constant``."""
    if isinstance(cpd, SUPPORTED) and not isinstance(cpd, cpds.Persist):
        cpd = detached(cpd.cast(dtype, torch.get_default_device()))   # (float constants; the replay reads the CPD)
        if isinstance(spaces[name], Discrete):
            return discrete_kernels(name, cpd, spaces, constants)[1], 0.0
        try:
            _, fn, constant = real_kernels(name, cpd, spaces, constants, dtype, observed=True)
            return fn, constant
        except ModelError:   # a singular (zero-noise) covariance: the CPD's own log_prob (0 or -inf)
            pass
    return callable_kernels(name, cpd, spaces)[1], 0.0
