"""Learning internal models from demonstrations: ``msp.Param`` values fitted by ``msp.fit``."""
from ..graph.params import Param
from .data import Demonstrations, demonstrations, redeclare
from .fit import Fit, FitDivergedError, Objective, fit, learnable

__all__ = ["Demonstrations", "Fit", "FitDivergedError", "Objective", "Param", "demonstrations", "fit", "learnable",
           "redeclare"]
