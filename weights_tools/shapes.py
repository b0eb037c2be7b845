"""In-memory shapes made of labelled part meshes: what generators and importers produce."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Part:
    label: str
    verts: np.ndarray  # float64 [V, 3], any units, Z up, front -Y
    faces: np.ndarray  # int64 [F, 3], outward-facing triangles


@dataclass
class Shape:
    name: str
    category: str
    parts: list[Part] = field(default_factory=list)
    params: dict = field(default_factory=dict)  # generator parameters, for variety checks

    @property
    def labels(self) -> list[str]:
        return [p.label for p in self.parts]


LABELS: dict[str, tuple[str, ...]] = {
    "chair": ("seat", "back", "legs", "arms"),
    "airplane": ("body", "wings", "tail", "engines"),
    "guitar": ("body", "neck", "head"),
}
