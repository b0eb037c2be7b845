"""PSN training pairs: distinct parts, target outside the assembly, union volumes, both splits."""
from types import SimpleNamespace

import numpy as np

from weights_tools.pairs import assembly_volumes, enumerate_shape_pairs, make_pairs, part_grids

R = 8


def fake_dataset(counts=(4, 3, 4, 3, 4), seed=0):
    """Shapes with overlapping random part grids, in the CONVENTIONS.md layout (bit-packed)."""
    rng = np.random.default_rng(seed)
    ptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)
    P = int(ptr[-1])
    placed = rng.random((P, R, R, R)) < 0.4  # dense: parts overlap, so sum != union
    part = rng.random((P, R, R, R)) < 0.3
    parts = {
        "shape_index": np.repeat(np.arange(len(counts)), counts).astype(np.int32),
        "label": np.concatenate([np.arange(c) for c in counts]).astype(np.int16),
        "placed_grid": np.packbits(placed.reshape(P, -1), axis=1),
        "part_grid": np.packbits(part.reshape(P, -1), axis=1),
    }
    shapes = {"name": np.array([f"s{i}" for i in range(len(counts))]), "part_ptr": ptr}
    meta = {"resolution": R, "split": {"train": ["s0", "s1", "s2"], "test": ["s3", "s4"]}}
    return SimpleNamespace(meta=meta, parts=parts, shapes=shapes), placed, part


def test_enumeration_counts():
    assert len(enumerate_shape_pairs(4)) == 28
    assert len(enumerate_shape_pairs(3)) == 9
    for mask, t in enumerate_shape_pairs(4):
        assert 0 < mask < 15 and not mask >> t & 1


def test_pairs_distinct_target_outside_and_splits():
    ds, _, _ = fake_dataset()
    train, test = make_pairs(ds, "train", 0), make_pairs(ds, "test", 0)
    assert len(train) == 28 + 9 + 28 and len(test) == 9 + 28
    assert set(train.shape_index) == {0, 1, 2} and set(test.shape_index) == {3, 4}
    ptr = ds.shapes["part_ptr"]
    for pairs in (train, test):
        seen = set()
        for i in range(len(pairs)):
            a = pairs.assembly_parts(i)
            s = pairs.shape_index[i]
            assert len(a) == len(set(a)) >= 1
            assert len(a) <= ptr[s + 1] - ptr[s] - 1
            assert pairs.target_part[i] not in a
            assert all(ptr[s] <= p < ptr[s + 1] for p in a + [pairs.target_part[i]])
            seen.add((s, tuple(a), pairs.target_part[i]))
        assert len(seen) == len(pairs)  # every combination once


def test_union_not_sum():
    ds, placed, part = fake_dataset()
    pairs = make_pairs(ds, "train", 1)
    idx = [i for i in range(len(pairs)) if len(pairs.assembly_parts(i)) >= 2][:5]
    vol = assembly_volumes(ds, pairs, idx)
    assert vol.dtype == bool and vol.shape == (5, R, R, R)
    for r, i in enumerate(idx):
        a = pairs.assembly_parts(i)
        np.testing.assert_array_equal(vol[r], np.any(placed[a], axis=0))
        assert placed[a].sum(0).max() > 1  # the parts overlap, so a sum would exceed 1
    np.testing.assert_array_equal(part_grids(ds, pairs.target_part[idx]), part[pairs.target_part[idx]])


def test_seeded():
    ds, _, _ = fake_dataset()
    a, b, c = make_pairs(ds, "train", 3), make_pairs(ds, "train", 3), make_pairs(ds, "train", 4)
    for f in ("shape_index", "assembly_mask", "target_part"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    assert not np.array_equal(a.target_part, c.target_part)
    s1, s2 = make_pairs(ds, "train", 3, max_per_shape=5), make_pairs(ds, "train", 3, max_per_shape=5)
    assert len(s1) == 15
    np.testing.assert_array_equal(s1.assembly_mask, s2.assembly_mask)


def test_loader_style_dataset():
    """weights_tools.dataset.Dataset exposes part_ptr/label/resolution and grid methods."""
    ds, placed, part = fake_dataset()
    loader = SimpleNamespace(meta={"split": {"train": [0, 1, 2], "test": [3, 4]}}, resolution=R,
                             part_ptr=ds.shapes["part_ptr"], label=ds.parts["label"],
                             placed_grids=lambda i: placed[i], part_grids=lambda i: part[i])
    a, b = make_pairs(ds, "test", 2), make_pairs(loader, "test", 2)
    np.testing.assert_array_equal(a.target_part, b.target_part)
    idx = np.arange(len(a))
    np.testing.assert_array_equal(assembly_volumes(ds, a, idx), assembly_volumes(loader, b, idx))
    np.testing.assert_array_equal(part_grids(loader, [1, 5]), part[[1, 5]])
