"""Build the fused bootstrap backend's kernels from a declared DBN (``msp.compile(..., backend="fused")``).

Each node becomes one small closure with its constants precomputed here, once:
discrete CPDs as one flat, row-offset CDF (a single ``searchsorted`` samples every
parent configuration) and a flat log-table, ``Attractor`` as ``gain * targets``
rows, noise scales as floats where they are shared. The engine
(``inference/fused.py``) only runs them. Planned forms: Table, Persist,
Sticky, Gaussian, LinearGaussian, Attractor, Kinematic (full-covariance and
zero noise: ``fused_noise.py``); any other CPD (``Fn``) is called on the batched
parents (``fused_callable.py``). The optimal proposal's and the Rao-Blackwellised filter's Gaussian
block is planned by ``block_plan.py``.

Shapes: values component-major, real ``(D, B, P)``, discrete ``(B, P)``; an
observed real value ``(D, B, 1)``, a discrete one ``(B, 1)``.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from ..errors import ModelError
from ..graph import cpd as cpds
from ..graph.dbn import DBN
from ..graph.spaces import Discrete, Real
from ..inference.fused import FusedProgram, FusedSlice
from ..inference.fused_buffers import Workspace, is_large
from .block_plan import plan_blocks
from .discrete_plan import (  # noqa: F401 (importable here, as before)
    MAX_TABLE,
    discrete_kernels,
    discrete_table,
    large_discrete_kernels,
    lookup,
    parent_rows,
    parent_strides,
    reduce_constant_axes,
)
from .fused_callable import callable_kernels
from .fused_noise import factor_table, full_noise_kernels
from .fused_observed import fed_back_nodes, observed_value_kernel, pinned_nodes
from .fused_replay import BootstrapReplay, detached, needs_gradients
from .observations import ObservationChecker

SUPPORTED = (cpds.Table, cpds.Persist, cpds.Sticky, cpds.Gaussian, cpds.LinearGaussian, cpds.Attractor,
             cpds.Kinematic)
def _scale_spec(node, cpd, spaces, constants, dtype=torch.float32):
    """The noise scale: a float, a ``(D, 1, 1)`` tensor, or ``(row_fn, (D, C) table)`` per discrete row."""
    dim = spaces[node].dim
    if isinstance(cpd, cpds.Attractor):
        scale = cpd.scale.double()
        table = scale.reshape(1, 1).expand(1, dim) if scale.dim() == 0 else (
            scale.unsqueeze(-1).expand(-1, dim) if scale.dim() == 1 else scale)
        refs = [cpd.parents[1]] if table.shape[0] > 1 else []
    elif isinstance(cpd, cpds.LinearGaussian):
        refs = [cpd.parents[i] for i in cpd.discrete_index]
        row, configs, keep = parent_rows(cpd, refs, spaces, constants)
        table = reduce_constant_axes(cpd.scale.double(), keep + [True]).reshape(configs, dim)
    else:
        table, refs = cpd.scale.double().expand(dim).reshape(1, dim), []
    if table.shape[0] == 1 or bool((table == table[:1]).all()):
        first = table[0]
        return float(first[0]) if bool((first == first[0]).all()) else first.reshape(dim, 1, 1).to(dtype)
    row, _, _ = parent_rows(cpd, refs, spaces, constants)
    return row, table.t().contiguous().to(dtype)


def _flat(ref, current, previous):
    """A discrete parent's values as ``(B P,)`` (the buffers hold flat views under ``(name, "flat")``)."""
    return (previous if ref.lag else current)[ref.name, "flat"]


