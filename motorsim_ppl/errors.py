"""Domain exceptions.

``ModelError`` is raised for anything wrong with a declaration or with the data
handed to a compiled model (it subclasses ``ValueError``); ``InferenceError`` is
raised when inference itself fails, e.g. evidence that no particle can explain.
Messages always name the node, parent, frame or shape at fault and the fix.
"""


class ModelError(ValueError):
    """A bad declaration, or observations that do not fit the declaration."""


class InferenceError(RuntimeError):
    """Inference failed on valid input (e.g. every particle has zero weight)."""


class DegeneracyWarning(UserWarning):
    """A particle filter degenerated (weights collapsed or evidence far outside the model's predictive).

    Issued by ``CompiledSMC.run`` / ``smooth`` and ``msp.diagnose``; the message names the
    frames and the remedies (``inference/diagnostics.py``). Silence it with
    ``warnings.simplefilter("ignore", msp.DegeneracyWarning)`` where degeneracy is expected.
    """
