"""Triangle soup -> solid occupancy grid, robust to open and non-manifold meshes.

Method: for each of the three axes, rays through every column of voxel centres are crossed with
the triangles (a 2-D point-in-triangle test in the projection plane). Each crossing adds +1 or -1
by which side the triangle faces, so a cumulative sum along the ray is the winding number seen
from the ray's start; subtracting the column's total gives it as seen from the ray's end. That
gives six votes per voxel (3 axes x 2 directions). A closed mesh makes all six agree; a hole or
a missing face corrupts only the votes of rays that pass through it, so a voxel is solid when at
least half the votes say so. The nonzero rule makes overlapping or self-intersecting pieces
come out as their union.

Grids are indexed ``grid[x, y, z]`` and cell-centred inside the box ``[lo, hi]``
(docs/CONVENTIONS.md).
"""
from __future__ import annotations

from typing import Iterable, Sequence

import numpy as np

# Rays are nudged off the voxel-centre lattice by these fractions of a voxel, so that meshes
# aligned with the lattice (cubes, Blender primitives) never send a ray exactly through an
# edge or vertex, where the crossing would count twice or not at all.
_RAY_JITTER = (1.234567e-3, 2.718281e-3)
_MAX_RESOLUTION = 512


class VoxelizeError(ValueError):
    """Base class: the input cannot be voxelized; the message says why."""


class EmptyMeshError(VoxelizeError):
    """The mesh has no vertices or no triangles."""


class InvalidGeometryError(VoxelizeError):
    """NaN/inf vertices, bad face indices, wrong array shapes, or only degenerate triangles."""


class InvalidBoxError(VoxelizeError):
    """The box has zero, negative or non-finite size, or the resolution is out of range."""


class NoVolumeError(VoxelizeError):
    """The mesh encloses no voxel centre of the grid (outside the box, flat, or too thin)."""


MeshInput = tuple  # (verts [V,3], faces [F,3]) or (verts, faces, matrix 4x4)


def _as_triangles(verts: np.ndarray, faces: np.ndarray, matrix: np.ndarray | None,
                  name: str) -> np.ndarray:
    verts = np.asarray(verts, dtype=np.float64)
    faces = np.asarray(faces)
    if verts.size == 0 or faces.size == 0:
        raise EmptyMeshError(f"{name}: the mesh is empty ({len(verts)} vertices, "
                             f"{len(faces)} triangles)")
    if verts.ndim != 2 or verts.shape[1] != 3:
        raise InvalidGeometryError(f"{name}: vertices must be an array of shape (V, 3), "
                                   f"got {verts.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
        raise InvalidGeometryError(f"{name}: faces must be integer triangles of shape (F, 3), "
                                   f"got {faces.shape} {faces.dtype}")
    if not np.isfinite(verts).all():
        bad = int((~np.isfinite(verts)).any(axis=1).sum())
        raise InvalidGeometryError(f"{name}: {bad} vertices are NaN or infinite")
    if faces.min() < 0 or faces.max() >= len(verts):
        raise InvalidGeometryError(f"{name}: face indices out of range 0..{len(verts) - 1}")
    if matrix is not None:
        m = np.asarray(matrix, dtype=np.float64)
        if m.shape != (4, 4) or not np.isfinite(m).all():
            raise InvalidGeometryError(f"{name}: the world matrix must be a finite 4x4 array")
        verts = verts @ m[:3, :3].T + m[:3, 3]
    tris = verts[faces]  # [F, 3 corners, 3 coords]
    area2 = np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1)
    extent = float(np.ptp(verts, axis=0).max())
    keep = area2 > (1e-12 * extent * extent)
    if not keep.any():
        raise InvalidGeometryError(f"{name}: all {len(faces)} triangles are degenerate "
                                   "(zero area)")
    return tris[keep]


