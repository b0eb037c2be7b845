"""PSN training pairs: (partial assembly of a shape, a remaining part of the same shape).

For a shape with n parts, an assembly is a set of 1..n-1 DISTINCT parts (a bitmask of the
shape's local part indices) and the target is a DISTINCT part not in it. The assembly volume is
the union (logical OR) of the parts' placed grids, never a sum (the published code drew parts
with replacement and summed the volumes). Pairs exist for both splits and are seeded.

With n <= 4 the enumeration is small (n = 4: 28 pairs, n = 3: 9), so by default every
(subset, target) combination is used; ``max_per_shape`` subsamples them per shape, seeded.
"""
from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

import numpy as np


def _get(dataset, group: str, name: str):
    """Array ``name`` of the dataset: an attribute, or an item of ``dataset.<group>`` (parts /
    shapes npz contents), so this works with the loader object and a plain test double."""
    if hasattr(dataset, name):
        return getattr(dataset, name)
    g = getattr(dataset, group, None)
    if g is not None:
        return g[name] if not hasattr(g, name) else getattr(g, name)
    raise AttributeError(f"dataset has no {name!r} (nor {group}.{name})")


def split_shape_indices(dataset, split: str) -> np.ndarray:
    """Shape indices of ``split`` ("train"/"test") from meta["split"]; ids may be shape indices
    or shape names."""
    meta = dataset.meta
    ids = list(meta["split"][split])
    if all(isinstance(i, (int, np.integer)) for i in ids):
        return np.asarray(ids, dtype=np.int64)
    names = [str(n) for n in _get(dataset, "shapes", "name")]
    pos = {n: i for i, n in enumerate(names)}
    return np.asarray([pos[str(i)] for i in ids], dtype=np.int64)


@dataclass
class Pairs:
    shape_index: np.ndarray    # int64 [M]
    assembly_mask: np.ndarray  # int64 [M], bit j set = local part j of the shape is placed
    target_part: np.ndarray    # int64 [M], GLOBAL part index (row of parts.npz)
    part_ptr: np.ndarray       # int64 [S+1], copied from the dataset for index arithmetic
    split: str
    seed: int

    def __len__(self) -> int:
        return int(self.shape_index.shape[0])

    def assembly_parts(self, i: int) -> list[int]:
        """Global part indices in assembly i."""
        s = int(self.shape_index[i])
        base = int(self.part_ptr[s])
        n = int(self.part_ptr[s + 1]) - base
        m = int(self.assembly_mask[i])
        return [base + j for j in range(n) if m >> j & 1]


def enumerate_shape_pairs(n: int) -> list[tuple[int, int]]:
    """All (assembly bitmask, target local index) for a shape with n parts."""
    out = []
    for k in range(1, n):
        for sub in combinations(range(n), k):
            mask = sum(1 << j for j in sub)
            out += [(mask, t) for t in range(n) if t not in sub]
    return out


def make_pairs(dataset, split: str, seed: int, max_per_shape: int | None = None) -> Pairs:
    """Pairs of one split, in a seeded random order."""
    rng = np.random.default_rng(seed)
    part_ptr = np.asarray(_get(dataset, "shapes", "part_ptr"), dtype=np.int64)
    sh, mk, tg = [], [], []
    for s in split_shape_indices(dataset, split):
        base, n = int(part_ptr[s]), int(part_ptr[s + 1] - part_ptr[s])
        combos = enumerate_shape_pairs(n)
        if max_per_shape is not None and len(combos) > max_per_shape:
            combos = [combos[i] for i in rng.choice(len(combos), max_per_shape, replace=False)]
        for mask, t in combos:
            sh.append(s)
            mk.append(mask)
            tg.append(base + t)
    order = rng.permutation(len(sh))
    return Pairs(np.asarray(sh, np.int64)[order], np.asarray(mk, np.int64)[order],
                 np.asarray(tg, np.int64)[order], part_ptr, split, seed)


def unpack_grid(packed: np.ndarray, res: int) -> np.ndarray:
    """One bit-packed grid row -> bool [res, res, res] (``grid[x, y, z]``)."""
    return np.unpackbits(np.asarray(packed, np.uint8), count=res ** 3).astype(bool).reshape(res, res, res)


def _resolution(dataset) -> int:
    if hasattr(dataset, "resolution"):
        return int(dataset.resolution)
    meta = getattr(dataset, "meta", {}) or {}
    return int(meta.get("resolution", meta.get("R", 64)))


def _grids(dataset, method: str, packed_name: str, parts: np.ndarray) -> np.ndarray:
    """bool [k, R, R, R] grids of global part indices: the loader's ``placed_grids`` /
    ``part_grids`` methods (weights_tools.dataset.Dataset), else the bit-packed arrays."""
    fn = getattr(dataset, method, None)
    if callable(fn):
        return np.asarray(fn(np.asarray(parts, np.int64)), dtype=bool)
    res = _resolution(dataset)
    packed = _get(dataset, "parts", packed_name)
    return np.stack([unpack_grid(packed[int(p)], res) for p in parts]) if len(parts) else \
        np.zeros((0, res, res, res), bool)


def assembly_volumes(dataset, pairs: Pairs, idx) -> np.ndarray:
    """Union grids bool [k, R, R, R] of the assemblies ``pairs[idx]``."""
    res = _resolution(dataset)
    idx = np.atleast_1d(np.asarray(idx))
    members = [pairs.assembly_parts(int(i)) for i in idx]
    uniq = np.unique(np.concatenate([np.asarray(m, np.int64) for m in members])) if len(idx) else \
        np.zeros(0, np.int64)
    grids = _grids(dataset, "placed_grids", "placed_grid", uniq)  # each part unpacked once
    row = {int(p): r for r, p in enumerate(uniq)}
    out = np.zeros((len(idx), res, res, res), dtype=bool)
    for r, m in enumerate(members):
        for p in m:
            out[r] |= grids[row[p]]  # union (logical OR), never a sum
    return out


def part_grids(dataset, part_indices) -> np.ndarray:
    """Normalised part grids bool [k, R, R, R] of global part indices."""
    return _grids(dataset, "part_grids", "part_grid", np.atleast_1d(np.asarray(part_indices, np.int64)))
