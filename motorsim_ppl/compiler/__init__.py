"""The compile stage: the only package that reads a declared DBN (``graph``) and builds engines (``inference``).

Pipeline: declaration (``graph/``) -> **compiler** -> engine (``inference/``) -> readouts (``readout/``).

* ``planning`` / ``bank_plan`` / ``fused_plan`` / ``programs`` analyse the declaration once:
  which blocks are Gaussian, which latents are static, which method qualifies, and the per-slice kernels;
* ``observations`` checks the data a user passes against the declared spaces;
* ``compile`` (``msp.compile``) and ``exact`` (``msp.exact``) choose and build an engine; ``compile_reference``
  builds the per-node engine the planned kernels are tested against;
* ``exact_bank`` / ``imm_bank_engine`` / ``program_bank`` wrap the tensor-level exact recursions for a declaration;
* ``calibrate`` (``msp.diagnose``) checks a run against evidence simulated from the declaration.
"""
from .compile import CompiledSMC, compile, compile_reference
from .exact import exact

__all__ = ["CompiledSMC", "compile", "compile_reference", "exact"]