def _check_box(res: int, lo: Sequence[float], hi: Sequence[float]) -> tuple[np.ndarray,
                                                                              np.ndarray]:
    if not isinstance(res, (int, np.integer)) or not 1 <= res <= _MAX_RESOLUTION:
        raise InvalidBoxError(f"resolution must be an integer in 1..{_MAX_RESOLUTION}, "
                              f"got {res!r}")
    lo_a = np.asarray(lo, dtype=np.float64).reshape(-1)
    hi_a = np.asarray(hi, dtype=np.float64).reshape(-1)
    if lo_a.size == 1:
        lo_a = np.repeat(lo_a, 3)
    if hi_a.size == 1:
        hi_a = np.repeat(hi_a, 3)
    if lo_a.shape != (3,) or hi_a.shape != (3,):
        raise InvalidBoxError("box corners must be 3 numbers each")
    if not (np.isfinite(lo_a).all() and np.isfinite(hi_a).all()):
        raise InvalidBoxError(f"box corners must be finite, got lo={lo_a}, hi={hi_a}")
    if (hi_a <= lo_a).any():
        raise InvalidBoxError(f"the box has zero or negative size: lo={lo_a}, hi={hi_a}")
    return lo_a, hi_a


def _axis_winding(tris_vox: np.ndarray, res: int, axis: int) -> tuple[np.ndarray, np.ndarray]:
    """Winding numbers at voxel centres along +axis, and each column's total crossing sum.

    ``tris_vox`` are triangles in voxel units (voxel centres at integer coordinates).
    Returns (winding [res, res, res] with the ray axis last, totals [res, res]).
    """
    u, v = (axis + 1) % 3, (axis + 2) % 3  # cyclic, so the 2-D area's sign is the normal's
    pu = tris_vox[:, :, u] - _RAY_JITTER[0]
    pv = tris_vox[:, :, v] - _RAY_JITTER[1]
    pa = tris_vox[:, :, axis]
    area = ((pu[:, 1] - pu[:, 0]) * (pv[:, 2] - pv[:, 0])
            - (pv[:, 1] - pv[:, 0]) * (pu[:, 2] - pu[:, 0]))
    u0 = np.clip(np.ceil(pu.min(axis=1)), 0, res).astype(np.int64)
    u1 = np.clip(np.floor(pu.max(axis=1)), -1, res - 1).astype(np.int64)
    v0 = np.clip(np.ceil(pv.min(axis=1)), 0, res).astype(np.int64)
    v1 = np.clip(np.floor(pv.max(axis=1)), -1, res - 1).astype(np.int64)
    nu = np.maximum(u1 - u0 + 1, 0)
    nv = np.maximum(v1 - v0 + 1, 0)
    counts = nu * nv
    counts[area == 0] = 0  # edge-on to this axis: rays never cross it
    total = int(counts.sum())
    winding = np.zeros((res, res, res + 1), dtype=np.int32)
    if total == 0:
        return winding[:, :, :res], np.zeros((res, res), dtype=np.int32)
    # One row per (triangle, candidate column inside its 2-D bounding box).
    tri = np.repeat(np.arange(len(counts)), counts)
    local = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
    cu = u0[tri] + local // nv[tri]
    cv = v0[tri] + local % nv[tri]
    a_u, a_v = pu[tri], pv[tri]
    # Edge functions: barycentric weights times the signed area.
    w0 = (a_u[:, 2] - a_u[:, 1]) * (cv - a_v[:, 1]) - (a_v[:, 2] - a_v[:, 1]) * (cu - a_u[:, 1])
    w1 = (a_u[:, 0] - a_u[:, 2]) * (cv - a_v[:, 2]) - (a_v[:, 0] - a_v[:, 2]) * (cu - a_u[:, 2])
    w2 = (a_u[:, 1] - a_u[:, 0]) * (cv - a_v[:, 0]) - (a_v[:, 1] - a_v[:, 0]) * (cu - a_u[:, 0])
    sgn = np.sign(area[tri])
    hit = (w0 * sgn >= 0) & (w1 * sgn >= 0) & (w2 * sgn >= 0)
    tri, cu, cv, sgn = tri[hit], cu[hit], cv[hit], sgn[hit]
    w0, w1, w2 = w0[hit], w1[hit], w2[hit]
    depth = (w0 * pa[tri, 0] + w1 * pa[tri, 1] + w2 * pa[tri, 2]) / area[tri]
    # A face whose normal points along -axis is entered (+1) when travelling along +axis.
    step = (-sgn).astype(np.int32)
    k = np.clip(np.floor(depth).astype(np.int64) + 1, 0, res)  # first centre past the hit
    flat = (cu * res + cv) * (res + 1) + k
    winding = np.bincount(flat, weights=step, minlength=res * res * (res + 1))
    winding = winding.reshape(res, res, res + 1).astype(np.int32)
    totals = winding.sum(axis=2)
    return np.cumsum(winding[:, :, :res], axis=2), totals


