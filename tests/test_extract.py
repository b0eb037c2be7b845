"""Coarse-to-fine extraction matches dense evaluation and yields closed meshes."""
import numpy as np
import pytest

from diverse_parts.engine.extract import evaluate_coarse_to_fine, extract_part_mesh
from diverse_parts.engine.meshing import is_watertight, mesh_components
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


def _box_sdf(p, centre, half):
    return np.max(np.abs(p - centre) - half, axis=1)


def chair_with_speck_field(p):
    # A seat slab (~7000 voxels at 64^3), 4 detached legs below it (~900 each: more than 5 % of
    # the seat, so all 4 must stay) and a small floating speck (~30-60 voxels) above, centred
    # on a 16^3 cell centre so the coarse pass sees it.
    d = _box_sdf(p, (0.0, 0.0, 0.09), (0.3, 0.3, 0.04))
    for cx in (-0.22, 0.22):
        for cy in (-0.22, 0.22):
            d = np.minimum(d, _box_sdf(p, (cx, cy, -0.21), (0.05, 0.05, 0.19)))
    d = np.minimum(d, _box_sdf(p, (0.28125, 0.28125, 0.34375), (0.03, 0.03, 0.03)))
    return soft(d, 0.005)


def test_floating_speck_dropped_legs_kept():
    from diverse_parts.engine.extract import MIN_COMPONENT_FRACTION, drop_small_components
    from diverse_parts.engine.meshing import grid_to_mesh

    values, _ = evaluate_coarse_to_fine(chair_with_speck_field, 64)
    # without the cleanup the mesh has 6 pieces: seat, 4 legs, speck
    raw_v, raw_f = grid_to_mesh(values, (-0.5,) * 3, (0.5,) * 3)
    n_raw, raw_labels = mesh_components(raw_v, raw_f)
    assert n_raw == 6

    verts, faces, stats = extract_part_mesh(chair_with_speck_field, resolution=64)
    assert is_watertight(faces)
    n, labels = mesh_components(verts, faces)
    assert n == 5
    assert stats["components"] == 6 and stats["components_dropped"] == 1
    assert 0 < stats["voxels_dropped"] < 100
    # nothing left near the speck; something at each leg and on the seat
    assert not (np.abs(verts - (0.28125, 0.28125, 0.34375)).max(axis=1) < 0.06).any()
    for cx in (-0.22, 0.22):
        for cy in (-0.22, 0.22):
            assert (np.abs(verts[:, :2] - (cx, cy)).max(axis=1) < 0.06).any()
    centres = np.array([verts[labels == c].mean(axis=0) for c in range(n)])
    assert (centres[:, 2] > 0).sum() == 1 and (centres[:, 2] < 0).sum() == 4  # seat, legs

    # the kept surfaces are exactly the raw ones, only the speck's vertices are gone
    speck = np.argmax([np.linalg.norm(raw_v[raw_labels == c].mean(axis=0)
                                      - (0.28125, 0.28125, 0.34375)) < 0.05
                       for c in range(n_raw)])
    kept_raw = raw_v[raw_labels != speck]
    assert len(kept_raw) == len(verts)
    assert np.array_equal(np.unique(kept_raw, axis=0), np.unique(verts, axis=0))

    # the grid cleanup on its own: a fraction of the largest, not only the largest
    grid = np.zeros((32,) * 3, np.float32)
    grid[2:30, 2:30, 20:24] = 1.0                                 # 3136 voxels
    for i, j in ((3, 3), (3, 25), (25, 3), (25, 25)):
        grid[i:i + 4, j:j + 4, 4:16] = 1.0                        # 192 each (> 5 %)
    grid[15, 15, 28] = 1.0                                        # 1 voxel (< 5 %)
    grid[16, 16, 29] = 1.0                                        # diagonal: same component
    cleaned, s = drop_small_components(grid, 0.5)
    assert s == {"components": 6, "components_dropped": 1, "voxels_dropped": 2}
    assert cleaned[15, 15, 28] == 0 and cleaned[16, 16, 29] == 0
    assert np.array_equal(cleaned[:, :, :27], grid[:, :, :27])
    assert drop_small_components(grid, 0.5, 0.0)[1]["components_dropped"] == 0
    assert MIN_COMPONENT_FRACTION == 0.05


