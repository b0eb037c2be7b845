"""Occupancy or implicit fields on a grid -> closed triangle meshes (scikit-image marching cubes).

Uses the same cell-centred convention as the voxelizer: value ``grid[i, j, k]`` sits at the
voxel centre ``lo + (index + 0.5) * (hi - lo) / res``, so voxelize -> mesh round-trips.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from skimage.measure import marching_cubes


class MeshingError(ValueError):
    """The field has no surface at the requested level."""


def grid_to_mesh(field: np.ndarray, lo: Sequence[float], hi: Sequence[float],
                 level: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Closed, outward-facing mesh (verts float64 [V, 3], faces int64 [F, 3]) of ``field > level``.

    The field is padded with an empty border first, so a solid touching the grid's edge is
    still closed (watertight) rather than cut open.
    """
    field = np.asarray(field, dtype=np.float32)
    if field.ndim != 3:
        raise MeshingError(f"expected a 3-D grid, got shape {field.shape}")
    if not (field > level).any():
        raise MeshingError("the field has no inside cells: nothing to mesh")
    lo_a = np.broadcast_to(np.asarray(lo, dtype=np.float64), (3,))
    hi_a = np.broadcast_to(np.asarray(hi, dtype=np.float64), (3,))
    spacing = (hi_a - lo_a) / np.asarray(field.shape)
    pad_value = min(float(field.min()), level - 1.0)
    padded = np.pad(field, 1, mode="constant", constant_values=pad_value)
    verts, faces, _, _ = marching_cubes(padded, level=level, spacing=tuple(spacing),
                                        allow_degenerate=False)
    # Padded index 1 is voxel 0, whose centre is half a voxel inside lo.
    verts = verts.astype(np.float64) + lo_a - 0.5 * spacing
    faces = faces.astype(np.int64)
    # scikit-image orients triangles towards the lower values (outside) for 'descent';
    # make sure by the signed volume, which must be positive for outward faces.
    if signed_volume(verts, faces) < 0:
        faces = faces[:, ::-1].copy()
    return verts, faces


def signed_volume(verts: np.ndarray, faces: np.ndarray) -> float:
    """Volume enclosed by a closed mesh; positive when its triangles face outward."""
    t = verts[faces]
    return float(np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6.0)


def is_watertight(faces: np.ndarray) -> bool:
    """Every directed edge has exactly one opposite twin: closed and consistently oriented."""
    f = np.asarray(faces, dtype=np.int64)
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    n = int(edges.max()) + 1
    directed = edges[:, 0] * n + edges[:, 1]
    reverse = edges[:, 1] * n + edges[:, 0]
    uniq, counts = np.unique(directed, return_counts=True)
    if (counts != 1).any():
        return False
    return bool(np.isin(reverse, uniq).all())


def mesh_components(verts: np.ndarray, faces: np.ndarray) -> tuple[int, np.ndarray]:
    """(number of connected components, component of each vertex): vertices joined by the
    triangles' edges. Vertices no triangle uses are components of their own."""
    f = np.asarray(faces, dtype=np.int64)
    n = len(verts)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]]])  # two edges connect a triangle
    graph = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    k, labels = connected_components(graph, directed=False)
    return int(k), labels
