"""Voxelizer and marching-cubes correctness on analytic shapes and bad input."""
import numpy as np
import pytest

from diverse_parts.engine.meshing import grid_to_mesh, is_watertight, signed_volume
from diverse_parts.engine.voxelize import (EmptyMeshError, InvalidBoxError,
                                           InvalidGeometryError, NoVolumeError, voxel_centers,
                                           voxelize, voxelize_meshes)
from meshes import cube, torus, uv_sphere

RES = 64
LO, HI = [-1.1] * 3, [1.1] * 3


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


def centers() -> np.ndarray:
    return voxel_centers(RES, LO, HI)


def test_sphere_iou():
    grid = voxelize(*uv_sphere(1.0), RES, LO, HI)
    truth = np.linalg.norm(centers(), axis=-1) <= 1.0
    assert iou(grid, truth) >= 0.97


def test_cube_iou():
    grid = voxelize(*cube(size=1.5), RES, LO, HI)
    truth = (np.abs(centers()) <= 0.75).all(axis=-1)
    assert iou(grid, truth) >= 0.97


def test_torus_iou():
    grid = voxelize(*torus(0.7, 0.3), RES, LO, HI)
    c = centers()
    ring = np.hypot(c[..., 0], c[..., 1]) - 0.7
    truth = np.hypot(ring, c[..., 2]) <= 0.3
    assert iou(grid, truth) >= 0.97
    assert not grid[RES // 2, RES // 2, RES // 2]  # the hole stays empty


def test_cube_with_a_face_deleted_is_still_solid():
    v, f = cube(size=1.5)
    truth = (np.abs(centers()) <= 0.75).all(axis=-1)
    for drop in range(6):  # every face in turn
        keep = np.ones(len(f), bool)
        keep[2 * drop:2 * drop + 2] = False
        assert iou(voxelize(v, f[keep], RES, LO, HI), truth) >= 0.95, drop


def test_overlapping_cubes_give_their_union():
    a, b = cube((-0.2, 0, 0), 1.0), cube((0.25, 0.1, 0.05), 1.0)
    grid = voxelize_meshes([a, b], RES, LO, HI)
    c = centers()
    truth = ((np.abs(c - (-0.2, 0, 0)) <= 0.5).all(-1) | (np.abs(c - (0.25, 0.1, 0.05)) <= 0.5)
             .all(-1))
    assert iou(grid, truth) >= 0.97
    # Union, not parity: the overlap (winding number 2) is solid.
    assert grid[tuple(np.round((np.array([0.0, 0.05, 0.0]) + 1.1) / 2.2 * RES - 0.5)
                      .astype(int))]


def test_inverted_and_mirrored_meshes_still_solid():
    v, f = cube(size=1.5)
    truth = (np.abs(centers()) <= 0.75).all(axis=-1)
    assert iou(voxelize(v, f[:, ::-1], RES, LO, HI), truth) >= 0.97
    mirror = np.diag([-1.0, 1.0, 1.0, 1.0])
    assert iou(voxelize(v, f, RES, LO, HI, matrix=mirror), truth) >= 0.97


def test_world_matrix_is_applied():
    v, f = cube(size=0.5)
    m = np.eye(4)
    m[:3, 3] = (0.4, -0.3, 0.2)
    grid = voxelize(v, f, RES, LO, HI, matrix=m)
    truth = (np.abs(centers() - (0.4, -0.3, 0.2)) <= 0.25).all(axis=-1)
    assert iou(grid, truth) >= 0.95


@pytest.mark.parametrize("make", [lambda: cube((0.1, -0.2, 0.3), 1.2), lambda: uv_sphere(0.8),
                                  lambda: torus(0.6, 0.25)])
def test_coordinates_round_trip_through_marching_cubes(make):
    v, f = make()
    grid = voxelize(v, f, RES, LO, HI)
    mv, mf = grid_to_mesh(grid, LO, HI)
    voxel = (HI[0] - LO[0]) / RES
    assert np.abs(mv.min(0) - v.min(0)).max() <= voxel
    assert np.abs(mv.max(0) - v.max(0)).max() <= voxel
    assert is_watertight(mf)
    assert signed_volume(mv, mf) > 0


def test_grid_touching_the_border_meshes_closed():
    grid = np.ones((8, 8, 8), bool)
    v, f = grid_to_mesh(grid, [0] * 3, [1] * 3)
    assert is_watertight(f)
    assert v.min() >= -1e-9 and v.max() <= 1 + 1e-9


def test_bad_input_has_clear_errors():
    v, f = cube()
    with pytest.raises(EmptyMeshError, match="empty"):
        voxelize(np.zeros((0, 3)), np.zeros((0, 3), int), RES, LO, HI)
    bad = v.copy()
    bad[3] = np.nan
    with pytest.raises(InvalidGeometryError, match="NaN"):
        voxelize(bad, f, RES, LO, HI)
    bad[3] = np.inf
    with pytest.raises(InvalidGeometryError, match="infinite"):
        voxelize(bad, f, RES, LO, HI)
    with pytest.raises(InvalidGeometryError, match="degenerate"):
        voxelize(v, np.array([[0, 0, 1], [2, 2, 2]]), RES, LO, HI)
    with pytest.raises(InvalidGeometryError, match="out of range"):
        voxelize(v, f + 100, RES, LO, HI)
    with pytest.raises(InvalidBoxError, match="zero or negative size"):
        voxelize(v, f, RES, [0, 0, 0], [1, 0, 1])
    with pytest.raises(InvalidBoxError, match="resolution"):
        voxelize(v, f, 0, LO, HI)
    with pytest.raises(NoVolumeError, match="encloses no voxel"):
        voxelize(v + 10, f, RES, LO, HI)  # entirely outside the box
    # A few degenerate triangles among good ones are simply ignored.
    f2 = np.vstack([f, [[0, 0, 1]]])
    assert voxelize(v, f2, RES, LO, HI).sum() == voxelize(v, f, RES, LO, HI).sum()
