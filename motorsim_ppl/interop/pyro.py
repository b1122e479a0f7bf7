"""The same declaration under Pyro's own machinery: ``msp.to_pyro(net) -> (model, guide)``.

``pyro.infer.SMCFilter`` drives objects with ``init(state, obs)`` and
``step(state, obs)``; it traces the guide, replays the model on the guide's
draws and weights each particle by ``log p(model) - log q(guide)``. Here the
model calls ``pyro.sample`` once per node with the node's CPD distribution
(``cpd.distribution(parents)``) and ``obs=`` for observed nodes, and the guide
draws every latent from the same CPDs (the bootstrap proposal), so the weight
increment is the observations' log-likelihood, as in ``msp.compile(...,
proposal="bootstrap")``.

>>> import numpy as np, torch, pyro, motorsim_ppl as msp
>>> from pyro.infer import SMCFilter
>>> from motorsim_ppl.models import reaching
>>> model, guide = msp.to_pyro(reaching.build(np.array([[0.3, 0.3], [-0.3, 0.3]])))
>>> smc = SMCFilter(model, guide, num_particles=100, max_plate_nesting=0)
>>> smc.init({"z": torch.zeros(2)}); smc.step({"z": torch.tensor([0.01, 0.01])})
>>> tuple(smc.state["i"].shape)
(100,)

Shapes: SMCFilter vectorises its ``P`` particles with a plate at dim ``-1``
(``max_plate_nesting=0``), so every value in ``state`` is ``(P, *E)`` and every
distribution is batched over ``(P,)`` (a parentless CPD's distribution is
broadcast by the plate). One stream per filter (``B = 1``).

Missing observations (``NaN`` in a real frame, ``-1`` in a discrete one): the
node is then *sampled* from its CPD by model and guide alike, so it adds no
weight -- the step predicts without reweighting, as in the compiled engine.
Discrete CPDs give ``torch.distributions.Categorical``, which clamps
probabilities to ``eps``: a zero-probability value gets a log-probability of
about ``-36`` rather than ``-inf`` (irrelevant for the parity checks here; the
compiled engine keeps zeros exact).
"""
from __future__ import annotations

import pyro
import torch
from pyro.distributions.torch_distribution import TorchDistribution, TorchDistributionMixin

from ..errors import ModelError
from ..graph.dbn import DBN
from ..graph.spaces import Discrete

_NO_SAMPLE_SHAPE = torch.Size()


class PyroSlices:
    """The per-slice CPDs of a DBN in Pyro's terms; shared by ``PyroModel`` and ``PyroGuide``.

    ``kept`` are the nodes whose value ``state`` carries to the next slice:
    every latent, plus observed nodes that some CPD reads at lag 1.
    """

    def __init__(self, net: DBN, dtype=torch.float32):
        if not isinstance(net, DBN):
            raise ModelError(f"to_pyro() needs an msp.DBN, got {type(net).__name__}")
        structure = net.validate()
        self.net, self.dtype = net, dtype
        self.observed = frozenset(structure.observed)
        self.inputs = frozenset(structure.inputs)   # read from obs like an observation, never sampled
        self.spaces = {n: node.space for n, node in net.nodes.items()}
        self.orders = {True: structure.slice0, False: structure.step_order}
        self.cpds = {True: {n: net.nodes[n].slice0_cpd().cast(dtype) for n in structure.slice0},
                     False: {n: net.nodes[n].step_cpd().cast(dtype) for n in structure.step_order}}
        lagged = {ref.name for cpd in self.cpds[False].values() for ref in cpd.parents if ref.lag}
        self.kept = [n for n in structure.step_order if n not in self.observed or n in lagged]

    def observation(self, name: str, obs: dict):
        """The observed value of ``name`` in this frame, or ``None`` when it is missing."""
        if name not in obs:
            raise ModelError(f"to_pyro: no observation for observed node {name!r} in this frame; pass "
                             f"{{{name!r}: value}} (NaN / -1 marks a missing frame)")
        value = torch.as_tensor(obs[name])
        space = self.spaces[name]
        if isinstance(space, Discrete):
            if value.dim() != 0:
                raise ModelError(f"to_pyro: observation of node {name!r} has shape {tuple(value.shape)}; "
                                 f"expected () (one frame of one stream)")
            return None if int(value) < 0 else value.long()
        if tuple(value.shape) != (space.dim,):
            raise ModelError(f"to_pyro: observation of node {name!r} has shape {tuple(value.shape)}; "
                             f"expected ({space.dim},) (one frame of one stream)")
        value = value.to(self.dtype)
        missing = torch.isnan(value)
        if bool(missing.any()) and not bool(missing.all()):
            where = missing.nonzero().flatten().tolist()
            raise ModelError(f"to_pyro: observation of node {name!r} has coordinates {where} "
                             f"missing (NaN) and others present; the Pyro bridge takes whole frames only (all NaN "
                             f"for missing): use msp.compile or msp.exact, which condition on the present coordinates")
        return None if bool(missing.any()) else value

    def _input(self, name: str, obs: dict):
        """An input's value this frame: given, never sampled, no likelihood term."""
        if name not in obs:
            raise ModelError(f"to_pyro: no value for input node {name!r} in this frame; pass {{{name!r}: value}}")
        value = self.observation(name, obs)
        if value is None:
            raise ModelError(f"to_pyro: input node {name!r} is missing (NaN / -1) in this frame; an input has no "
                             f"distribution to fall back on, so give its value in every frame")
        return value

    def run_slice(self, state, obs: dict, first: bool, record: bool) -> None:
        """``pyro.sample`` every node of one slice in topological order.

        ``record`` (the model) writes the kept values into ``state``; the guide
        only reads it (SMCFilter locks the state while tracing the guide) and
        skips observed nodes that are present.
        """
        if not isinstance(obs, dict):
            raise ModelError(f"to_pyro: obs must be one frame's {{name: tensor}}, got {type(obs).__name__}")
        values: dict = {}
        for name in self.orders[first]:
            cpd = self.cpds[first][name]
            parents = [values[ref.name] if ref.lag == 0 else state[ref.name] for ref in cpd.parents]
            if name in self.inputs:
                values[name] = self._input(name, obs)
                continue
            observed = self.observation(name, obs) if name in self.observed else None
            if observed is not None and not record:
                values[name] = observed
                continue
            values[name] = pyro.sample(name, as_pyro(cpd.distribution(parents)), obs=observed)
        if record:
            for name in self.kept:
                if name in values:
                    state[name] = _per_particle(values[name], state, self.spaces[name])


