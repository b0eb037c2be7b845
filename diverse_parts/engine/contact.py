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


def box_grid(verts: np.ndarray, faces: np.ndarray, res: int) -> np.ndarray:
    """Solid ``res``^3 grid of a mesh over the shape box (empty when it encloses no voxel
    centre)."""
    try:
        return voxelize(verts, faces, res, *BOX, allow_empty=True)
    except VoxelizeError:
        return np.zeros((res,) * 3, bool)


def surface_cells(verts: np.ndarray, faces: np.ndarray, res: int) -> np.ndarray:
    """Bool ``res``^3 grid over the shape box of the cells the mesh's surface passes through,
    sampled at under half a voxel's spacing on every triangle.

    A bar thinner than a voxel (a chair's stretcher, an office base's spoke) holds no voxel
    centre, so the solid grid alone breaks it into pieces that seem to touch nothing."""
    tri = (np.asarray(verts, np.float64)[np.asarray(faces, np.int64)] + 0.5) * res
    out = np.zeros((res,) * 3, bool)
    if not len(tri):
        return out
    edge = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max(1)
    steps = np.clip(np.ceil(2 * edge), 1, 2 * res).astype(np.int64)
    for k in np.unique(steps):  # triangles of one size share a barycentric lattice
        i, j = np.meshgrid(np.arange(k + 1), np.arange(k + 1), indexing="ij")
        keep = i + j <= k
        a, b = (i[keep] / k)[:, None], (j[keep] / k)[:, None]
        t = tri[steps == k][:, None]
        pts = t[..., 0, :] * (1 - a - b) + t[..., 1, :] * a + t[..., 2, :] * b
        idx = np.floor(pts.reshape(-1, 3)).astype(np.int64)
        idx = idx[((idx >= 0) & (idx < res)).all(1)]
        out[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    return out


def gap_and_overlap(field: ContactField, part: np.ndarray) -> tuple[float, float]:
    """(voxel distance from the part to the assembly, 0 if they share voxels; fraction of the
    part's voxels inside the assembly)."""
    n = int(part.sum())
    if n == 0 or not field.grid.any():
        return float("inf"), 0.0
    return float(field.distance[part].min()), float((part & field.grid).sum()) / n


def shifted(grid: np.ndarray, k: np.ndarray) -> np.ndarray:
    """``grid`` moved by whole voxels ``k [3]`` (what falls off the box is lost)."""
    out = np.zeros_like(grid)
    src = tuple(slice(max(0, -d), grid.shape[a] - max(0, d)) for a, d in enumerate(k))
    dst = tuple(slice(max(0, d), grid.shape[a] - max(0, -d)) for a, d in enumerate(k))
    out[dst] = grid[src]
    return out


def detached_pieces(field: ContactField, part: np.ndarray) -> int:
    """Pieces (26-connected) of the part grid that do not touch the assembly: a leg broken in
    two leaves its lower half floating."""
    if not field.grid.any() or not part.any():
        return 0
    lab, n = ndimage.label(part, np.ones((3, 3, 3)))
    near = np.full(n + 1, np.inf)
    np.minimum.at(near, lab[part], field.distance[part])
    return int((near[1:] > 1.0).sum())


def left_off(gap: float, pieces: int) -> bool:
    """A placed part still off the assembly after the snap: more than a voxel away, or with a
    piece that touches nothing (legs hanging under a seat). Rounds hold such parts back; the
    evaluation counts them."""
    return gap > 1.0 or pieces > 0


@dataclass
class Snap:
    shift: np.ndarray   # shape-frame translation [3] (whole voxels)
    gap: float          # voxel gap to the assembly after it (<= 1: touching; inf: empty)
    detached: int       # pieces of the part that touch nothing after it


def snap(field: ContactField, verts: np.ndarray, faces: np.ndarray, max_gap: float,
         max_overlap: float, shell: bool = False) -> Snap:
    """Bring the part at ``verts`` (shape frame) into contact with the assembly: no move when it
    already touches, is too far, or cannot touch without overlapping more than ``max_overlap``.
    The gap and the move are judged on the solid grid (``box_grid``), as the evaluation's
    positioning check is; with ``shell`` the cells the surface passes through join it only for
    counting pieces, so a bar thinner than a voxel does not break legs apart. (Judging the gap
    on the shell too stops a part once its surface cells touch, short of solid contact.)
    Candidate moves are whole-voxel shifts of the grid."""
    res = field.grid.shape[0]
    part = box_grid(verts, faces, res)
    extra = surface_cells(verts, faces, res) & ~part if shell else None
    gap, _ = gap_and_overlap(field, part)
    move = np.zeros(3, np.int64)
    if np.isfinite(gap) and 1.0 < gap <= max_gap:
        cells = np.argwhere(part)
        p = cells[int(np.argmin(field.distance[part]))]
        v = (field.nearest[(slice(None),) + tuple(p)] - p).astype(np.float64)
        for depth in (1.0, 0.0):  # stop one voxel short; else meet it
            k = np.rint(v * (gap - depth) / gap).astype(np.int64)
            moved = shifted(part, k)
            g2, ov = gap_and_overlap(field, moved)
            if g2 <= 1.0 and ov <= max_overlap:
                part, gap, move = moved, g2, k
                break
    solid = part
    if extra is not None:
        part = part | shifted(extra, move)
    pieces = detached_pieces(field, part)
    if pieces and gap <= 1.0:
        k, pieces = attach_pieces(field, part, max_gap, max_overlap, pieces, solid)
        move = move + k
    return Snap(move / res, gap, pieces)


def attach_pieces(field: ContactField, part: np.ndarray, max_gap: float, max_overlap: float,
                  pieces: int, solid: np.ndarray | None = None) -> tuple[np.ndarray, int]:
    """(whole-voxel shift, detached pieces after it): the shortest shift within ``max_gap``
    that leaves the fewest pieces of a touching part detached, overlapping the assembly by at
    most ``max_overlap``. Why: a set of legs touches the seat with one leg while the others
    stop 2-3 voxels short of it; the gap snap sees only the nearest leg. ``solid`` (a subset
    of ``part``: its solid grid when ``part`` has surface cells too) is what must touch and
    what the overlap is judged on, as the positioning check judges; pieces count on ``part``."""
    res = part.shape[0]
    lab, n = ndimage.label(part, np.ones((3, 3, 3)))
    cells = np.argwhere(part)
    ids = lab[part] - 1
    judged = solid[part] if solid is not None and solid.any() else np.ones(len(cells), bool)
    r = int(np.floor(max_gap))
    steps = np.array([(x, y, z) for x in range(-r, r + 1) for y in range(-r, r + 1)
                      for z in range(-r, r + 1) if 0 < x * x + y * y + z * z <= max_gap ** 2])
    steps = steps[np.argsort((steps ** 2).sum(1), kind="stable")]
    best, best_k = pieces, np.zeros(3, np.int64)
    for k in steps:
        c = cells + k
        keep = ((c >= 0) & (c < res)).all(1)
        if not keep.all():
            continue  # part of it would leave the box
        d = field.distance[c[:, 0], c[:, 1], c[:, 2]]
        dj = d[judged]
        if (dj == 0).sum() > max_overlap * len(dj) or dj.min() > 1.0:
            continue
        near = np.full(n, np.inf)
        np.minimum.at(near, ids, d)
        left = int((near > 1.0).sum())
        if left < best:
            best, best_k = left, k.astype(np.int64)
            if best == 0:
                break
    return best_k, best
