"""Plan a slice's real nodes as one linear-Gaussian block for the optimal proposal and Rao-Blackwellisation.

``plan_block`` reads every real node's ``linear_form`` at each configuration of the block's discrete
parents and solves the slice's intra-slice wiring once: ``y = A x_prev + b[k] + e``, ``e ~ N(0, Q)``
(``inference/fused_block.GaussianBlock`` runs it). Where ``A`` or ``Q`` differ across the
configurations (mode-indexed weights, noise per discrete value) they are kept per configuration;
``plan_blocks`` then checks that Rao-Blackwellisation can carry one covariance per configuration
(the block's discrete parents static) and keys both slices' blocks by those nodes. What it cannot
write that way raises ``ModelError`` naming the node, and the per-node engine runs the model.

Shapes: ``n`` block coordinates, ``E`` latent real rows of the value buffer, ``C`` configurations:
``A`` ``(n, E)`` or ``(C, n, E)``, ``Q`` ``(n, n)`` or ``(C, n, n)``, offsets ``(n, C)``.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from ..errors import ModelError
from ..graph.cpd import Persist
from ..graph.cpd_base import ParentRef
from ..graph.cpd_real import static_real
from ..graph.dbn import DBN
from ..graph.spaces import Discrete, Real
from ..inference.fused_block import GaussianBlock
from .discrete_plan import lookup


def plan_blocks(net: DBN, structure, spaces, real_slots, constants, size: int, carried: int, method: str,
                pinned=frozenset()):
    """Both slices' ``GaussianBlock`` (slice 0, then ``t >= 1``), or ``ModelError`` naming why not.

    ``pinned``: observed real nodes read at ``[t-1]`` (``fused_observed.py``): their slots are written by the
    block as latent rows too, the value where it is observed, the posterior (mean, or draw) where it is missing.

    Rao-Blackwellisation carries the covariance from frame to frame, so a block whose matrices differ across
    the configurations of its discrete parents needs each particle's configuration to stay put: those parents
    must be static (``Persist``). Both blocks are then keyed by the same static nodes (read at ``[t]``), so
    the carried covariance ``(B, C, E, E)`` means the same configuration in every frame. Where one changes over
    time (``Sticky``, a ``Table`` transition), the covariance is carried per particle (``per_particle``).
    """
    orders = ((structure.slice0, True), (structure.step_order, False))
    blocks = tuple(plan_block(net, order, first, spaces, real_slots, constants, size, carried, pinned=pinned,
                              method=method) for order, first in orders)
    if method != "rao_blackwell" or not any(block.varies for block in blocks):
        return blocks
    names = []
    for order, first in orders:
        for ref in _discrete_parents(net, _block_nodes(net, order, spaces), first, spaces, constants):
            if ref.name not in names:
                names.append(ref.name)
    if not all(net.nodes[name].static for name in names):
        # A configuration that changes along a particle's path: the covariance is the particle's own.
        if not blocks[1].varies:   # each particle keeps the covariance its slice-0 configuration gave it
            blocks = (blocks[0], per_configuration(blocks[1]))
        for block in blocks:
            block.per_particle = True
        return blocks
    key = [ParentRef(name) for name in names]
    return tuple(plan_block(net, order, first, spaces, real_slots, constants, size, carried, key, pinned, method)
                 for order, first in orders)


def per_configuration(block: GaussianBlock) -> GaussianBlock:
    """``block`` with its shared ``A``, ``Q`` and noise factor repeated for each of its ``C`` configurations."""
    configs = block.offsets.shape[1]
    def stacked(matrix):
        return np.array(np.broadcast_to(matrix, (configs, *matrix.shape)))   # (a copy: writable)
    config = block.config if block.config is not None else zero_configuration(block)
    return GaussianBlock(A=stacked(block.A), offsets=block.offsets, Q=stacked(block.Q), latent=block.latent,
                         observed=block.observed, latent_rows=block.latent_rows, observations=block.observations,
                         config=config, size=block.size, carried=block.carried,
                         noise_factor=stacked(block.noise_factor), pinned=block.pinned, torch_form=block.torch_form)


def zero_configuration(block: GaussianBlock):
    """``fn(current, previous) -> (B, P)`` zeros: the one configuration of a block without discrete parents (a slice-0
    block, or either block carried per particle under a detector: ``novelty_plan.carry_per_particle``), read off
    the shape the real buffer views carry, ``(D, B, P)``."""
    def config(current, previous):
        view = next(v for k, v in current.items() if isinstance(k, str) and v.dim() == 3)
        return torch.zeros(view.shape[1:], dtype=torch.long, device=view.device)
    return config


def _block_nodes(net: DBN, order, spaces) -> list:
    return [n for n in order if isinstance(spaces[n], Real) and not net.nodes[n].input]


def _discrete_parents(net: DBN, block, first: bool, spaces, constants) -> list:
    """The block's discrete parent references (constant nodes dropped), in order of first appearance."""
    refs = []
    for name in block:
        cpd = net.nodes[name].slice0_cpd() if first else net.nodes[name].step_cpd()
        for ref in cpd.parents:
            if isinstance(spaces[ref.name], Discrete) and ref.name not in constants and ref not in refs:
                refs.append(ref)
    return refs


