"""Tensor-level inference engines; nothing here imports ``motorsim_ppl.graph``."""
from . import gaussian, resampling
from .novelty import ESSNovelty, KLNovelty, NoveltyDetector, ParticleKLNovelty, SurpriseNovelty
from .results import FilterResult
from .smc import FilterState, Particles, SMCEngine

__all__ = ["ESSNovelty", "FilterResult", "FilterState", "KLNovelty", "NoveltyDetector", "ParticleKLNovelty",
           "Particles", "SMCEngine", "SurpriseNovelty", "gaussian", "resampling"]