def select_columns(table: torch.Tensor, index: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    """``out[:, n] = table[:, index[n]]`` for a ``(D, C)`` table, a ``(N,)`` index and ``out`` ``(D, N)``.

    A large CPU index goes row by row: a 1-d ``index_select`` takes a faster path than one along dim 1 (two rows
    at 500,000: 0.36 vs 0.62 ms). The same values either way (a copy)."""
    if table.shape[0] > 1 and index.device.type == "cpu" and is_large(index.shape[0]):
        for row, target in zip(table, out):
            torch.index_select(row, 0, index, out=target)
        return out
    return torch.index_select(table, 1, index, out=out)


def _gathered(table, rows, out=None):
    """``table[:, rows]`` for a ``(D, C)`` table and ``(B, P)`` rows: ``(D, B, P)`` (into ``out`` if given)."""
    if out is not None:
        select_columns(table, rows.view(-1), out.view(table.shape[0], -1))
        return out
    return torch.index_select(table, 1, rows.reshape(-1)).reshape(table.shape[0], *rows.shape)


def mean_kernel(node, cpd, spaces, constants, dtype=torch.float32):
    """``fn(current, previous, out) -> mean`` (into ``out`` when given) of a real CPD's Gaussian."""
    if isinstance(cpd, cpds.Gaussian):
        parent = lookup(cpd.parents[0])
        return lambda current, previous, out: out.copy_(parent(current, previous)) if out is not None else \
            parent(current, previous)
    if isinstance(cpd, cpds.Kinematic):
        state, control, dt = lookup(cpd.parents[0]), lookup(cpd.parents[1]), cpd.dt
        return lambda current, previous, out: torch.add(state(current, previous), control(current, previous),
                                                        alpha=dt, **({} if out is None else {"out": out}))
    if isinstance(cpd, cpds.Attractor):
        return _attractor_mean(node, cpd, dtype)
    if isinstance(cpd, cpds.Persist):
        parent = lookup(cpd.parents[0])
        return lambda current, previous, out: out.copy_(parent(current, previous))
    return _linear_mean(node, cpd, spaces, constants, dtype)


def _attractor_mean(node, cpd, dtype=torch.float32):
    """``gain_i (targets_i - x)``; a shared gain is folded into the target rows."""
    state, action = lookup(cpd.parents[0]), lookup(cpd.parents[1])
    targets = cpd.targets.double()
    if cpd.gain.dim() == 0:
        gain = float(cpd.gain)
        rows = (gain * targets).t().contiguous().to(dtype)

        def shared(current, previous, out):
            if out is None:
                mean = _gathered(rows, action(current, previous))
            else:
                mean = out
                select_columns(rows, _flat(cpd.parents[1], current, previous), current[node, "flat"])
            return mean.add_(state(current, previous), alpha=-gain)

        return shared
    rows, gains = targets.t().contiguous().to(dtype), cpd.gain.to(dtype)

    def per_action(current, previous, out):
        index = action(current, previous)
        mean = _gathered(rows, index).sub_(state(current, previous))
        mean = mean.mul_(torch.index_select(gains, 0, index.reshape(-1)).reshape(index.shape))
        return out.copy_(mean) if out is not None else mean

    return per_action


def _linear_mean(node, cpd, spaces, constants, dtype=torch.float32):
    """``sum_p W_p parent_p + bias[discrete parents]`` as ``mm`` / ``addmm`` over ``(D, B P)``.

    A mode-indexed weight ``W_p[k]`` (``(*cards, D, D_p)``) is applied as every mode's product at once,
    ``(C D, D_p) @ (D_p, B P)``, then gathered by each particle's configuration ``k``: one ``mm`` and one
    gather, as cheap as a per-particle ``bmm`` is not for the few modes a model has.
    """
    dim = spaces[node].dim
    refs = [cpd.parents[i] for i in cpd.discrete_index]
    row, configs, keep = parent_rows(cpd, refs, spaces, constants)
    weights = []
    for w, i, indexed in zip(cpd.weights, cpd.real_index, cpd.weight_indexed):
        table = reduce_constant_axes(w.double(), keep + [True, True]).reshape(configs * dim, -1) if indexed \
            else w.double()
        weights.append((table.to(dtype).contiguous(), lookup(cpd.parents[i]), indexed))
    bias = reduce_constant_axes(cpd.bias.double(), keep + [True]).reshape(configs, dim).t().contiguous().to(dtype)

    def mean(current, previous, out):
        first = next(iter(current.values()))
        shape = first.shape[-2:]
        if row is not None:
            value = _gathered(bias, row(current, previous))
        else:
            value = bias.reshape(dim, 1, 1).expand(dim, *shape).clone()
        flat = value.reshape(dim, -1)
        rows = None
        for weight, parent, indexed in weights:
            values = parent(current, previous).reshape(weight.shape[1], -1)
            if not indexed:
                flat.addmm_(weight, values)
                continue
            if rows is None:   # (1, D, B P): each particle's configuration, for the gather over modes
                rows = (row(current, previous).reshape(1, 1, -1) if row is not None else
                        torch.zeros(1, 1, flat.shape[1], dtype=torch.long, device=flat.device)).expand(1, dim, -1)
            every = (weight @ values).view(configs, dim, -1)
            flat.add_(torch.gather(every, 0, rows)[0])
        return out.copy_(value) if out is not None else value

    return mean


def one_stream_squared_norm(work: Workspace, predicted, value) -> torch.Tensor:
    """``sum_d (predicted - value)_d^2`` ``(1, P)`` float64 for one float32 stream on the CPU, by NumPy on views.

    At 500 particles the three torch calls cost ~10 us and NumPy's four ~3 us. The differences are
    taken in float64: finite float32 values then cannot overflow (NumPy would warn where torch gives
    ``inf``), and the sum comes out in the dtype of the log-weights it is added to (a same-dtype add is
    3x faster than a mixed one).
    """
    return squared_norm_of_arrays(work, predicted.numpy(), value.numpy())


def squared_norm_of_arrays(work: Workspace, predicted: np.ndarray, value: np.ndarray) -> torch.Tensor:
    """``one_stream_squared_norm`` on NumPy views: ``predicted`` ``(D, 1, P)`` float32, ``value`` ``(D, 1, 1)``."""
    key = ("numpy", predicted.shape)
    if work.key != key:
        difference = np.empty(predicted.shape, dtype=np.float64)
        squared_norm = torch.empty(predicted.shape[1:], dtype=torch.float64)
        work.key, work.buffers = key, (difference, squared_norm, list(difference.reshape(difference.shape[0], -1)),
                                       squared_norm.numpy().reshape(-1))
    difference, squared_norm, rows, flat = work.buffers
    np.subtract(predicted, value, out=difference, dtype=np.float64)
    np.square(difference, out=difference)
    # The sum over the D rows as D - 1 additions into ``flat`` (NumPy's axis reduction costs ~5 us in set-up
    # alone; it adds the rows in the same order, so the same bits).
    if len(rows) == 1:
        np.copyto(flat, rows[0])
    else:
        np.add(rows[0], rows[1], out=flat)
        for row in rows[2:]:
            np.add(flat, row, out=flat)
    return squared_norm


def _inlined_sample(node, cpd, scale, dtype):
    """``sample`` of a Kinematic or shared-gain Attractor node with one noise scale, its mean's torch calls written
    out in one closure (the same calls in the same order, so the same bits: at one stream and 500 particles the
    closures, lambdas and look-ups around them cost as much as the calls); ``None`` for any other CPD."""
    if not isinstance(scale, float):
        return None
    if isinstance(cpd, cpds.Kinematic):
        (state, state_lag), (control, control_lag) = ((r.name, r.lag) for r in cpd.parents[:2])
        dt = cpd.dt

        def kinematic(current, previous, noise):
            out = current[node]
            torch.add((previous if state_lag else current)[state], (previous if control_lag else current)[control],
                      alpha=dt, out=out)
            out.add_(noise[node], alpha=scale)

        return kinematic
    if isinstance(cpd, cpds.Attractor) and cpd.gain.dim() == 0:
        (state, state_lag), (action, action_lag) = ((r.name, r.lag) for r in cpd.parents[:2])
        gain = float(cpd.gain)
        rows = (gain * cpd.targets.double()).t().contiguous().to(dtype)   # as ``_attractor_mean``'s
        rows_numpy = rows.numpy() if rows.device.type == "cpu" and dtype in (torch.float32, torch.float64) else None
        flat_action, flat_node = (action, "flat"), (node, "flat")
        numpy_action, numpy_node = (action, "numpy"), (node, "numpy")

        def attractor(current, previous, noise):
            target = current.get(numpy_node)
            if target is not None:   # one float32 CPU stream: the gather as NumPy's take on views (the same copy)
                rows_numpy.take((previous if action_lag else current)[numpy_action], axis=1, out=target, mode="clip")
            else:
                select_columns(rows, (previous if action_lag else current)[flat_action], current[flat_node])
            out = current[node]
            out.add_((previous if state_lag else current)[state], alpha=-gain)
            out.add_(noise[node], alpha=scale)

        return attractor
    return None


def real_kernels(node, cpd, spaces, constants, dtype=torch.float32, observed=True):
    """``(sample_fn, log_prob_fn, constant)`` of a real node: mean plus scaled noise, diagonal Gaussian density.

    ``log_prob_fn(current, previous, value, mask=None)``: ``mask`` ``(D, B, 1)`` (1 observed, 0 missing)
    restricts the density to the observed coordinates; ``constant`` is that of all ``D`` coordinates.
    Full-covariance or zero noise: ``fused_noise.full_noise_kernels``.
    """
    mean = mean_kernel(node, cpd, spaces, constants, dtype)
    if cpd.noise_factor is not None or bool((cpd.scale == 0).any()):
        return full_noise_kernels(node, mean, *factor_table(node, cpd, spaces, constants), dtype, observed)
    scale = _scale_spec(node, cpd, spaces, constants, dtype)
    dim = spaces[node].dim
    half_log_two_pi = 0.5 * math.log(2 * math.pi)

    def sample(current, previous, noise):
        out = mean(current, previous, current[node])
        if isinstance(scale, float):
            out.add_(noise[node], alpha=scale)
        elif isinstance(scale, torch.Tensor):
            out.addcmul_(scale, noise[node])
        else:
            out.addcmul_(_gathered(scale[1], scale[0](current, previous)), noise[node])

    sample = _inlined_sample(node, cpd, scale, dtype) or sample
    direct = None
    if isinstance(scale, float):
        constant = -dim * (math.log(scale) + half_log_two_pi)
        work = Workspace()
        # A Gaussian's mean is its parent's value: one float32 CPU stream reads it from the buffers' NumPy view.
        direct = ((cpd.parents[0].name, "numpy"), cpd.parents[0].lag) if isinstance(cpd, cpds.Gaussian) else None

        def of_array(current, previous, value):
            """``log_prob`` of a NumPy ``value`` ``(D, 1, 1)`` where the parent has a NumPy view, else None."""
            array = (previous if direct[1] else current).get(direct[0])
            return None if array is None else (squared_norm_of_arrays(work, array, value), -0.5 / scale ** 2)

        def log_prob(current, previous, value, mask=None):
            if direct is not None and mask is None:
                array = (previous if direct[1] else current).get(direct[0])
                if array is not None:
                    return squared_norm_of_arrays(work, array, value.numpy()), -0.5 / scale ** 2
            predicted = mean(current, previous, None)
            if mask is None and predicted.shape[1] == 1 and predicted.dtype == torch.float32 \
                    and predicted.device.type == "cpu":
                return one_stream_squared_norm(work, predicted, value), -0.5 / scale ** 2
            if not is_large(predicted.numel() // dim):
                difference = predicted - value
                if mask is not None:   # (D, B, 1): 1 where the coordinate was observed (per-dimension missing data)
                    difference.mul_(mask)
                return torch.linalg.vecdot(difference, difference, dim=0), -0.5 / scale ** 2
            # The same products and sum as ``vecdot``, in buffers kept from frame to frame.
            difference, squared_norm = work.get(predicted.shape, predicted.dtype, predicted.device)
            torch.sub(predicted, value, out=difference)
            if mask is not None:
                difference.mul_(mask)
            difference.square_()
            if dim == 2:   # the sum over two rows is one addition (the same bits; a third of the reduction's time)
                torch.add(difference[0], difference[1], out=squared_norm)
            else:
                torch.sum(difference, 0, out=squared_norm)
            if squared_norm.dtype == torch.float64:
                return squared_norm, -0.5 / scale ** 2
            # Widened into a kept float64 buffer: the log-weights' add of a float32 operand would first convert
            # it into a fresh 4 MB tensor at 1,000 x 500 (its page faults cost more than the add); the same
            # conversion and the same float64 add, so the same bits.
            return work.float64().copy_(squared_norm), -0.5 / scale ** 2
    else:
        constant = -dim * half_log_two_pi

        def log_prob(current, previous, value, mask=None):
            scales = scale if isinstance(scale, torch.Tensor) else _gathered(scale[1], scale[0](current, previous))
            z = (mean(current, previous, None) - value).div_(scales)
            log_scales = torch.log(scales).expand_as(z)
            if mask is not None:
                z.mul_(mask)
                log_scales = log_scales * mask
            return -0.5 * z.square_().sum(0) - log_scales.sum(0), 1.0

    if isinstance(scale, float) and direct is not None:
        log_prob.of_array = of_array   # (``FusedSlice.reweight`` calls it on a frame's NumPy value)
    return sample, log_prob, constant


def build_slice(net, order, first, spaces, constants, allocated, block=None, dtype=torch.float32,
                fed_back=frozenset(), propose: bool = False) -> FusedSlice:
    """The kernels of slice 0 (``first``) or of slices ``t >= 1``; with ``block`` (a ``GaussianBlock``) the
    real nodes are left to it; ``dtype``: that of the real values (float32, or float64); ``fed_back``: observed
    nodes other nodes read, whose slots hold their values (``fused_observed.py``). ``propose``: a user
    proposal may write any latent (``compiler/fused_proposal.py``), so every kind of buffer is written anew."""
    kernels, names, observations, noise_rows, uniform_rows = [], [], [], {}, {}
    kinds = {"real": block is not None and bool(block.latent_rows) or propose, "discrete": propose}
    pending_persist, inputs = [], []
    for name in order:
        node = net.nodes[name]
        if node.input:   # the engine copies the frame's value in (``FusedSlice.inputs``); a new value each frame
            if name not in constants:
                inputs.append(name)
                kinds["discrete" if isinstance(node.space, Discrete) else "real"] = True
            continue
        if block is not None and isinstance(node.space, Real):
            continue
        cpd = node.slice0_cpd() if first else node.step_cpd()
        cpd = detached(cpd.cast(dtype, torch.get_default_device())) if isinstance(cpd, SUPPORTED) else cpd
        discrete = isinstance(node.space, Discrete)
        if not isinstance(cpd, SUPPORTED) and (node.observed or name not in allocated):   # Fn, other families
            sample, log_prob = callable_kernels(name, cpd, spaces)
            if node.observed:
                observations.append((name, log_prob, 0.0))
            if name in fed_back:
                kernels.append(observed_value_kernel(name, sample, discrete))
                names.append(name)
                uniform_rows[name] = len(uniform_rows)
                kinds["discrete" if discrete else "real"] = True
            elif not node.observed and name not in constants:
                kernels.append(sample)
                names.append(name)
                uniform_rows[name] = len(uniform_rows)
                kinds["discrete" if discrete else "real"] = True
            continue
        if node.observed:
            if discrete:
                (sample, fn), constant = discrete_kernels(name, cpd, spaces, constants), 0.0
            else:
                sample, fn, constant = real_kernels(name, cpd, spaces, constants, dtype)
            observations.append((name, fn, constant))
            if name in fed_back:   # its slot: the value, or a draw where missing
                kernels.append(observed_value_kernel(name, sample, discrete))
                names.append(name)
                if discrete:
                    uniform_rows[name], kinds["discrete"] = len(uniform_rows), True
                else:
                    start = max((stop for _, stop in noise_rows.values()), default=0)
                    noise_rows[name], kinds["real"] = (start, start + node.space.dim), True
        elif name in constants:
            continue
        elif name in allocated:
            values = allocated[name].to(torch.get_default_device())
            kernels.append(lambda current, previous, noise, name=name, values=values: current[name].copy_(values))
            names.append(name)
        elif isinstance(cpd, cpds.Persist):
            pending_persist.append((name, discrete, lookup(cpd.parents[0]), cpd.parents[0]))
        elif discrete:
            kernels.append(discrete_kernels(name, cpd, spaces, constants)[0])
            names.append(name)
            uniform_rows[name], kinds["discrete"] = len(uniform_rows), True
        else:
            kernels.append(real_kernels(name, cpd, spaces, constants, dtype, observed=False)[0])
            names.append(name)
            start = max((stop for _, stop in noise_rows.values()), default=0)
            noise_rows[name], kinds["real"] = (start, start + node.space.dim), True
    # A kind whose buffer is not swapped keeps its Persist values where they are: no copy.
    for name, discrete, parent, ref in pending_persist:
        if kinds["discrete" if discrete else "real"]:
            def copy(current, previous, noise, name=name, parent=parent):
                current[name].copy_(parent(current, previous))

            copy.persist = (name, ref.name, ref.lag)   # what compiled kernels (``inference/jit``) read
            kernels.insert(0, copy)
            names.insert(0, name)
    return FusedSlice(kernels, observations, noise_rows, uniform_rows, kinds["real"], kinds["discrete"], block,
                      tuple(inputs), tuple(n for n in order if n in fed_back), tuple(names))


def build_program(net: DBN, num_particles: int, allocation=None, dtype=torch.float32,
                  method: str = "bootstrap", device: str = "cpu", propose: bool = False) -> FusedProgram:
    """``plan_program`` with every tensor it makes on ``device`` (tables cast there, factories made there)."""
    with torch.device(device):
        program = plan_program(net, num_particles, allocation, dtype, method, propose)
    program.device = device
    return program


def plan_program(net: DBN, num_particles: int, allocation=None, dtype=torch.float32,
                 method: str = "bootstrap", propose: bool = False) -> FusedProgram:
    """The ``FusedProgram`` of ``net`` for ``num_particles`` (``allocation``: ``programs.Allocation`` or None).

    ``method``: ``"bootstrap"`` (every latent drawn from its CPD), ``"optimal"`` or ``"rao_blackwell"`` (the
    real nodes of each slice as one ``GaussianBlock``; Rao-Blackwellised values are Kalman means, float64).
    ``propose``: the bootstrap kernels of a user proposal (``fused_proposal.attach_proposal`` adds it), which
    reads every latent at ``[t-1]``, so resampling gathers every row.
    """
    structure = net.validate()
    spaces = {n: node.space for n, node in net.nodes.items()}
    if not any(isinstance(spaces[n], Real) and not net.nodes[n].input for n in net.nodes):
        # Without a real node to integrate or propose (a discrete chain) every method's kernels are the bootstrap's:
        # an empty block would have nothing to condition on. So are a detector's view of the particles (values, no
        # Gaussian), its injections and the gradient's replay (``BootstrapReplay``), as on the per-node engine, whose
        # Rao-Blackwellised filter of such a model is its bootstrap filter, bit for bit.
        method = "bootstrap"
    fed_back = fed_back_nodes(net, structure, method)
    # Observed nodes other nodes read get slots as latents do (``fused_observed.py``), but no summaries.
    latent = [n for n in structure.step_order if not net.nodes[n].observed or n in fed_back]
    constants = tuple(n for n in latent if isinstance(spaces[n], Discrete) and spaces[n].card == 1
                      and n not in fed_back)
    # Values read as [t-1] come first: resampling gathers only those rows (reaching: x and i, not u).
    carried = {ref.name for n in structure.step_order for ref in net.nodes[n].step_cpd().parents if ref.lag}
    carried |= set(latent) if propose else set()
    # A Gaussian block reads a real input at [t] through its [t-1] columns (``FusedEngine.with_inputs``):
    # those rows must lie among the carried ones the block's product reads.
    block_inputs, both_lags = _block_inputs(net, spaces, structure) if method != "bootstrap" else (set(), set())
    carried |= block_inputs
    latent.sort(key=lambda n: n not in carried)
    discrete = [n for n in latent if isinstance(spaces[n], Discrete) and n not in constants]
    real_slots, start = {}, 0
    for name in latent:
        if isinstance(spaces[name], Real):
            real_slots[name], start = (start, start + spaces[name].dim), start + spaces[name].dim
        if name in both_lags:   # its [t] value beside the [t-1] one the slot carries (``_block_inputs``)
            real_slots[name, "[t]"], start = (start, start + spaces[name].dim), start + spaces[name].dim
            carried.add((name, "[t]"))
    carried_rows = (max((real_slots[n][1] for n in real_slots if n in carried), default=0),
                    sum(n in carried for n in discrete))
    allocated, log_weights = {}, torch.full((num_particles,), -math.log(num_particles), dtype=torch.float64)
    if allocation is not None:
        for name, values in allocation.values.items():
            cpd = net.nodes[name].slice0_cpd()
            parents = [allocation.values[r.name] for r in cpd.parents]
            log_weights = log_weights + cpd.log_prob(values, parents).double()
            if name not in constants:
                allocated[name] = values
        log_weights = log_weights - allocation.log_proposal.to(log_weights.device)
    checker = ObservationChecker({n: spaces[n] for n in structure.observed}, dtype=dtype,
                                 inputs={n: spaces[n] for n in structure.inputs})
    inputs = frozenset(structure.inputs)
    blocks, values_dtype = (None, None), dtype
    if method != "bootstrap":
        size = max((stop for _, stop in real_slots.values()), default=0)
        blocks = plan_blocks(net, structure, spaces, real_slots, constants, size, carried_rows[0], method,
                             pinned_nodes(net, structure, fed_back))
        values_dtype = torch.float64 if method == "rao_blackwell" else dtype
    gradient = any(b is not None and b.torch_form is not None for b in blocks) or log_weights.requires_grad
    replay = None
    if method == "bootstrap" and any(needs_gradients(node) for node in net.nodes.values()):
        gradient, replay = True, BootstrapReplay(net, dtype, constants, fed_back=frozenset(fed_back),
                                                   built_in=SUPPORTED)
    elif gradient and method not in ("optimal", "rao_blackwell"):
        raise ModelError(f"parameters that require gradients run on the planned kernels with the bootstrap, optimal "
                         f"or Rao-Blackwellised method (got {method!r}); msp.compile_reference differentiates others")
    elif gradient and any(net.nodes[n].observed and not isinstance(spaces[n], Real) for n in net.nodes):
        # Observed discrete nodes' densities (and the values of those another node reads).
        replay = BootstrapReplay(net, dtype, constants, discrete_only=True, fed_back=frozenset(fed_back))
    return FusedProgram(
        real_slots=real_slots, discrete_slots={n: j for j, n in enumerate(discrete)}, constants=constants,
        discrete_cards={n: spaces[n].card for n in latent if isinstance(spaces[n], Discrete) and n not in inputs
                        and n not in fed_back},
        real_dims={n: spaces[n].dim for n in real_slots
                   if isinstance(n, str) and n not in inputs and n not in fed_back},
        slice0_nodes=frozenset(structure.slice0),
        observed_real={n: isinstance(spaces[n], Real) for n in structure.observed + structure.inputs},
        first=build_slice(net, structure.slice0, True, spaces, constants, allocated, blocks[0], dtype, fed_back,
                          propose),
        step=build_slice(net, structure.step_order, False, spaces, constants, {}, blocks[1], dtype, fed_back,
                         propose),
        sequence_fn=checker.sequence, initial_log_weights=log_weights, carried_rows=carried_rows,
        dtype=values_dtype, frame_fn=checker.frame, method=method, inputs=inputs,
        block_inputs=tuple((n, *real_slots.get((n, "[t]"), real_slots[n])) for n in real_slots if n in block_inputs),
        gradient=gradient, replay=replay)


def _block_inputs(net: DBN, spaces, structure) -> tuple[set, set]:
    """``(read at [t], read at both lags)``: the real input nodes the real nodes read at ``[t]``
    (``FusedEngine.with_inputs`` writes this frame's value into their ``[t-1]`` rows), and those of them also read
    at ``[t-1]``. One read at ``[t-1]`` alone needs nothing: the buffer carries the value copied in at the previous
    frame. One read at both gets a second slot, ``real_slots[name, "[t]"]`` (carried rows no kernel writes), into
    which ``with_inputs`` writes this frame's value, while its own slot keeps carrying the previous one; the block
    reads ``[t]`` from the second (``block_plan._linear_system``)."""
    inputs = {n for n in structure.inputs if isinstance(spaces[n], Real)}
    reads = {(ref.name, ref.lag) for node in net.nodes.values() if isinstance(node.space, Real) and not node.input
             for cpd in (node.init, node.cpd) if cpd is not None for ref in cpd.parents if ref.name in inputs}
    now = {name for name, lag in reads if not lag}
    return now, now & {name for name, lag in reads if lag}