def plan_block(net: DBN, order, first: bool, spaces, real_slots, constants, size: int,
               carried: int = 0, key=None, pinned=frozenset(), method: str = "optimal") -> GaussianBlock:
    """The slice's real nodes as ``y = A x_prev + b[k] + e`` (``GaussianBlock``), or ``ModelError`` naming why not.

    ``y = M y + C x_prev + c[k] + e`` from every node's ``linear_form`` at each configuration ``k``
    of the block's discrete parents (``key``: static nodes to index by instead, read at ``[t]``);
    ``(I - M)`` is unit lower-triangular in topological order, so ``A = (I - M)^-1 C``,
    ``b = (I - M)^-1 c``, ``Q = (I - M)^-1 N N^T (I - M)^-T`` with ``N`` the nodes' noise factors
    (diagonal scales, full-covariance factors, zeros). Where ``M``, ``C`` or ``N`` differ across
    ``k``, ``A`` and ``Q`` are kept per configuration (the block "varies"). ``pinned``: observed nodes whose
    slots the block writes (``_positions``). ``method="optimal"`` refuses an observed node whose covariance
    given ``x_prev`` is singular (``SingularObservation``); Rao-Blackwellisation adds the carried covariance,
    ``S = A P A^T + Q``, which may make it regular (where it does not, ``fused_block.floored``).
    """
    block = _block_nodes(net, order, spaces)
    cpds_ = {n: _block_cpd(net, n, first) for n in block}
    layout, start = {}, 0
    for name in block:
        layout[name], start = slice(start, start + spaces[name].dim), start + spaces[name].dim
    refs = key if key is not None else _discrete_parents(net, block, first, spaces, constants)
    cards = [spaces[r.name].card for r in refs]
    count = math.prod(cards)
    values = _configuration_values(refs, cards, count, by_name=key is not None)
    M, C, offsets, noise = _linear_system(block, cpds_, layout, spaces, real_slots, values, count, size)
    varies = not all(bool((m == m[:1]).all()) for m in (M, C, noise))
    if not varies:
        M, C, noise = M[:1], C[:1], noise[:1]
    eye = torch.eye(start, dtype=torch.float64)
    inverse = torch.linalg.solve_triangular(eye - M, eye.expand_as(M), upper=False, unitriangular=True)
    Q = inverse @ (noise @ noise.transpose(-1, -2)) @ inverse.transpose(-1, -2)
    observed = [n for n in block if net.nodes[n].observed]
    if method != "rao_blackwell":
        _check_observation_noise(observed, layout, Q)
    # Offsets (n, count): configuration k's under its own (I - M)^-1 where the block varies.
    offsets = (inverse @ offsets.unsqueeze(-1))[..., 0].T if varies else inverse[0] @ offsets.T
    shared = slice(None) if varies else 0
    A, Q, factor = (inverse @ C)[shared], Q[shared], (inverse @ noise)[shared]
    # Params being fitted (msp.fit(engine="smc")): the matrices stay attached for the replay's gradient
    # (``inference/fused_gradient.py``; per configuration where the block varies); the run itself reads detached
    # NumPy copies.
    attached = (A, offsets, Q) if any(m.requires_grad for m in (A, offsets, Q)) else None
    return GaussianBlock(A=A.detach().numpy(), offsets=offsets.detach().numpy(), Q=Q.detach().numpy(),
                         noise_factor=factor.detach().numpy(), config=_block_rows(refs, cards), size=size,
                         carried=carried, torch_form=attached, **_positions(block, observed, layout, real_slots,
                                                                            spaces, pinned))


