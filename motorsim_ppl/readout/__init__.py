"""Readouts: what an engine's posterior says about the demonstrator (which action, goal or intention, and when)."""
from .recognition import Recognition, leaders, recognize

__all__ = ["Recognition", "leaders", "recognize"]
