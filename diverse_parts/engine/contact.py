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
from typing import NamedTuple

import numpy as np
from scipy import ndimage

from .meshing import mesh_components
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


class Pieces(NamedTuple):
    """A part's cells tagged by the piece they belong to (-1: none, judged only). The judged
    cells are the part's solid grid: what must touch the assembly and what the overlap is
    judged on, as the positioning check judges."""
    cells: np.ndarray   # int [M, 3]; a cell may appear twice (judged, and in a piece)
    ids: np.ndarray     # int [M], -1 or 0..n-1
    judged: np.ndarray  # bool [M]
    n: int

    def moved(self, k: np.ndarray, res: int) -> "Pieces":
        """Moved by whole voxels ``k``; what falls off the box is lost (as ``shifted``)."""
        c = self.cells + np.asarray(k, np.int64)
        keep = ((c >= 0) & (c < res)).all(1)
        return Pieces(c[keep], self.ids[keep], self.judged[keep], self.n)


def grid_pieces(part: np.ndarray) -> Pieces:
    """The 26-connected pieces of a solid grid, every cell judged."""
    lab, n = ndimage.label(part, np.ones((3, 3, 3)))
    return Pieces(np.argwhere(part), lab[part] - 1, np.ones(int(part.sum()), bool), int(n))


def mesh_pieces(verts: np.ndarray, faces: np.ndarray, res: int,
                solid: np.ndarray | None = None) -> Pieces:
    """The pieces of a mesh as its connected components (triangles sharing vertices), each the
    cells its surface passes through; the judged cells are its solid grid (``solid``, else
    ``box_grid``).

    Why the mesh and not the grid: a bar thinner than a voxel (a stretcher, an office base's
    spoke) holds no voxel centre, so the solid grid breaks the legs it joins into pieces; and
    cells 26-adjacent across a gap under a voxel (an arm's post stopping just short of its
    rest) join pieces the surface leaves apart. The decoder's surface says which is which.
    A closed piece's surface cells are at least as near the assembly as its solid cells, so
    they alone say whether it touches."""
    v, f = np.asarray(verts, np.float64), np.asarray(faces, np.int64)
    solid = box_grid(v, f, res) if solid is None else solid
    cells, ids = [np.argwhere(solid)], [np.full(int(solid.sum()), -1, np.int64)]
    flab = mesh_components(v, f)[1][f[:, 0]] if len(f) else np.zeros(0, np.int64)
    pieces = np.unique(flab)  # components with triangles (unused vertices are none)
    for i, piece in enumerate(pieces):
        cells.append(np.argwhere(surface_cells(v, f[flab == piece], res)))
        ids.append(np.full(len(cells[-1]), i, np.int64))
    judged = np.zeros(sum(map(len, ids)), bool)
    judged[:len(ids[0])] = True
    return Pieces(np.concatenate(cells), np.concatenate(ids), judged, len(pieces))


def detached_pieces(field: ContactField, part: np.ndarray | Pieces) -> int:
    """Pieces (26-connected on a grid, or ``Pieces``) of the part that do not touch the
    assembly: a leg broken in two leaves its lower half floating."""
    pieces = grid_pieces(part) if isinstance(part, np.ndarray) else part
    if not field.grid.any() or not len(pieces.cells):
        return 0
    return _left(field.distance[tuple(pieces.cells.T)], pieces)


def _left(distance: np.ndarray, pieces: Pieces) -> int:
    """Pieces whose nearest cell is more than a voxel from the assembly."""
    near = np.full(pieces.n + 1, np.inf)
    np.minimum.at(near, pieces.ids + 1, distance)  # slot 0 takes the judged-only cells
    present = np.bincount(pieces.ids + 1, minlength=pieces.n + 1) > 0
    return int((near[1:][present[1:]] > 1.0).sum())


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
    positioning check is. Pieces are counted on the solid grid, or with ``shell`` on the
    mesh's own components (``mesh_pieces``), so a bar thinner than a voxel does not break
    legs apart and a gap under a voxel does not join them. (Judging the gap on the surface
    cells too stops a part once they touch, short of solid contact.)
    Candidate moves are whole-voxel shifts of the grid."""
    res = field.grid.shape[0]
    part = unmoved = box_grid(verts, faces, res)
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
    pieces = (mesh_pieces(verts, faces, res, unmoved).moved(move, res) if shell
              else grid_pieces(part))
    left = detached_pieces(field, pieces)
    if left and gap <= 1.0:
        k, left = attach_pieces(field, pieces, max_gap, max_overlap, left)
        move = move + k
    return Snap(move / res, gap, left)


def attach_pieces(field: ContactField, part: np.ndarray | Pieces, max_gap: float,
                  max_overlap: float, pieces: int) -> tuple[np.ndarray, int]:
    """(whole-voxel shift, detached pieces after it): the shortest shift within ``max_gap``
    that leaves the fewest pieces of a touching part detached, overlapping the assembly by at
    most ``max_overlap``. Why: a set of legs touches the seat with one leg while the others
    stop 2-3 voxels short of it; the gap snap sees only the nearest leg. The solid cells are
    what must touch and what the overlap is judged on, as the positioning check judges; a
    ``Pieces``' surface cells only count pieces."""
    ps = grid_pieces(part) if isinstance(part, np.ndarray) else part
    res = field.grid.shape[0]
    judged = ps.judged if ps.judged.any() else np.ones(len(ps.cells), bool)
    r = int(np.floor(max_gap))
    steps = np.array([(x, y, z) for x in range(-r, r + 1) for y in range(-r, r + 1)
                      for z in range(-r, r + 1) if 0 < x * x + y * y + z * z <= max_gap ** 2])
    steps = steps[np.argsort((steps ** 2).sum(1), kind="stable")]
    best, best_k = pieces, np.zeros(3, np.int64)
    for k in steps:
        c = ps.cells + k
        if not ((c >= 0) & (c < res)).all():
            continue  # part of it would leave the box
        d = field.distance[c[:, 0], c[:, 1], c[:, 2]]
        dj = d[judged]
        if (dj == 0).sum() > max_overlap * len(dj) or dj.min() > 1.0:
            continue
        left = _left(d, ps)
        if left < best:
            best, best_k = left, k.astype(np.int64)
            if best == 0:
                break
    return best_k, best
