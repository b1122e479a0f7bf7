"""Declarative DBNs: spaces, CPD families, the network, specs and rendering."""
from .cpd import CPD, Attractor, Fn, Gaussian, Kinematic, LinearGaussian, ParentRef, Persist, Sticky, Table
from .dbn import DBN, Node, Structure
from .params import Param
from .spaces import Discrete, Real

__all__ = ["CPD", "DBN", "Attractor", "Discrete", "Fn", "Gaussian", "Kinematic", "LinearGaussian", "Node",
           "Param", "ParentRef", "Persist", "Real", "Sticky", "Structure", "Table"]
