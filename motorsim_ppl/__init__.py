"""motorsim-ppl: motor simulation as sequential Monte Carlo over coupled internal models.

Declare a dynamic Bayesian network, compile it into a vectorised torch SMC
sampler, compare with exact inference, and read out which internal model
(action, goal, intention) explains what is observed (Dindo, Zambuto & Pezzulo,
IJCAI 2011).
"""
from . import cpd, inference, io
from .compiler.calibrate import diagnose
from .compiler.compile import CompiledSMC, compile, compile_reference
from .compiler.exact import exact
from .errors import DegeneracyWarning, InferenceError, ModelError
from .experiments.compare import compare
from .graph import DBN, Discrete, Param, Real
from .graph.simulate import simulate
from .interop.pyro import to_pyro
from .learning import Fit, fit
from .readout.recognition import Recognition, recognize

__version__ = "0.1.0"

__all__ = ["DBN", "CompiledSMC", "DegeneracyWarning", "Discrete", "Fit", "InferenceError", "ModelError", "Param",
           "Real", "compile", "compile_reference", "cpd", "exact", "compare", "diagnose", "fit", "inference", "io",
           "Recognition", "recognize", "simulate", "to_pyro", "__version__"]