def _positions(block, observed, layout, real_slots, spaces, pinned=frozenset()) -> dict:
    """The block's latent and observed positions, the latent coordinates' buffer rows, the observed nodes.

    A ``pinned`` observed node (read at ``[t-1]``: ``fused_observed.py``) is both: its coordinates are observed
    positions, and latent ones written into its slot; ``pinned`` pairs each such latent index with its
    observed index (``GaussianBlock.pin`` makes the slot the value where it is present)."""
    written = [n for n in block if n not in observed or n in pinned]
    latent = [i for n in written for i in range(layout[n].start, layout[n].stop)]
    seen = [i for n in observed for i in range(layout[n].start, layout[n].stop)]
    pairs = [(latent.index(i), seen.index(i)) for n in block if n in pinned and n in observed
             for i in range(layout[n].start, layout[n].stop)]
    return dict(latent=np.asarray(latent, dtype=np.int64), observed=np.asarray(seen, dtype=np.int64),
                latent_rows=[row for n in written for row in range(*real_slots[n])],
                observations=[(n, spaces[n].dim) for n in observed],
                pinned=np.asarray(pairs, dtype=np.int64).reshape(-1, 2))


def _block_cpd(net: DBN, name: str, first: bool):
    """A block node's CPD in float64; a static real node (``Persist``) as its noiseless identity ``x_t = x_{t-1}``
    (``cpd_real.static_real``, as the exact engines read it): part of the block's state, with zero noise."""
    node = net.nodes[name]
    cpd = node.slice0_cpd() if first else node.step_cpd()
    if isinstance(cpd, Persist):
        cpd = static_real(name, node.space)
    return cpd.cast(torch.float64)


def _linear_system(block, cpds_, layout, spaces, real_slots, values, count: int, size: int):
    """``(M, C, c, N)`` at every configuration: ``M`` ``(count, n, n)`` (intra-slice weights), ``C``
    ``(count, n, E)`` (weights on the ``[t-1]`` buffer rows), offsets ``c`` ``(count, n)``, the block-diagonal
    noise factors ``N`` ``(count, n, n)``; ``ModelError`` for a lagged real parent outside the buffer."""
    n = sum(spaces[name].dim for name in block)
    M, C = torch.zeros(count, n, n, dtype=torch.float64), torch.zeros(count, n, size, dtype=torch.float64)
    offsets, noise = torch.zeros(count, n, dtype=torch.float64), torch.zeros(count, n, n, dtype=torch.float64)
    for name in block:
        cpd, rows = cpds_[name], layout[name]
        parents = [values(ref, count) if isinstance(spaces[ref.name], Discrete)
                   else torch.zeros(count, spaces[ref.name].dim, dtype=torch.float64) for ref in cpd.parents]
        form = cpd.linear_form(parents)
        dim = spaces[name].dim
        noise[:, rows, rows] = _noise_factor(form, count, dim)
        offsets[:, rows] = form.bias.expand(count, dim)
        for index, weight in form.weights.items():
            ref = cpd.parents[index]
            weight = weight.expand(count, dim, spaces[ref.name].dim)
            if ref.lag == 0 and ref.name in layout:
                M[:, rows, layout[ref.name]] = weight
            elif real_slots is None:   # ``check_observation_noise``: the weights on x_prev are not needed
                continue
            elif ref.name in real_slots:   # an input read at both lags has its [t] value in a slot of its own
                a, b = real_slots.get((ref.name, "[t]"), real_slots[ref.name]) if ref.lag == 0 else real_slots[ref.name]
                C[:, rows, a:b] = weight
            else:
                raise ModelError(f"node {name!r} reads {ref!s}, which is not a latent real node")
    return M, C, offsets, noise


