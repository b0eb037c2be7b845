"""The artist's assembly and its world <-> model frame mapping.

The models work in the shape frame ([-0.5, 0.5]^3, docs/CONVENTIONS.md); the artist works at any
position and size. A ``Frame`` maps one to the other with a uniform scale and an offset, is
estimated once from the first assembly and then stored with it, so later calls (the next part,
a reroll, a replacement) continue in the same frame and results come back at the artist's scale.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


class AssemblyError(ValueError):
    """The assembly (or a request about it) cannot be used; the message says why."""


@dataclass(frozen=True)
class Frame:
    """``x_model = (x_world - origin) * scale``."""

    origin: tuple[float, float, float]
    scale: float

    def to_model(self, pts: np.ndarray) -> np.ndarray:
        return (np.asarray(pts, dtype=np.float64) - np.asarray(self.origin)) * self.scale

    def to_world(self, pts: np.ndarray) -> np.ndarray:
        return np.asarray(pts, dtype=np.float64) / self.scale + np.asarray(self.origin)

    def to_dict(self) -> dict:
        return {"origin": [float(v) for v in self.origin], "scale": float(self.scale)}

    @classmethod
    def from_dict(cls, d: dict) -> "Frame":
        return cls(tuple(float(v) for v in d["origin"]), float(d["scale"]))


@dataclass
class PartMesh:
    """One part in world coordinates (vertices already transformed by the object's matrix)."""

    verts: np.ndarray
    faces: np.ndarray
    label: str | None = None
    name: str | None = None

    def __post_init__(self) -> None:
        self.verts = np.asarray(self.verts, dtype=np.float64)
        self.faces = np.asarray(self.faces, dtype=np.int64)


@dataclass
class Assembly:
    parts: list[PartMesh] = field(default_factory=list)
    frame: Frame | None = None

    def without(self, index: int) -> "Assembly":
        if not 0 <= index < len(self.parts):
            raise AssemblyError(f"part index {index} is out of range: the assembly has "
                                f"{len(self.parts)} parts")
        return Assembly([p for i, p in enumerate(self.parts) if i != index], self.frame)

    def with_part(self, part: PartMesh) -> "Assembly":
        return Assembly([*self.parts, part], self.frame)
