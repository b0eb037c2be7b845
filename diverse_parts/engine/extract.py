"""Coarse-to-fine surface extraction from an implicit field.

Dense evaluation of a 64^3 (or 128^3) grid is the method's slowest step on a CPU. The field is
evaluated on a coarse grid first; each finer level evaluates only the cells within a band
around the coarse surface and fills the rest from the coarse values, which are far from the
iso-level there. Occupied components much smaller than the part's largest one (floating blobs
the decoder leaves around a chair back, detached bits near a tail) are dropped, and the result is
meshed by marching cubes over the whole fine grid, so the mesh is closed even where the part
touches the box.
"""
from __future__ import annotations

from typing import Callable

import numpy as np
from scipy import ndimage

from .meshing import grid_to_mesh
from .voxelize import voxel_centers

FieldFn = Callable[[np.ndarray], np.ndarray]  # points [M, 3] -> occupancy probability [M]

_BOX_LO, _BOX_HI = (-0.5,) * 3, (0.5,) * 3

COARSE = 16  # the first grid read

# A decoded part sometimes comes out fragmented: a main slab plus small floating blobs, detached
# specks near an airplane tail or a wing tip. Occupied components (26-connected voxels) smaller
# than this fraction of the part's largest component are dropped before meshing. It is a
# fraction of the largest, not "keep only the largest": one part can legitimately be several
# similar-sized pieces (a chair's 4 legs, a pair of wings or arms), and each of those is far
# above 5 % of the biggest one, while the decoder's stray blobs are far below it.
MIN_COMPONENT_FRACTION = 0.05
_CONNECTIVITY_26 = np.ones((3, 3, 3), dtype=bool)


def evaluate_coarse_to_fine(field: FieldFn, resolution: int = 64, coarse: int = COARSE,
                            level: float = 0.5, band: int = 1, hint: np.ndarray | None = None
                            ) -> tuple[np.ndarray, dict]:
    """Field values on a ``resolution``^3 grid over the part box [-0.5, 0.5]^3.

    Returns (values float32 [R, R, R], stats) where stats counts the points evaluated.
    ``resolution`` must be ``coarse`` times a power of two. ``hint``: optional bool
    ``[coarse]^3`` of cells that may hold the part even where the coarse field says empty (the
    PCN's voxel reconstruction), refined at every level: parts thinner than a coarse cell (a
    guitar neck, chair legs) otherwise lose whatever falls between the coarse centres.
    """
    if hint is not None and hint.shape != (coarse,) * 3:
        raise ValueError(f"hint must be {coarse}^3, got {hint.shape}")
    if resolution < coarse or resolution % coarse or (resolution // coarse) & (
            resolution // coarse - 1):
        raise ValueError(f"resolution {resolution} must be {coarse} times a power of two")
    values = field(voxel_centers(coarse, _BOX_LO, _BOX_HI).reshape(-1, 3)).reshape(
        (coarse,) * 3).astype(np.float32)
    evaluated = values.size
    res = coarse
    while res < resolution:
        inside = values > level
        # Cells on either side of the surface, grown by `band` cells: only there can the
        # finer surface differ from the coarse one.
        near = ndimage.binary_dilation(inside, iterations=band) & ~ndimage.binary_erosion(
            inside, iterations=band, border_value=0)
        # Structures thinner than a coarse cell may fall between coarse centres; they still
        # raise the field there, so uncertain outside cells are refined too (inside cells
        # away from the surface are certain: refining them only costs time).
        near |= (values > 0.5 * level) & ~inside
        # The hint's cells, and one more cell of margin, are refined at every level: the
        # trained decoders' fields are not smooth at a cell's scale, and with the hint at the
        # coarse level only and no margin before the last one, the 64^3 read of the shipped
        # decoders' test parts lost up to a quarter of a chair leg's voxels (session 18: chair
        # decoder IoU 0.785 against 0.793 read at every centre; with both, no voxel of 80
        # chair and airplane test parts differs).
        if hint is not None:
            k = res // coarse
            near |= hint.repeat(k, 0).repeat(k, 1).repeat(k, 2) & ~inside
        near = ndimage.binary_dilation(near, iterations=1)
        res *= 2
        fine = values.repeat(2, 0).repeat(2, 1).repeat(2, 2)
        fine_near = near.repeat(2, 0).repeat(2, 1).repeat(2, 2)
        idx = np.flatnonzero(fine_near)
        if idx.size:
            pts = _centers_at(idx, res)
            fine.reshape(-1)[idx] = field(pts)
        evaluated += idx.size
        values = fine
    return values, {"points_evaluated": int(evaluated), "dense_points": resolution ** 3}


def _centers_at(flat_idx: np.ndarray, res: int) -> np.ndarray:
    i, j, k = np.unravel_index(flat_idx, (res,) * 3)
    return (np.stack([i, j, k], axis=1).astype(np.float32) + 0.5) / res - 0.5


def drop_small_components(values: np.ndarray, level: float = 0.5,
                          min_fraction: float = MIN_COMPONENT_FRACTION
                          ) -> tuple[np.ndarray, dict]:
    """``values`` with the occupied components smaller than ``min_fraction`` of the largest set
    to outside.

    Components are 26-connected sets of voxels with ``values > level``. Only the dropped voxels
    change (to the grid's minimum value, which is outside): a dropped voxel is never
    26-adjacent to a kept one, so no marching-cubes cell around a kept component sees a
    changed value and the kept surfaces are exactly what they were. Returns (a new array,
    stats with the components found, components dropped and voxels dropped).
    """
    labels, n = ndimage.label(values > level, structure=_CONNECTIVITY_26)
    stats = {"components": int(n), "components_dropped": 0, "voxels_dropped": 0}
    if n <= 1:
        return values, stats
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0  # background
    small = sizes < min_fraction * sizes.max()
    small[0] = False
    if not small.any():
        return values, stats
    dropped = small[labels]
    out = values.copy()
    # there are outside voxels (they separate the components), so the minimum is <= level
    out[dropped] = values.min()
    stats.update(components_dropped=int(small.sum()), voxels_dropped=int(dropped.sum()))
    return out, stats


def extract_part_mesh(field: FieldFn, resolution: int = 64, coarse: int = COARSE,
                      level: float = 0.5, hint: np.ndarray | None = None,
                      min_component_fraction: float = MIN_COMPONENT_FRACTION
                      ) -> tuple[np.ndarray, np.ndarray, dict]:
    """Closed mesh (verts in the part frame, faces) of ``field > level``, coarse to fine,
    without the components smaller than ``min_component_fraction`` of the largest (0: keep
    all)."""
    values, stats = evaluate_coarse_to_fine(field, resolution, coarse, level, hint=hint)
    values, cleanup = drop_small_components(values, level, min_component_fraction)
    stats.update(cleanup)
    verts, faces = grid_to_mesh(values, _BOX_LO, _BOX_HI, level=level)
    return verts, faces, stats
