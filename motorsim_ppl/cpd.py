"""CPD families (``from motorsim_ppl import cpd``); defined in :mod:`motorsim_ppl.graph.cpd`."""
from .graph.cpd import CPD, Attractor, Fn, Gaussian, Kinematic, LinearForm, LinearGaussian, Persist, Sticky, Table

__all__ = ["CPD", "Attractor", "Fn", "Gaussian", "Kinematic", "LinearForm", "LinearGaussian", "Persist", "Sticky",
           "Table"]
