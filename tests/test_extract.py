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


def test_hint_recovers_a_part_thinner_than_a_coarse_cell():
    from diverse_parts.engine.extract import evaluate_coarse_to_fine

    # a rod along z, 0.024 thick: every 16^3 centre sees p < 0.05, so the coarse pass misses it
    def field(p):
        d = np.maximum(np.abs(p[:, 0] - 0.01), np.abs(p[:, 1] - 0.01))
        return 1.0 / (1.0 + np.exp(-(0.012 - d) * 400.0))

    dense = field(voxel_centers(64, (-0.5,) * 3, (0.5,) * 3).reshape(-1, 3)).reshape((64,) * 3)
    plain, _ = evaluate_coarse_to_fine(field, 64)
    hint = np.zeros((16,) * 3, bool)
    hint[8, 8, :] = True  # the coarse cells the rod runs through
    hinted, stats = evaluate_coarse_to_fine(field, 64, hint=hint)
    assert (dense > 0.5).sum() > 0 and (plain > 0.5).sum() < (dense > 0.5).sum()
    assert ((hinted > 0.5) == (dense > 0.5)).all()
    assert stats["points_evaluated"] < 64 ** 3 / 4
    with pytest.raises(ValueError):
        evaluate_coarse_to_fine(field, 64, hint=np.zeros((8,) * 3, bool))
