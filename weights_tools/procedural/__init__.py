"""Procedural part-labelled shapes: chairs, airplanes and guitars (Z up, front -Y)."""
from __future__ import annotations

import numpy as np

from ..shapes import Shape
from . import airplane, chair, guitar

_GENERATORS = {"chair": chair.generate, "airplane": airplane.generate, "guitar": guitar.generate}
CATEGORIES: tuple[str, ...] = tuple(_GENERATORS)
# per category: label -> the parameter naming that part's type (a chair's "leg_type")
PART_TYPES: dict[str, dict[str, str]] = {"chair": chair.PART_TYPES, "airplane": airplane.PART_TYPES,
                                         "guitar": guitar.PART_TYPES}


def _plain(v):
    # Params must be plain JSON-able values (numpy scalars -> Python scalars).
    if isinstance(v, np.generic):
        return v.item()
    return v


def generate(category: str, seed: int, name: str | None = None) -> Shape:
    """One shape of ``category``, fully determined by ``seed``."""
    try:
        gen = _GENERATORS[category]
    except KeyError:
        raise ValueError(f"unknown category {category!r}; known: {', '.join(CATEGORIES)}") from None
    rng = np.random.default_rng(np.random.SeedSequence([int(seed)]))
    parts, params = gen(rng)
    params = {k: _plain(v) for k, v in params.items()}
    params["seed"] = int(seed)
    return Shape(name=name or f"{category}_{int(seed) % 10000:04d}", category=category,
                 parts=parts, params=params)


def derive_seed(seed: int, index: int) -> int:
    """Seed of shape ``index`` in a batch: depends only on (seed, index), not on the count."""
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1)[0])


def generate_many(category: str, count: int, seed: int) -> list[Shape]:
    """``count`` shapes; shape i is ``generate(category, derive_seed(seed, i))`` named by i."""
    return [generate(category, derive_seed(seed, i), name=f"{category}_{i:04d}") for i in range(count)]
