"""The Kalman bank on slice programs: the Rao-Blackwellised program run once per configuration.

``msp.exact`` runs the batched bank (``exact_bank.py``) for every model this bank covers, discrete
*input* nodes included (the maps picked frame by frame, ``F[k_t]``, ``F[k_t, k_{t-1}]``; an observed
discrete node's table or a discrete latent's prior read at each stream's value). This bank is the
independent implementation the batched bank is tested against (``SwitchTimeBank(..., kalman_bank=False)``,
``tests/test_bank_discrete_inputs.py``). Every
joint configuration ``k`` of the static discrete latents runs one Kalman filter in the
square-root kernels of ``inference/gaussian.py`` with prior weight ``p(k)``, never
resampled, so ``marginal`` and ``log_evidence = log sum_k p(k) p(obs | k)`` are exact.

Shapes: ``B`` streams, ``K`` configurations (the "particles" of ``SMCEngine``).
"""
from __future__ import annotations

import torch

from ..errors import ModelError
from ..graph.dbn import DBN
from ..graph.spaces import Discrete
from ..inference.smc import SMCEngine
from .planning import plan_slices, slice0_configurations, stratified_allocation


class ProgramBank:
    """Exact filtering for conditionally linear-Gaussian DBNs with static discrete latents (see module)."""

    method = "kalman_bank"

    def __init__(self, net: DBN, dtype=torch.float64):
        structure = net.validate()
        discrete = [n for n in structure.latent if isinstance(net.nodes[n].space, Discrete)]
        missing = [n for n in discrete if n not in structure.slice0]
        if missing:
            raise ModelError(f"node {missing[0]!r} has no slice-0 value; the Kalman bank needs every discrete "
                             f"latent in slice 0")
        # Positive-prior configurations only, node by node; a prior that reads a discrete input keeps those
        # positive under some value of it (the per-node engine weighs each stream's at its own).
        configs = slice0_configurations(net, inputs=True)
        num_configs = next(iter(configs.values())).shape[0] if configs else 1
        if num_configs > 200_000:
            raise ModelError(f"the Kalman bank would need {num_configs:,} filters (more than 200,000; discrete "
                             f"latents {discrete}); use SMC instead")
        uncovered = sorted(set(discrete) - set(configs))
        if uncovered:
            raise ModelError(f"node {uncovered[0]!r} depends on an observed node in slice 0, so the Kalman bank "
                             f"cannot enumerate it; use SMC")
        allocation = stratified_allocation(net, num_configs, inputs=True)
        program = plan_slices(net, "rao_blackwell", dtype=dtype, allocation=allocation)
        self.net, self.num_configs = net, num_configs
        # One particle per configuration, never resampled: the weights are exact.
        self.engine = SMCEngine(program, num_configs, ess_threshold=0.0, on_collapse="continue")

    def run(self, observations: dict, progress: bool = False):
        result = self.engine.run(observations, progress=progress)
        result.method = self.method
        return result

