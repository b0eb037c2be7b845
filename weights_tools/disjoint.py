"""Parts made disjoint, as the paper's data is: each voxel of a shape belongs to one part.

PQ-NET's format, the paper's data, cuts its parts out of one labelled shape grid
(``shape_voxel64`` holds one part index per voxel, and each part's box is its voxels' box; the
PartNet fixtures in ``../shared/data`` show it), so its parts never pass into each other.
Procedural parts are unions of primitives that do: a guitar neck's heel is sunk into the body,
and a wing's root lies inside the fuselage. The evaluation's positioning count (the placed part
overlaps the rest by at most 10 % of its volume) assumes the paper's kind: our real parts
fail it 1.1 (guitar) and 2.4 (airplane) times in 4 (docs/RESULTS.md, session 36).

``disjoint_parts`` gives each part only what lies outside every part ranked before it (by label
order: a body keeps the neck's heel, a neck the head's overlap). The shape's union is unchanged;
a part that loses anything is re-meshed from its cut occupancy at the dataset's fine resolution.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
from scipy import ndimage

from diverse_parts.engine.meshing import grid_to_mesh
from diverse_parts.engine.voxelize import voxelize, voxelize_meshes

Mesh = tuple[np.ndarray, np.ndarray]


class PartSwallowed(ValueError):
    """A part lies wholly inside parts ranked before it: nothing of it is left."""


def part_box(verts: np.ndarray, res: int) -> tuple[np.ndarray, np.ndarray]:
    """The cube around the part's bounding box, one voxel of ``res`` wider on every side (so
    the cut occupancy meshes closed), as (lo, hi)."""
    lo, hi = verts.min(0), verts.max(0)
    half = (hi - lo).max() / 2 * (1 + 2 / (res - 2))
    c = (lo + hi) / 2
    return c - half, c + half


def disjoint_parts(meshes: Sequence[Mesh], ranks: Sequence[int], res: int = 128,
                   min_share: float = 0.005) -> list[Mesh]:
    """Each part's mesh minus the parts before it in (rank, index) order.

    ``meshes``: (verts, faces) per part, one frame for all. A part whose cut is at most
    ``min_share`` of its cells (parts that only touch) keeps its own mesh; pieces of a cut part
    under ``min_share`` of what is left are dropped (slivers of a voxel along a seam). Raises
    ``PartSwallowed`` naming the part index when nothing of a part is left."""
    order = sorted(range(len(meshes)), key=lambda i: (ranks[i], i))
    out: list[Mesh] = []
    for i, (v, f) in enumerate(meshes):
        v = np.asarray(v, np.float64)
        before = [meshes[j] for j in order[:order.index(i)]]
        if not before:
            out.append((v, np.asarray(f)))
            continue
        lo, hi = part_box(v, res)
        inside = voxelize(v, f, res, lo, hi)
        others = voxelize_meshes(before, res, lo, hi, allow_empty=True)
        cut = inside & others
        if cut.sum() <= min_share * inside.sum():
            out.append((v, np.asarray(f)))
            continue
        own = inside & ~others
        lab, n = ndimage.label(own)
        if n:
            sizes = np.bincount(lab.ravel(), minlength=n + 1)[1:]
            own = np.isin(lab, 1 + np.flatnonzero(sizes >= min_share * sizes.sum()))
        if not own.any():
            raise PartSwallowed(f"part {i} lies wholly inside the parts before it")
        out.append(grid_to_mesh(own, lo, hi))
    return out
