"""A detector's own code in the replay of a differentiated run (every method): its hooks called again.

A detector that runs its own code on the planned kernels (one overriding ``apply()`` / ``belief()``, one whose
observation or redraw has no planned form, a ``novelty=`` that is not a ``NoveltyDetector``) is called every frame
on the buffers viewed as ``Particles`` (``fused_hooks.hooked_step``). The per-node engine differentiates whatever
that code does with autograd: a state drawn pathwise from the particles' weighted moments (the default
``rejuvenate``), weights a function of the particles, nothing through an integer. The planned run goes under
``torch.no_grad()``, so ``HookRecord`` keeps, per frame, what the hook needs to be called again and what it did:
the generator's state before the call, the frame it was handed, the streams it fired on, and the particles and
log-weights it left in the buffers. ``HookRecord.replay`` then calls the detector's ``apply`` again on the replayed,
attached particles (the same views ``buffer_particles`` builds, ``{name: (B, P, *E)}``), with a generator set to
the run's state and the replay's own memory, takes what it returns as the run took it (``hooked_step``: written
back where it fired; ``duck_step``: always) and checks it against the run's (1e-9 float64, 1e-4 float32; otherwise
a ``ModelError`` naming the detector and the frame). So the gradient is the one the per-node engine's autograd sees
through the hook, as ``compiler/fused_replay.called_again`` does for a CPD's own ``sample``.

The bootstrap's replay (``fused_gradient.replay_slices``) hands the hook the replayed values (``replay``). The
Rao-Blackwellised filter's hooks read and return a Gaussian per particle: under a detector with its own code the
blocks are carried per particle (``novelty_plan.carry_per_particle``), so the replay (``fused_gradient.replay``)
hands the hook its replayed means and covariances over the latent real rows, and the run's discrete values and
inputs (no gradient), and writes what it returns into them (``replay_gaussians``). With the optimal proposal the
hooks see the posterior means and each particle's configuration's ``P'``; ``fused_hooks.write_back_optimal`` draws
a particle whose covariance the hook changed at once, into a zero configuration: the replay writes that draw again
as ``m + R eps``, ``eps`` recovered from the run, with a zero ``P'`` (``drawn_at_once``).

Shapes: values ``(B, P, *E)`` (the replay's layout), log-weights ``(B, P)`` float64; Gaussians ``(mean (B, P, N),
cov (B, P, N, N))`` over the ``N`` latent real rows (``fused_hooks.gaussian_rows``).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import torch

from ..errors import ModelError
from .fused_hooks import buffer_particles, frame_of, gaussian_rows, moved_particles
from .fused_novelty_replay import attached_factor
from .smc import FilterState, Particles


def hook_record(engine) -> HookRecord | None:
    """A ``HookRecord`` for a run of ``engine`` (a ``FusedEngine``) whose detector runs its own code, else ``None``."""
    plan = engine.novelty_plan
    return HookRecord(plan, engine.program) if plan is not None and plan.hooks else None


@dataclass(frozen=True)
class HookCall:
    """One frame's call of the hook in the run: the ``generator_state`` before it; what it was handed: the particles'
    values ``handed`` ``{name: (B, P, *E)}``, ``handed_log_weights`` ``(B, P)``, the weights before the frame's
    evidence ``previous_log_weights`` ``(B, P)``, the log-normaliser ``increment`` ``(B,)`` and the ``frame``;
    ``fired`` ``(B,)`` (``None``: a duck-typed ``novelty=``, always written back), and the particles' ``values`` and
    ``log_weights`` after it. Rao-Blackwellised, ``handed_gaussian`` and ``gaussian``: the particles' Gaussians over
    the latent real nodes, ``(mean (B, P, N), cov (B, P, N, N))``, before and after (else ``None``)."""

    generator_state: torch.Tensor
    handed: dict
    handed_gaussian: tuple | None
    handed_log_weights: torch.Tensor
    previous_log_weights: torch.Tensor
    increment: torch.Tensor
    frame: dict
    fired: torch.Tensor | None
    values: dict
    gaussian: tuple | None
    log_weights: torch.Tensor


@dataclass
class HookRecord:
    """The hook's calls in a differentiated run (``calls``: frame -> ``HookCall``), and its replay."""

    plan: object                  # the ``NoveltyPlan`` (``hooks``): its detector, the per-node program it binds
    program: object               # the ``FusedProgram``: the slots the view holds
    calls: dict = field(default_factory=dict)
    replayed_memory: dict | None = None   # the detector's memory in the replay, frame by frame

    def names(self) -> list:
        """The nodes the hook sees as values (``buffer_particles``): the latent slots, the constants; Rao-Blackwellised
        not the latent real nodes, which it sees as each particle's Gaussian."""
        program = self.program
        layout = gaussian_rows(program)[0] if program.method in ("rao_blackwell", "optimal") else {}
        return [n for n in program.real_slots if isinstance(n, str) and n not in layout] + list(
            program.discrete_slots) + list(program.constants)

    def tolerance(self) -> float:
        return 1e-9 if self.program.dtype == torch.float64 else 1e-4   # a float32 run's values round at ~1e-7

    def before(self, generator, buffers, log_weights, previous_log_weights, increment) -> tuple:
        """What the run's hook is handed at a frame (before ``hooked_step``), copied."""
        particles = buffer_particles(self.program, buffers)
        return (generator.get_state(), {n: particles.values[n].clone() for n in self.names()},
                _copied(particles.gaussian), log_weights.clone(), previous_log_weights.clone(),
                torch.as_tensor(increment, dtype=torch.float64).reshape(-1).clone())

    def record(self, t: int, before: tuple, data, buffers, log_weights, track) -> None:
        """What the run's hook did at frame ``t`` (after ``hooked_step``), copied from the buffers; ``before``:
        ``self.before``'s."""
        fired = None if self.plan.duck else torch.as_tensor(track.fired[-1]).reshape(-1).clone()
        particles = buffer_particles(self.program, buffers)
        values = {n: v.clone() for n, v in particles.values.items()}
        self.calls[t] = HookCall(*before, frame_of(self.plan, data, track.missing), fired, values,
                                 _copied(particles.gaussian), log_weights.clone())

    def start(self) -> None:
        """Before a replay: no memory, as before a whole run's first frame (``run_with_gradient`` differentiates whole
        runs only)."""
        self.replayed_memory = None

    def snapped(self, t: int, what: str, replayed: torch.Tensor | None, run: torch.Tensor) -> torch.Tensor:
        """The run's value with the replayed one's gradient: ``replayed + (run - replayed)``, the difference
        detached, after checking it is round-off (else a ``ModelError``). A float32 run's replay differs from it at
        ~1e-7, and a hook's integer decisions on its inputs (the hosts it thins the weights to) must be the run's;
        a value no node of the frame writes (``None``: slice 0's ``[t]``-only nodes, constants) is the run's."""
        if replayed is None:
            return run
        if not replayed.is_floating_point():
            if not torch.equal(replayed, run.to(replayed.device)):
                self._refuse(t, f"is handed {what} other than the run's", called=False)
            return replayed
        gap = _gap(replayed, run, self.tolerance())
        if gap > 0:
            self._refuse(t, f"is handed {what} {gap:.3g} off the run's", called=False)
        run = run.to(replayed.dtype)
        return replayed + torch.where(run == replayed.detach(), torch.zeros((), dtype=run.dtype),
                                      run - replayed.detach())

    def replay(self, t: int, values: dict, log_weights: torch.Tensor, previous_log_weights: torch.Tensor,
               increment: torch.Tensor) -> tuple[dict, torch.Tensor]:
        """The bootstrap's ``(values, log_weights)`` after the detector's ``apply`` called again on the replayed
        particles, as the run took them; ``previous_log_weights`` ``(B, P)`` before the frame's evidence,
        ``increment`` ``(B,)`` the frame's log-normaliser (what ``hooked_step`` hands it)."""
        call, names = self.calls[t], self.names()
        handed = {n: self.snapped(t, f"node {n!r}", values.get(n), call.handed[n]) for n in names}
        particles, log_weights, written, _ = self.called(t, Particles(dict(handed)), log_weights,
                                                         previous_log_weights, increment)
        out = {**values, **handed}
        if written:
            for name in names:
                if name in particles.values:
                    value = particles.values[name]
                    out[name] = value.to(out[name].dtype) if value.is_floating_point() else value
        self.check(t, out, None, log_weights)
        return out, log_weights

    def replay_gaussians(self, t: int, replayed, previous_log_weights: torch.Tensor, increment: torch.Tensor) -> None:
        """The Rao-Blackwellised filter's: in place on ``replayed`` (``fused_gradient.Replayed``: ``means``
        ``(B, P, E)``, ``cov`` ``(B, 1 | P, E, E)``, ``log_weights``, the ``discrete`` values the replay carries),
        the hook handed each particle's Gaussian over the latent real rows and, as values, the run's (the discrete
        nodes and the inputs: no gradient); what it returns written back as ``fused_hooks.write_back`` writes it."""
        call, names = self.calls[t], self.names()
        layout, rows = gaussian_rows(self.program)
        index = torch.tensor(rows)
        streams, num = replayed.log_weights.shape
        cov = replayed.cov.expand(streams, num, *replayed.cov.shape[2:])
        mean = self.snapped(t, "Gaussian means", replayed.means[..., index], call.handed_gaussian[0])
        block = self.snapped(t, "Gaussian covariances", cov[:, :, index][:, :, :, index], call.handed_gaussian[1])
        handed = Particles({n: call.handed[n] for n in names}, (mean, block), layout)
        particles, log_weights, written, info = self.called(t, handed, replayed.log_weights, previous_log_weights,
                                                            increment)
        values = dict(handed.values)
        if written:
            mean, block = particles.gaussian
            mean, block = mean.double(), block.double()
            values.update({n: v for n, v in particles.values.items() if n in values})
            if self.program.method == "optimal":
                mean, cov = self.drawn_at_once(t, mean, block, cov, index, info.get("novelty_ancestors"))
                block = cov[:, :, index][:, :, :, index]
            else:
                cov = cov.clone()
                cov[:, :, index[:, None], index[None, :]] = block.to(cov.dtype)
            replayed.means = replayed.means.index_copy(-1, index, mean.to(replayed.means.dtype))
            replayed.cov = cov
            replayed.discrete = {n: values.get(n, v) for n, v in replayed.discrete.items()}
            replayed.log_weights = log_weights
        self.check(t, values, (mean, block), log_weights)

    def drawn_at_once(self, t: int, mean, block, cov, index, hosts) -> tuple[torch.Tensor, torch.Tensor]:
        """The optimal proposal's write-back (``fused_hooks.write_back_optimal``), attached: ``(means (B, P, N), the
        posteriors (B, P, E, E))``. Every particle takes its host's configuration's ``P'`` (``cov`` ``(B, P, E, E)``,
        gathered by ``hosts``); one whose returned covariance ``block`` is not that ``P'`` was drawn by the run at
        once, into a zero configuration: written again as ``m + R eps`` (``R`` the factor of ``block``, ``eps``
        recovered from the run's draw) with a zero ``P'``, so the block's draw after resampling leaves it alone."""
        if hosts is not None:
            hosts = torch.as_tensor(hosts)
            cov = torch.gather(cov, 1, hosts[:, :, None, None].expand(*hosts.shape, *cov.shape[2:]))
        own = cov[:, :, index][:, :, :, index]
        moved = moved_particles(block.detach(), own.detach())                      # (B, P)
        if not bool(moved.any()):
            return mean, cov
        factor = attached_factor(block[moved])                                      # (M, N, N)
        run = self.calls[t].gaussian[0].double()[moved]
        eps = torch.linalg.pinv(factor.detach()) @ (run - mean.detach()[moved]).unsqueeze(-1)
        mean = mean.clone()
        mean[moved] = mean[moved] + (factor @ eps).squeeze(-1)
        cov = torch.where(moved[..., None, None], torch.zeros((), dtype=cov.dtype), cov)
        return mean, cov

    def called(self, t: int, handed: Particles, log_weights, previous_log_weights, increment):
        """``(particles, log_weights, written, info)``: the detector's ``apply`` on ``handed`` with the run's generator
        state and the replay's memory; ``written``: whether the run took what it returned (a duck-typed ``novelty=``
        always, a detector where it fired, which must be where the run's fired)."""
        plan, call = self.plan, self.calls[t]
        streams, num = log_weights.shape
        log_weights = self.snapped(t, "log-weights", log_weights, call.handed_log_weights)
        previous_log_weights = self.snapped(t, "previous log-weights", previous_log_weights,
                                            call.previous_log_weights)
        increment = self.snapped(t, "a log-increment", increment, call.increment)
        memory = self.replayed_memory
        carried = {} if memory is None else dict(memory) if plan.duck else {"novelty_memory": memory}
        state = FilterState(t=t, streams=streams, num_particles=num, particles=None, log_weights=previous_log_weights,
                            log_evidence=torch.zeros(streams), generator_state=None, info=carried)
        generator = torch.Generator(device="cpu")
        generator.set_state(call.generator_state)
        particles, new_log_weights, info = plan.detector.apply(plan.program, handed, log_weights, call.frame,
                                                               generator, state, log_increment=increment)
        if plan.duck:
            written, self.replayed_memory = True, dict(info)
        else:
            fired = torch.as_tensor(info["novelty_fired"]).reshape(-1).expand(streams).cpu()
            if not torch.equal(fired, call.fired.expand(streams)):
                self._refuse(t, f"fires on streams {fired.nonzero().flatten().tolist()} where the run's fired on "
                                f"{call.fired.expand(streams).nonzero().flatten().tolist()}")
            written, self.replayed_memory = bool(fired.any()), info["novelty_memory"]
        return particles, new_log_weights.double() if written else log_weights, written, info

    def check(self, t: int, values: dict, gaussian: tuple | None, log_weights: torch.Tensor) -> None:
        """What the replay took from the hook is what the run left in the buffers (``tolerance``), else a
        ``ModelError`` naming the detector and the frame."""
        call, tolerance = self.calls[t], self.tolerance()
        for name in self.names():
            gap = _gap(values[name], call.values[name], tolerance)
            if gap > 0:
                self._refuse(t, f"leaves node {name!r} {gap:.3g} off the run's values")
        for what, value, run in zip(("Gaussian means", "Gaussian covariances"), gaussian or (), call.gaussian or ()):
            gap = _gap(value, run, tolerance)
            if gap > 0:
                self._refuse(t, f"leaves the particles' {what} {gap:.3g} off the run's")
        gap = _gap(log_weights, call.log_weights, tolerance)
        if gap > 0:
            self._refuse(t, f"leaves the log-weights {gap:.3g} off the run's")

    def _refuse(self, t: int, what: str, called: bool = True):
        name = type(self.plan.detector).__name__
        if not called:   # the replay before the hook is off the run: a fault of the replay, not of the detector
            raise ModelError(f"novelty={name} at frame {t}: its apply(), called again in the replay, {what}, so the "
                             f"replay cannot differentiate the run; msp.compile_reference differentiates it")
        raise ModelError(f"novelty={name} at frame {t}: its apply(), called again on the replayed particles with the "
                         f"run's generator state, {what}, so the replay cannot differentiate the run (does it draw "
                         f"from another generator than the one it is handed, or keep state outside its info?); "
                         f"msp.compile_reference differentiates it")


def _gap(value: torch.Tensor, expected: torch.Tensor, tolerance: float) -> float:
    """The largest difference of ``value`` from ``expected`` beyond ``tolerance * (1 + |expected|)``, 0 where every
    entry is within it (equal infinities, a zero weight, are no difference; NaN is an infinite one)."""
    value, expected = value.detach().double(), expected.double().to(value.device)
    difference = torch.where(value == expected, torch.zeros((), dtype=torch.float64), (value - expected).abs())
    difference = torch.nan_to_num(difference, nan=torch.inf)
    beyond = difference > tolerance * (1.0 + expected.abs().nan_to_num(posinf=0.0))
    return float(difference[beyond].max()) if bool(beyond.any()) else 0.0


def _copied(gaussian: tuple | None) -> tuple | None:
    return None if gaussian is None else tuple(g.clone() for g in gaussian)
