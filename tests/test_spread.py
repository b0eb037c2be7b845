"""The batch spread (engine/spread.py): known distances, a known farthest-first order, and one
shape kept per group of near-duplicates."""
from __future__ import annotations

import numpy as np
import pytest

from diverse_parts.engine import spread as S
from tests.meshes import cube, uv_sphere


def box(lo, hi):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    v, f = cube(size=1.0)
    return (v + 0.5) * (hi - lo) + lo, f


def test_surface_samples_lie_on_the_surface_and_normalise_to_the_shape_frame():
    v, f = box((0, 0, 0), (2.0, 1.0, 0.5))
    p = S.surface_samples([(v, f)], 4000, np.random.default_rng(0))
    on_face = np.isclose(p, 0).any(1) | np.isclose(p, [2.0, 1.0, 0.5]).any(1)
    assert on_face.all() and (p >= -1e-12).all() and (p <= [2.0, 1.0, 0.5 + 1e-12]).all()
    # area-weighted: the two 2 x 1 faces hold 2 / 7 of the area each (total 7)
    assert np.isclose(p[:, 2], 0).mean() == pytest.approx(2 / 7, abs=0.03)
    q = S.shape_points([(v * 10 + 3, f)], 512, seed=1)  # moved and scaled: the same frame
    assert q.shape == (512, 3)
    assert np.allclose(q.max(0) - q.min(0), [1.0, 0.5, 0.25], atol=0.02)
    assert np.allclose((q.max(0) + q.min(0)) / 2, 0, atol=1e-12)
    with pytest.raises(ValueError, match="without area"):
        S.surface_samples([(np.zeros((3, 3)), np.array([[0, 1, 2]]))], 8,
                          np.random.default_rng(0))


def test_chamfer_matrix_of_identical_and_shifted_sets():
    a = np.array([[0.0, 0, 0], [10, 0, 0], [0, 10, 0]])  # far apart: each point's nearest is
    shift = np.array([0.3, 0.4, 0.0])                     # its own shifted copy
    d = S.chamfer_matrix([a, a.copy(), a + shift])
    assert d.shape == (3, 3) and np.allclose(d, d.T) and np.allclose(np.diag(d), 0)
    assert d[0, 1] == 0
    assert d[0, 2] == pytest.approx(2 * 0.25)   # squared distance 0.25, both directions
    with pytest.raises(ValueError, match="one size"):
        S.chamfer_matrix([a, a[:2]])
    assert S.chamfer_matrix([]).shape == (0, 0)


def test_farthest_first_starts_at_the_medoid_and_takes_the_farthest_next():
    x = np.array([0.0, 1.0, 2.0, 10.0, 11.0])
    d = np.abs(x[:, None] - x[None, :])
    # sums of distances 24, 21, 20, 28, 31: the medoid is 2; then 11 (9 away), 0 (2 away),
    # then 1 and 10 are both 1 away: the lower index first
    assert S.farthest_first(d, 5) == [2, 4, 0, 1, 3]
    assert S.farthest_first(d, 2) == [2, 4] and S.farthest_first(d, 0) == []
    # going on from given shapes: 0 and 1 kept, then 11 (10 away), then 10 and 2 (1 away each)
    assert S.farthest_first(d, 5, start=[0, 1]) == [0, 1, 4, 2, 3]
    with pytest.raises(ValueError, match="cannot keep 6 of 5"):
        S.farthest_first(d, 6)


def test_spread_pick_keeps_one_shape_of_each_near_duplicate_group():
    forms = [[box((0, 0, 0), (1, 1, 1))],                       # a cube
             [box((0, 0, 0), (1, 0.2, 0.2))],                   # a bar
             [box((0, 0, 0), (1, 1, 0.1)), box((0, 0, 0.9), (0.1, 0.1, 1))],  # a table-ish
             [uv_sphere(0.5, 24, 12)]]                          # a ball
    pool, group = [], []
    for g, meshes in enumerate(forms):
        for copy in range(3):  # three samplings of each form: near-duplicates of each other
            pool.append(S.shape_points(meshes, 256, seed=10 * g + copy))
            group.append(g)
    order = np.random.default_rng(0).permutation(len(pool))
    pool, group = [pool[i] for i in order], [group[i] for i in order]
    kept = S.spread_pick(pool, 4)
    assert kept == sorted(kept)                      # in the pool's order
    assert sorted(group[i] for i in kept) == [0, 1, 2, 3]
    assert S.spread_pick(pool[:3], 5) == [0, 1, 2]   # a pool no larger than asked: all of it


def test_spread_pick_spreads_the_whole_shapes_and_fills_in_with_faulty_ones_only_when_short():
    x = np.array([0.0, 1.0, 2.0, 10.0, 11.0, 30.0])  # 30: the broken one, far from the rest
    pool = [np.array([[v, 0.0, 0.0]]) for v in x]
    assert 5 in S.spread_pick(pool, 3)                # unmasked, the outlier is kept
    whole = [True, True, True, True, True, False]
    kept = S.spread_pick(pool, 3, whole=whole)
    assert 5 not in kept and len(kept) == 3 and kept == sorted(kept)
    assert kept == sorted(S.spread_pick(pool[:5], 3))  # the spread of the whole ones alone
    # two whole of six (2 and 10): both kept, then the faulty ones farthest from them (30,
    # then 0, 2 away from 2, before 11, 1 away from 10)
    few = [False, False, True, True, False, False]
    assert S.spread_pick(pool, 3, whole=few) == [2, 3, 5]
    assert S.spread_pick(pool, 4, whole=few) == [0, 2, 3, 5]
    assert S.spread_pick(pool, 2, whole=[False] * 6) == S.spread_pick(pool, 2)  # none whole
    with pytest.raises(ValueError, match="whole has 2 entries"):
        S.spread_pick(pool, 3, whole=[True, False])
