"""Coarse-to-fine surface extraction from an implicit field.

Dense evaluation of a 64^3 (or 128^3) grid is the method's slowest step on a CPU. The field is
evaluated on a coarse grid first; each finer level evaluates only the cells within a band
around the coarse surface and fills the rest from the coarse values, which are far from the
iso-level there. Occupied components much smaller than the part's largest one (floating blobs
the decoder leaves around a chair back, detached bits near a tail) are dropped, and the result is
meshed by marching cubes over the whole fine grid, so the mesh is closed even where the part
touches the box. Before that, pieces the field joins to a larger one by a weak ridge (a star
base's feet beyond a spoke that dips under the level) are joined to it, so that the size rule
does not drop them.
"""
from __future__ import annotations

from typing import Callable

import numpy as np
from scipy import ndimage
from skimage.graph import MCP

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

# The decoders' fields draw a thin spoke as a ridge that can dip under the level midway, so a
# star base comes out as a hub and five feet, each foot under 5 % of the hub and dropped: 9 of
# 150 real training chair legs, reconstructed, lost a foot or more that way (docs/RESULTS.md,
# session 51). Pieces the field joins above this fraction of the level (the share the coarse
# pass already refines as uncertain) are bridged to their group's largest piece first.
JOIN_FRACTION = 0.5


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


def join_weak_pieces(values: np.ndarray, level: float = 0.5,
                     join_fraction: float = JOIN_FRACTION) -> tuple[np.ndarray, dict]:
    """``values`` with a bridge from each occupied piece to the largest piece of its weak
    group: the 26-connected set of voxels above ``join_fraction * level`` holding both.

    The bridge is the cheapest 26-connected path through the group (a voxel costs
    ``1.05 - value``: it follows the field's ridge, and no step is free, so it is also short),
    thickened by one voxel within the group and raised just over the level. Pieces no weak
    ridge reaches (a speck in empty space) are left as they are, for ``drop_small_components``.
    Returns (a new array, or ``values`` itself when nothing is joined; stats with the pieces
    joined and the voxels raised)."""
    inside = values > level
    pieces, n = ndimage.label(inside, structure=_CONNECTIVITY_26)
    stats = {"pieces_joined": 0, "voxels_bridged": 0}
    if n <= 1:
        return values, stats
    weak = values > join_fraction * level
    groups, _ = ndimage.label(weak, structure=_CONNECTIVITY_26)
    ids = np.arange(1, n + 1)
    # each piece lies in one group: any of its voxels names it (a scatter, where
    # ndimage.maximum sorted the whole grid: half the join's time)
    occupied = np.flatnonzero(inside)
    group_of = np.zeros(n + 1, dtype=np.int64)
    group_of[pieces.ravel()[occupied]] = groups.ravel()[occupied]
    group_of = group_of[1:]
    sizes = np.bincount(pieces.ravel(), minlength=n + 1)[1:]
    largest = {}
    for piece, group in zip(ids, group_of):
        if group not in largest or sizes[piece - 1] > sizes[largest[group] - 1]:
            largest[group] = piece
    joined = [int(p) for p, g in zip(ids, group_of) if largest[g] != p]
    if not joined:
        return values, stats
    # One search from the largest piece of every group with pieces to join (the groups are
    # apart: infinite cost between), inside those groups' box one voxel wider (the dilation's):
    # a path never leaves its group.
    needed = np.unique(group_of[np.asarray(joined) - 1])
    need = np.isin(groups, needed)
    where = np.argwhere(need)
    box = tuple(slice(a, b) for a, b in zip(np.maximum(where.min(0) - 1, 0), where.max(0) + 2))
    sub_values, sub_pieces, sub_weak = values[box], pieces[box], weak[box] & need[box]
    costs = np.where(sub_weak, 1.05 - np.clip(sub_values, 0.0, 1.0), np.inf)
    mcp = MCP(costs, fully_connected=True)
    cumulative, _ = mcp.find_costs(np.argwhere(np.isin(sub_pieces,
                                                       [largest[g] for g in needed])))
    path = np.zeros(costs.shape, dtype=bool)
    for piece in joined:
        vox = np.argwhere(sub_pieces == piece)
        end = vox[int(np.argmin(cumulative[tuple(vox.T)]))]
        path[tuple(np.asarray(mcp.traceback(tuple(end))).T)] = True
    bridge = ndimage.binary_dilation(path, _CONNECTIVITY_26) & sub_weak & ~inside[box]
    out = values.copy()
    # just over the level, so the bridge is as thin as the ridge it follows allows
    out[box][bridge] = level + 0.2 * (1.0 - level)
    stats.update(pieces_joined=len(joined), voxels_bridged=int(bridge.sum()))
    return out, stats


def extract_part_mesh(field: FieldFn, resolution: int = 64, coarse: int = COARSE,
                      level: float = 0.5, hint: np.ndarray | None = None,
                      min_component_fraction: float = MIN_COMPONENT_FRACTION,
                      join_fraction: float | None = JOIN_FRACTION
                      ) -> tuple[np.ndarray, np.ndarray, dict]:
    """Closed mesh (verts in the part frame, faces) of ``field > level``, coarse to fine, its
    pieces joined where a weak ridge links them (``join_weak_pieces``; None: not joined), then
    without the components smaller than ``min_component_fraction`` of the largest (0: keep
    all)."""
    values, stats = evaluate_coarse_to_fine(field, resolution, coarse, level, hint=hint)
    if join_fraction is not None:
        values, joins = join_weak_pieces(values, level, join_fraction)
        stats.update(joins)
    values, cleanup = drop_small_components(values, level, min_component_fraction)
    stats.update(cleanup)
    verts, faces = grid_to_mesh(values, _BOX_LO, _BOX_HI, level=level)
    return verts, faces, stats