def voxelize_triangles(tris: np.ndarray, res: int, lo: Sequence[float], hi: Sequence[float],
                       allow_empty: bool = False) -> np.ndarray:
    """Solid occupancy (bool [res, res, res]) of triangles [F, 3, 3] in the box [lo, hi]."""
    lo_a, hi_a = _check_box(res, lo, hi)
    size = (hi_a - lo_a) / res
    tris_vox = (np.asarray(tris, dtype=np.float64) - lo_a) / size - 0.5
    votes = np.zeros((res, res, res), dtype=np.int8)
    for axis in range(3):
        forward, totals = _axis_winding(tris_vox, res, axis)
        backward = forward - totals[:, :, None]
        axis_votes = (forward != 0).astype(np.int8) + (backward != 0).astype(np.int8)
        # _axis_winding puts the ray axis last, in cyclic order (u, v, axis): move it back.
        order = [(axis + 1) % 3, (axis + 2) % 3, axis]
        votes += np.transpose(axis_votes, np.argsort(order))
    grid = votes >= 3
    if not allow_empty and not grid.any():
        raise NoVolumeError(
            f"the mesh encloses no voxel centre of the {res}^3 grid over box lo={lo_a}, "
            f"hi={hi_a} (it may lie outside the box, be flat, or be thinner than a voxel)")
    return grid


def voxelize(verts: np.ndarray, faces: np.ndarray, res: int, lo: Sequence[float],
             hi: Sequence[float], matrix: np.ndarray | None = None,
             allow_empty: bool = False) -> np.ndarray:
    """Solid occupancy grid (bool [res, res, res], ``grid[x, y, z]``) of one triangle mesh."""
    return voxelize_meshes([(verts, faces, matrix)], res, lo, hi, allow_empty=allow_empty)


def voxelize_meshes(meshes: Iterable[MeshInput], res: int, lo: Sequence[float],
                    hi: Sequence[float], allow_empty: bool = False) -> np.ndarray:
    """Union of several meshes ``(verts, faces[, world_matrix])`` as one occupancy grid."""
    tris = gather_triangles(meshes)
    return voxelize_triangles(tris, res, lo, hi, allow_empty=allow_empty)


def gather_triangles(meshes: Iterable[MeshInput]) -> np.ndarray:
    """World-space, non-degenerate triangles [F, 3, 3] of several meshes, validated."""
    chunks = []
    for i, mesh in enumerate(meshes):
        verts, faces = mesh[0], mesh[1]
        matrix = mesh[2] if len(mesh) > 2 else None
        chunks.append(_as_triangles(verts, faces, matrix, name=f"mesh {i}"))
    if not chunks:
        raise EmptyMeshError("no meshes were given")
    return np.concatenate(chunks, axis=0)


def bounds(tris: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned bounding box (lo, hi) of triangles [F, 3, 3]."""
    pts = np.asarray(tris).reshape(-1, 3)
    return pts.min(axis=0), pts.max(axis=0)


def voxel_centers(res: int, lo: Sequence[float], hi: Sequence[float]) -> np.ndarray:
    """Coordinates [res, res, res, 3] of the voxel centres of a grid over [lo, hi]."""
    lo_a, hi_a = _check_box(res, lo, hi)
    axes = [lo_a[i] + (np.arange(res) + 0.5) * (hi_a[i] - lo_a[i]) / res for i in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