def _configuration_values(refs, cards, count: int, by_name: bool):
    """``fn(ref, count) -> (count,)`` value of a discrete parent at every configuration of ``refs`` (0 for a
    parent outside them: a constant node); ``by_name``: match a lagged reference to the same (static) node."""
    grid, values, stride = torch.arange(count), {}, count
    for ref, card in zip(refs, cards):
        stride //= card
        values[ref.name if by_name else ref] = (grid // stride) % card
    return lambda ref, count: values.get(ref.name if by_name else ref, torch.zeros(count, dtype=torch.long))


def _noise_factor(form, count: int, dim: int) -> torch.Tensor:
    """A node's noise factor ``(count, D, D)``: ``diag(scale)``, or its full-covariance factor."""
    if form.noise_factor is not None:
        return form.noise_factor.expand(count, dim, dim)
    return torch.diag_embed(form.scale.expand(count, dim))


class SingularObservation(ModelError):
    """The optimal proposal's predictive density of an observed node is a delta: an error on both engines."""


def check_observation_noise(net: DBN, structure=None) -> None:
    """``SingularObservation`` where ``plan_block(method="optimal")`` would raise it, without planning the blocks.

    The check reads only ``Q = (I - M)^-1 N N^T (I - M)^-T`` at each configuration of the block's discrete
    parents: the intra-slice weights ``M`` and the noise factors ``N``, not the weights on ``x_prev``, the offsets'
    solve, the buffer layout or the kernels. (The per-node engine's optimal proposal weighs by the same delta, so
    ``compile_reference`` asks it too.) Any other fault is left to whoever plans or runs the model.
    """
    structure = structure if structure is not None else net.validate()
    spaces = {n: node.space for n, node in net.nodes.items()}
    for order, first in ((structure.slice0, True), (structure.step_order, False)):
        block = _block_nodes(net, order, spaces)
        observed = [n for n in block if net.nodes[n].observed]
        if not observed:
            continue
        layout, start = {}, 0
        for name in block:
            layout[name], start = slice(start, start + spaces[name].dim), start + spaces[name].dim
        try:
            refs = _discrete_parents(net, block, first, spaces, ())
            cards = [spaces[r.name].card for r in refs]
            count = math.prod(cards)
            M, _, _, noise = _linear_system(block, {n: _block_cpd(net, n, first) for n in block}, layout, spaces,
                                            None, _configuration_values(refs, cards, count, False), count, 0)
        except ModelError:
            return   # not a linear-Gaussian block: the planner or the per-node engine names it
        eye = torch.eye(start, dtype=torch.float64)
        inverse = torch.linalg.solve_triangular(eye - M, eye.expand_as(M), upper=False, unitriangular=True)
        _check_observation_noise(observed, layout, inverse @ (noise @ noise.transpose(-1, -2)) @ inverse.mT)


def _check_observation_noise(observed, layout, Q) -> None:
    """``SingularObservation`` where an observed node of the block has a singular covariance given ``x_prev`` (zero
    noise on a value the slice's latent noise does not reach): with the previous slice sampled, ``S`` is
    singular and the weight a delta that almost no particle meets (the per-node engine collapses)."""
    for name in observed:
        block = Q[:, layout[name], layout[name]]
        values = torch.linalg.eigvalsh(block)
        if not bool((values > 1e-12 * values.abs().amax(-1, keepdim=True).clamp_min(1e-300)).all()):
            raise SingularObservation(
                f"node {name!r}: an observed node of the Gaussian block has a singular covariance given the previous "
                f"slice (zero noise, and no latent noise of this slice reaches it), so the optimal proposal, which "
                f"samples the previous slice, weighs its particles by a delta; compile with rao_blackwellize=True "
                f"(the carried covariance makes the density regular), use msp.exact, or give {name!r} a positive "
                f"noise scale")


def _block_rows(refs, cards):
    """``fn(current, previous) -> (B, P)`` joint index of the discrete parents ``refs`` (``None`` for none)."""
    if not refs:
        return None
    lookups = [lookup(ref) for ref in refs]
    strides = [math.prod(cards[i + 1:]) for i in range(len(refs))]

    def row(current, previous):
        value = lookups[0](current, previous)
        value = value * strides[0] if strides[0] != 1 else value
        for fn, stride in zip(lookups[1:], strides[1:]):
            value = torch.add(value, fn(current, previous), alpha=stride)
        return value

    row.parts = tuple((ref.name, ref.lag, stride) for ref, stride in zip(refs, strides))   # for ``inference/jit``
    return row