def star_with_weak_spoke_field(p):
    # A hub (a post on a disc, well over 20x a foot) and one foot reached by a spoke whose field
    # dips under the level midway (0.4 there, as the shipped decoders draw a thin spoke), the
    # way a reconstructed star base loses its feet; plus a speck in empty space.
    d = np.minimum(_box_sdf(p, (0.0, 0.0, 0.0), (0.04, 0.04, 0.4)),
                   _box_sdf(p, (0.0, 0.0, -0.38), (0.15, 0.15, 0.02)))
    foot = _box_sdf(p, (0.4, 0.0, -0.38), (0.025, 0.025, 0.02))
    strong = soft(np.minimum(d, foot), 0.005)
    spoke = _box_sdf(p, (0.27, 0.0, -0.38), (0.12, 0.015, 0.015)) < 0
    speck = soft(_box_sdf(p, (-0.3, 0.3, 0.3), (0.03, 0.03, 0.03)), 0.005)
    return np.maximum(np.maximum(strong, np.where(spoke, 0.4, 0.0)), speck)


def test_weak_ridge_joins_a_foot_and_keeps_it():
    from diverse_parts.engine.extract import JOIN_FRACTION, join_weak_pieces

    # the coarse cells the spoke runs through, as the voxel reconstruction hints them in the
    # add-on (a ridge this thin falls between the coarse centres)
    dense = star_with_weak_spoke_field(voxel_centers(64, (-0.5,) * 3, (0.5,) * 3).reshape(-1, 3))
    hint = (dense.reshape(16, 4, 16, 4, 16, 4) > 0.25).any(axis=(1, 3, 5))
    values, _ = evaluate_coarse_to_fine(star_with_weak_spoke_field, 64, hint=hint)
    joined, stats = join_weak_pieces(values, 0.5)
    # the foot is joined; the speck, which no ridge reaches, is not
    assert stats["pieces_joined"] == 1 and stats["voxels_bridged"] > 0
    raised = joined != values
    assert (joined >= values).all() and (values[raised] > JOIN_FRACTION * 0.5).all()
    assert (values[raised] <= 0.5).all() and (joined[raised] > 0.5).all()
    # the bridge lies on the spoke, between the hub's disc (x <= 0.15) and the foot (x >= 0.375)
    centres = voxel_centers(64, (-0.5,) * 3, (0.5,) * 3)[raised]
    assert (centres[:, 0] > 0.1).all() and (centres[:, 0] < 0.42).all()
    assert (np.abs(centres[:, 1]) < 0.05).all() and (np.abs(centres[:, 2] + 0.38) < 0.05).all()

    verts, faces, stats = extract_part_mesh(star_with_weak_spoke_field, 64, hint=hint)
    n, _ = mesh_components(verts, faces)
    assert n == 1 and is_watertight(faces)  # hub and foot in one piece, the speck dropped
    assert stats["pieces_joined"] == 1 and stats["components_dropped"] == 1
    assert verts[:, 0].max() > 0.41  # the foot's far side
    plain_v, plain_f, plain = extract_part_mesh(star_with_weak_spoke_field, 64, hint=hint,
                                                join_fraction=None)
    assert plain["components_dropped"] == 2 and plain_v[:, 0].max() < 0.2  # the foot dropped

    # nothing to join leaves the grid as it is
    single = np.zeros((16,) * 3, np.float32)
    single[4:8, 4:8, 4:8] = 1.0
    assert join_weak_pieces(single)[0] is single
