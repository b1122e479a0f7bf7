"""Value spaces of DBN nodes: ``Discrete(card)`` and ``Real(dim)``."""
from __future__ import annotations

from dataclasses import dataclass

from ..errors import ModelError


@dataclass(frozen=True)
class Discrete:
    """A categorical node taking values ``0 .. card-1``; event shape ``()``."""

    card: int

    def __post_init__(self):
        if not isinstance(self.card, int) or isinstance(self.card, bool) or self.card < 1:
            raise ModelError(f"Discrete(card) needs a positive integer cardinality, got {self.card!r}")

    @property
    def event_shape(self) -> tuple[int, ...]:
        return ()

    def to_spec(self) -> dict:
        return {"type": "Discrete", "card": self.card}


@dataclass(frozen=True)
class Real:
    """A real vector node of dimension ``dim``; event shape ``(dim,)``."""

    dim: int

    def __post_init__(self):
        if not isinstance(self.dim, int) or isinstance(self.dim, bool) or self.dim < 1:
            raise ModelError(f"Real(dim) needs a positive integer dimension, got {self.dim!r}")

    @property
    def event_shape(self) -> tuple[int, ...]:
        return (self.dim,)

    def to_spec(self) -> dict:
        return {"type": "Real", "dim": self.dim}


def space_from_spec(spec: dict):
    kinds = {"Discrete": lambda s: Discrete(int(s["card"])), "Real": lambda s: Real(int(s["dim"]))}
    if spec.get("type") not in kinds:
        raise ModelError(f"unknown space type {spec.get('type')!r}; expected 'Discrete' or 'Real'")
    return kinds[spec["type"]](spec)