class TorchAsPyro(TorchDistribution):
    """A plain ``torch.distributions`` object usable at a ``pyro.sample`` site.

    Pyro needs its own distribution classes (callable, with ``expand`` for
    plate broadcasting); the CPDs return torch ones, and ``Fn`` may return either.
    """

    arg_constraints: dict = {}

    def __init__(self, base: torch.distributions.Distribution):
        self.base = base
        super().__init__(base.batch_shape, base.event_shape, validate_args=False)

    @property
    def support(self):
        return self.base.support

    @property
    def has_rsample(self) -> bool:
        return self.base.has_rsample

    def sample(self, sample_shape=_NO_SAMPLE_SHAPE):
        return self.base.sample(sample_shape)

    def rsample(self, sample_shape=_NO_SAMPLE_SHAPE):
        return self.base.rsample(sample_shape)

    def log_prob(self, value):
        return self.base.log_prob(value)

    def expand(self, batch_shape, _instance=None):
        return TorchAsPyro(self.base.expand(torch.Size(batch_shape)))


def as_pyro(distribution):
    """``distribution`` itself when Pyro already knows it, else wrapped in ``TorchAsPyro``."""
    return distribution if isinstance(distribution, TorchDistributionMixin) else TorchAsPyro(distribution)


def _per_particle(value: torch.Tensor, state, space) -> torch.Tensor:
    """SMCState needs a leading particle dim: broadcast observed (unbatched) values to ``(P, *E)``."""
    event = () if isinstance(space, Discrete) else (space.dim,)
    return value.expand(state._num_particles, *event).contiguous()


class SliceRunner:
    """Runs the DBN's slices inside Pyro's SMCFilter: ``record`` says whether sites are observed (model) or sampled
    (guide)."""

    record = True

    def __init__(self, slices: PyroSlices):
        self.slices = slices

    def init(self, state, obs: dict) -> None:
        self.slices.run_slice(state, obs, first=True, record=self.record)

    def step(self, state, obs: dict) -> None:
        self.slices.run_slice(state, obs, first=False, record=self.record)


class PyroModel(SliceRunner):
    """The DBN as a Pyro model: CPD distributions, ``obs=`` for observed nodes."""

    record = True


class PyroGuide(SliceRunner):
    """The bootstrap proposal: every latent drawn from its CPD given the particles' parents."""

    record = False


def to_pyro(net: DBN, dtype=torch.float32) -> tuple[PyroModel, PyroGuide]:
    """``(model, guide)`` objects for ``pyro.infer.SMCFilter``, built from the declaration.

    Parameters
    ----------
    net : the DBN (validated here).
    dtype : floating dtype of the real CPD parameters (float32, as ``msp.compile``).

    Returns
    -------
    model, guide : objects with ``init(state, obs)`` / ``step(state, obs)``; ``obs`` is one
        frame ``{name: tensor}``; ``state[name]`` holds every latent node's values ``(P, *E)``.
    """
    slices = PyroSlices(net, dtype)
    return PyroModel(slices), PyroGuide(slices)


def posterior_marginal(smc_filter, name: str, card: int) -> torch.Tensor:
    """Filtering marginal ``(card,)`` of discrete node ``name`` from an SMCFilter's particles and weights."""
    empirical = smc_filter.get_empirical()[name]
    log_probs = torch.stack([empirical.log_prob(torch.tensor(k)) for k in range(card)])
    return torch.exp(log_probs.double())


__all__ = ["PyroGuide", "TorchAsPyro", "as_pyro", "PyroModel", "PyroSlices", "posterior_marginal", "to_pyro"]
