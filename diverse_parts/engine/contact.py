"""Contact snap: a suggested part that stops just short of the assembly is moved onto it.

The placement heads are accurate to about a voxel at 64^3 and the implicit decoder's surface sits
slightly inside the voxel decoder's, so a part meant to touch the assembly (a back on a seat,
legs under it) often floats 1-3 voxels away. Within ``max_gap`` voxels we translate the part
along the shortest gap until it touches (one voxel away, or one voxel deep if it cannot touch
otherwise) and keep the move only if the part then overlaps the assembly by at most
``max_overlap`` of its volume. Larger gaps are left alone: they are either real placement misses
or parts that attach to something not built yet (a guitar head before its neck).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from .voxelize import VoxelizeError, voxelize

BOX = ((-0.5,) * 3, (0.5,) * 3)


@dataclass
class ContactField:
    """The assembly's distance field at the grid resolution, computed once per round."""
    grid: np.ndarray      # bool [R, R, R], the assembly in the shape frame
    distance: np.ndarray  # float [R, R, R]: voxel distance to the nearest assembly voxel
    nearest: np.ndarray   # int [3, R, R, R]: that voxel's index

    @classmethod
    def of(cls, grid: np.ndarray) -> "ContactField":
        g = np.asarray(grid, bool)
        if not g.any():
            return cls(g, np.full(g.shape, np.inf), np.zeros((3,) + g.shape, np.int64))
        dist, idx = ndimage.distance_transform_edt(~g, return_indices=True)
        return cls(g, dist, idx)


def _grid(verts: np.ndarray, faces: np.ndarray, res: int) -> np.ndarray:
    try:
        return voxelize(verts, faces, res, *BOX, allow_empty=True)
    except VoxelizeError:
        return np.zeros((res,) * 3, bool)


def gap_and_overlap(field: ContactField, part: np.ndarray) -> tuple[float, float]:
    """(voxel distance from the part to the assembly, 0 if they share voxels; fraction of the
    part's voxels inside the assembly)."""
    n = int(part.sum())
    if n == 0 or not field.grid.any():
        return float("inf"), 0.0
    return float(field.distance[part].min()), float((part & field.grid).sum()) / n


def detached_pieces(field: ContactField, verts: np.ndarray, faces: np.ndarray) -> int:
    """Pieces (26-connected, at the field's resolution) of the part that do not touch the
    assembly: a leg broken in two leaves its lower half floating."""
    part = _grid(verts, faces, field.grid.shape[0])
    lab, n = ndimage.label(part, np.ones((3, 3, 3)))
    if n == 0 or not field.grid.any():
        return 0
    near = ndimage.minimum(field.distance, lab, index=np.arange(1, n + 1))
    return int((np.asarray(near) > 1.0).sum())


def snap_shift(field: ContactField, verts: np.ndarray, faces: np.ndarray, max_gap: float,
               max_overlap: float) -> tuple[np.ndarray, float]:
    """``(shift, gap)``: the translation (shape frame, [3]) that brings the part at ``verts``
    (shape frame) into contact with the assembly — zeros when it already touches, is too far,
    or cannot touch without overlapping more than ``max_overlap`` — and the part's voxel gap to
    the assembly after it (<= 1: touching; inf: empty part or assembly)."""
    res = field.grid.shape[0]
    part = _grid(verts, faces, res)
    gap, _ = gap_and_overlap(field, part)
    if not np.isfinite(gap) or gap <= 1.0 or gap > max_gap:
        return np.zeros(3), gap
    cells = np.argwhere(part)
    k = int(np.argmin(field.distance[part]))
    p = cells[k]
    a = field.nearest[(slice(None),) + tuple(p)]
    v = (a - p).astype(np.float64)
    for depth in (1.0, 0.0):  # stop one voxel short; else meet it
        shift = v * (gap - depth) / gap / res
        moved = _grid(verts + shift, faces, res)
        g2, ov = gap_and_overlap(field, moved)
        if g2 <= 1.0 and ov <= max_overlap:
            return shift, g2
    return np.zeros(3), gap
