"""Tensor-level inference engines; nothing here imports ``motorsim_ppl.graph``."""
from . import gaussian, resampling
from .results import FilterResult
from .smc import FilterState, Particles, SMCEngine

__all__ = ["FilterResult", "FilterState", "Particles", "SMCEngine", "gaussian", "resampling"]
