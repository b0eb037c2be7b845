"""Known-answer tests of weights_tools.metrics on hand-made point sets and grids."""
from __future__ import annotations

import numpy as np
import pytest

from weights_tools import metrics as M


def lattice(n: int = 5, spacing: float = 1.0) -> np.ndarray:
    c = np.arange(n) * spacing
    return np.stack(np.meshgrid(c, c, c, indexing="ij"), -1).reshape(-1, 3)


def test_chamfer_identical_and_shifted():
    a = lattice()
    assert M.chamfer(a, a) == pytest.approx(0.0, abs=1e-12)
    d = 0.1  # far below the lattice spacing: every nearest neighbour is the shifted copy
    b = a + [d, 0, 0]
    assert M.chamfer(a, b) == pytest.approx(2 * d * d, rel=1e-9)


def test_chamfer_matrix_matches_pairwise():
    rng = np.random.default_rng(0)
    sets = rng.uniform(-0.5, 0.5, (5, 64, 3))
    mat = M.chamfer_matrix(sets, sets[:3])
    for i in range(5):
        for j in range(3):
            assert mat[i, j] == pytest.approx(M.chamfer(sets[i], sets[j]), abs=1e-6)
    assert np.allclose(np.diag(mat[:3]), 0, atol=1e-6)


@pytest.mark.parametrize("proxy_kind", ["subsample", "reversed"])
def test_chamfer_matrix_for_minima_keeps_every_row_and_column_minimum(proxy_kind):
    # Clusters of shapes (noisy copies of 4 templates) so that minima are distinct and most
    # pairs are far: the pruning drops them, and must never drop a row's or column's minimum.
    rng = np.random.default_rng(7)
    templates = rng.uniform(-0.5, 0.5, (4, 300, 3))
    a = templates[rng.integers(0, 4, 14)] + rng.normal(0, 0.02, (14, 300, 3))
    b = templates[rng.integers(0, 4, 11)] + rng.normal(0, 0.02, (11, 300, 3))
    full = M.chamfer_matrix(a, b)
    proxy = M.chamfer_matrix(M.subsample_sets(a, 40), M.subsample_sets(b, 40))
    if proxy_kind == "reversed":  # the worst guide: candidates are the farthest pairs
        proxy = -full
    d = M.chamfer_matrix_for_minima(a, b, proxy, candidates=2, chunks=4, workers=2)
    assert np.array_equal(d.argmin(1), full.argmin(1))
    assert np.allclose(d.min(0), full.min(0), rtol=1e-12, atol=0)
    kept = np.isfinite(d)
    assert np.allclose(d[kept], full[kept], rtol=1e-12, atol=0)
    bound = np.maximum(full.min(1)[:, None], full.min(0)[None])
    assert (full[~kept] > bound[~kept]).all()
    if proxy_kind == "subsample":
        assert (~kept).sum() > kept.sum()  # a good guide prunes most pairs
    assert M.coverage(d) == M.coverage(full) and M.mmd(d) == pytest.approx(M.mmd(full))


def test_emd_identical_shifted_and_permuted():
    a = lattice(4)
    perm = np.random.default_rng(1).permutation(len(a))
    assert M.emd(a, a[perm]) == pytest.approx(0.0, abs=1e-12)
    assert M.emd(a, a + [0, 0.2, 0]) == pytest.approx(0.2, rel=1e-9)


def test_emd_subsamples_large_and_unequal_sets():
    rng = np.random.default_rng(2)
    a, b = rng.normal(size=(700, 3)), rng.normal(size=(900, 3)) + [3, 0, 0]
    e = M.emd(a, b, max_points=256, rng=np.random.default_rng(0))
    assert 2.5 < e < 4.0  # about the 3-unit offset between the clouds
    assert e == M.emd(a, b, max_points=256, rng=np.random.default_rng(0))  # seeded


def test_grid_ed_and_points():
    g = np.zeros((3, 8, 8, 8), bool)
    g[0, 1:3, 1:3, 1:3] = True        # 8 voxels
    g[1] = g[0]
    g[2, 5:7, 5:7, 5:7] = True        # 8 other voxels: 16 differ
    d = M.pairwise_grid_ed(g)
    assert d[0, 1] == 0 and d[0, 2] == pytest.approx(4.0) and d[2, 0] == pytest.approx(4.0)
    assert M.grid_ed(g[0], g[2]) == pytest.approx(4.0)
    assert M.mean_pairwise(d) == pytest.approx((0 + 4 + 4) * 2 / 6)
    p = M.grid_to_points(g[0])
    assert len(p) == 8 and np.allclose(p.mean(0), 0)
    assert np.linalg.norm(p, axis=1).max() == pytest.approx(1.0)
    # Placement does not matter after the rescaling: the two cubes give the same points.
    assert M.chamfer(p, M.grid_to_points(g[2])) == pytest.approx(0.0, abs=1e-12)


def test_cov_mmd_of_a_set_against_itself():
    rng = np.random.default_rng(3)
    sets = rng.uniform(-0.5, 0.5, (12, 128, 3))
    d = M.chamfer_matrix(sets, sets)
    assert M.coverage(d) == 1.0
    assert M.mmd(d) == pytest.approx(0.0, abs=1e-6)
    assert M.coverage(d[:1]) == pytest.approx(1 / 12)  # one generated shape covers one


def test_jsd_identical_and_disjoint():
    rng = np.random.default_rng(4)
    a = rng.uniform(-0.2, 0.2, (10, 500, 3))
    assert M.jsd(a, a) == pytest.approx(0.0, abs=1e-12)
    left, right = a - [0.25, 0, 0], a + [0.25, 0, 0]  # no common nearest grid point
    assert M.jsd(left, right, base=np.e) == pytest.approx(np.log(2))
    assert M.jsd(left, right) == pytest.approx(1.0)  # Achlioptas' base 2
    grid = M.jsd_grid()
    assert np.linalg.norm(grid, axis=1).max() <= 0.5 and len(grid) < 28 ** 3


def test_one_nna_same_distribution_and_separated():
    rng = np.random.default_rng(5)
    # Each "shape" is one point here; the distance between two is their squared distance.
    g, r = rng.normal(size=(300, 3)), rng.normal(size=(300, 3))

    def dist(a, b):
        return ((a[:, None] - b[None]) ** 2).sum(-1)

    acc = M.one_nna(dist(g, g), dist(g, r), dist(r, r))
    assert 0.42 < acc < 0.58
    far = r + [20, 0, 0]
    assert M.one_nna(dist(g, g), dist(g, far), dist(far, far)) == 1.0


def test_set_metrics_and_novelty():
    rng = np.random.default_rng(6)
    ref = rng.uniform(-0.4, 0.4, (8, 256, 3))
    m, mats = M.set_metrics(ref, ref, nna_points=64)
    assert m.cov == 1.0 and m.mmd == pytest.approx(0, abs=1e-6) and m.jsd == pytest.approx(0)
    assert m.scaled()["cov_pct"] == 100.0
    # 57 of 100 is 57 %, exactly (0.57 * 100 is 56.99999999999999 in floating point)
    assert M.SetMetrics(cov=0.57, mmd=0.0, jsd=0.0, nna=0.29).scaled()["cov_pct"] == 57.0
    assert M.SetMetrics(cov=0.57, mmd=0.0, jsd=0.0, nna=0.29).scaled()["nna_pct"] == 29.0
    nov = M.novelty(mats["gen_ref"], threshold=1e-4)
    assert nov.copy_fraction == 1.0 and np.array_equal(nov.nearest_index, np.arange(8))
