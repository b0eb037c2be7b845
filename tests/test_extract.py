"""Coarse-to-fine extraction matches dense evaluation and yields closed meshes."""
import numpy as np
import pytest

from diverse_parts.engine.extract import evaluate_coarse_to_fine, extract_part_mesh
from diverse_parts.engine.meshing import is_watertight
from diverse_parts.engine.voxelize import voxel_centers


def soft(sdf: np.ndarray, width: float = 0.02) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(sdf / width))  # inside (sdf < 0) -> probability > 0.5


def sphere_field(p):
    return soft(np.linalg.norm(p - (0.05, -0.1, 0.0), axis=1) - 0.3)


def thin_legs_between_coarse_centres(p):
    # Posts centred between 32^3 cell centres (which sit at odd multiples of 1/64).
    return thin_legs_field(p - (22 / 64 - 0.35, 22 / 64 - 0.35, 0.0))


def thin_legs_field(p):
    # Four thin posts (2.5 % of the box wide): thinner than a 32^3 cell is wide x 1.
    d = np.full(len(p), np.inf)
    for cx in (-0.35, 0.35):
        for cy in (-0.35, 0.35):
            q = np.abs(p - (cx, cy, 0.0)) - (0.0125, 0.0125, 0.45)
            d = np.minimum(d, np.max(q, axis=1))
    return soft(d, 0.005)


@pytest.mark.parametrize("coarse", [16, 32])
def test_matches_dense_evaluation(coarse):
    for field in (sphere_field, thin_legs_field, thin_legs_between_coarse_centres):
        values, stats = evaluate_coarse_to_fine(field, resolution=64, coarse=coarse)
        dense = field(voxel_centers(64, [-0.5] * 3, [0.5] * 3).reshape(-1, 3)).reshape((64,) * 3)
        assert np.array_equal(values > 0.5, dense > 0.5)
        assert stats["points_evaluated"] < 0.5 * stats["dense_points"]


def test_128_and_closed_mesh():
    verts, faces, stats = extract_part_mesh(sphere_field, resolution=128, coarse=32)
    assert is_watertight(faces)
    r = np.linalg.norm(verts - (0.05, -0.1, 0.0), axis=1)
    assert abs(r.mean() - 0.3) < 0.01
    assert stats["points_evaluated"] < 0.2 * 128 ** 3
