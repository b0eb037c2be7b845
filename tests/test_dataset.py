"""Dataset preprocessing and loading: determinism, labels, placement round trip, split, samples."""
from __future__ import annotations

import json

import numpy as np
import pytest

from tests.meshes import cube
from weights_tools.dataset import (DatasetError, content_hash, iou, load_dataset, place_grid,
                                   preprocess)
from weights_tools.shapes import Part, Shape


def box(lo, hi) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    v, f = cube(size=1.0)
    return (v + 0.5) * (hi - lo) + lo, f


def boxy_chair(i: int) -> Shape:
    """A chair of boxes whose parts are several voxels thick (clean IoU at 64^3)."""
    w = 0.5 + 0.05 * i
    parts = [Part("seat", *box((-w, -0.5, 0.4), (w, 0.5, 0.7))),
             Part("back", *box((-w, 0.2, 0.7), (w, 0.5, 1.3 + 0.05 * i))),
             Part("legs", *box((-w, -0.5, 0.0), (w, 0.5, 0.4)))]
    if i % 2:
        parts.append(Part("arms", *box((-w - 0.3, -0.4, 0.7), (-w, 0.2, 1.0))))
    return Shape(f"boxy_{i}", "chair", parts)


SHAPES = [boxy_chair(i) for i in range(5)]


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    a = tmp_path_factory.mktemp("a")
    summary = preprocess(SHAPES, "chair", a, samples=1024, seed=3, progress=False)
    return a, summary, load_dataset(a)


def test_same_seed_same_bytes(built, tmp_path):
    a, summary, _ = built
    s2 = preprocess(SHAPES, "chair", tmp_path, samples=1024, seed=3, progress=False)
    assert s2.hash == summary.hash
    for f in ("parts.npz", "shapes.npz", "meshes.npz", "fractions.npz", "meta.json"):
        assert (a / f).read_bytes() == (tmp_path / f).read_bytes(), f


def test_hash_is_of_the_arrays_not_the_zip_files(built, tmp_path):
    """The same arrays in a differently written file (another zip time or compression) keep
    the hash; a changed value changes it."""
    import shutil

    a, summary, _ = built
    assert content_hash(a) == summary.hash
    b = tmp_path / "b"
    shutil.copytree(a, b)
    with np.load(a / "shapes.npz") as z:
        arrays = {k: z[k] for k in z.files}
    np.savez(b / "shapes.npz", **arrays)  # uncompressed: other bytes, same content
    assert (b / "shapes.npz").read_bytes() != (a / "shapes.npz").read_bytes()
    assert content_hash(b) == summary.hash
    arrays["part_ptr"] = arrays["part_ptr"].copy()
    arrays["part_ptr"][-1] += 1
    np.savez(b / "shapes.npz", **arrays)
    assert content_hash(b) != summary.hash


def test_labels_and_counts(built):
    _, summary, d = built
    assert d.labels == ["seat", "back", "legs", "arms"]
    assert d.names == [s.name for s in SHAPES]
    for i, s in enumerate(SHAPES):
        assert [d.labels[d.label[p]] for p in d.parts_of_shape(i)] == s.labels
    assert summary.label_counts == {"seat": 5, "back": 5, "legs": 5, "arms": 2}
    assert summary.part_count_histogram == {"3": 3, "4": 2}
    meta = json.loads((built[0] / "meta.json").read_text())
    assert meta["hash"] == summary.hash and meta["resolution"] == 64


def test_frames(built):
    _, _, d = built
    assert d.scale.max() <= 1.0 + 1e-6 and d.scale.min() > 0
    assert np.abs(d.translation).max() <= 0.5 + 1e-6
    for i in range(len(d)):
        v = np.concatenate([d.part_mesh(p)[0] for p in d.parts_of_shape(i)])
        ext = v.max(0) - v.min(0)
        assert abs(ext.max() - 1) < 1e-5 and np.abs(v.max(0) + v.min(0)).max() < 1e-5
        assert np.abs(d.surface_points[i]).max() <= 0.5 + 1e-5
    g = d.part_grids()
    assert g.shape == (d.n_parts, 64, 64, 64) and g.dtype == bool
    assert (d.part_grids(3) == g[3]).all() and (d.placed_grids([1, 2]) == d.placed_grids()[1:3]).all()


def test_placement_round_trip(built):
    _, _, d = built
    ious = [iou(place_grid(d.part_fractions(p), d.scale[p], d.translation[p]), d.placed_grids(p))
            for p in range(d.n_parts)]
    # Two quantisations (part grid, then shape grid) can each move a face by half a voxel, so a
    # 15-voxel slab may lose 2 voxels (IoU ~0.87); on average the round trip is >= 0.9.
    assert np.mean(ious) >= 0.93 and min(ious) >= 0.85, np.round(ious, 3)


def test_split(built):
    _, _, d = built
    tr, te = set(d.train_shapes.tolist()), set(d.test_shapes.tolist())
    assert not tr & te and tr | te == set(range(len(d))) and len(te) == 1
    parts = np.concatenate([d.split_parts("train"), d.split_parts("test")])
    assert sorted(parts.tolist()) == list(range(d.n_parts))


def test_samples_agree_with_grid(built):
    _, _, d = built
    assert d.sample_points.shape == (d.n_parts, 1024, 3)
    for p in range(d.n_parts):
        q = d.sample_points[p].astype(np.float64)
        occ = d.sample_occ[p].astype(bool)
        assert 0.2 < occ[:512].mean() < 0.8  # near-surface half straddles the surface
        ijk = np.clip(np.floor((q + 0.5) * 64).astype(int), 0, 63)
        agree = (d.part_grids(p)[tuple(ijk.T)] == occ).mean()
        assert agree > 0.75, (p, agree)  # disagreement only within a coarse voxel of the surface
        far = d.part_grids(p)[tuple(ijk[512:].T)] == occ[512:]
        assert far.mean() > 0.95


@pytest.mark.parametrize("category", ["chair", "airplane", "guitar"])
def test_procedural_round_trip(tmp_path, category):
    """Normalised grid -> (s, t) -> placed grid reproduces the stored placed grid.

    Resampled from the stored sub-voxel fractions: the mean part IoU is >= 0.9 and every part
    survives; whole shapes (union of the parts) >= 0.9 on average. The binary grid alone does
    measurably worse (thin parts: its faces are known only to half a voxel)."""
    procedural = pytest.importorskip("weights_tools.procedural")
    shapes = procedural.generate_many(category, 8, seed=0)
    preprocess(shapes, category, tmp_path, samples=256, progress=False)
    d = load_dataset(tmp_path)
    assert d.meta["format_version"] == 2 and (tmp_path / "fractions.npz").is_file()
    part_iou, binary_iou, shape_iou = [], [], []
    for i in range(len(d)):
        ps = list(d.parts_of_shape(i))
        placed = [place_grid(d.part_fractions(p), d.scale[p], d.translation[p]) for p in ps]
        for p, g in zip(ps, placed):
            assert d.placed_grids(p).any(), (category, i, d.label_name(p))
            part_iou.append(iou(g, d.placed_grids(p)))
            binary_iou.append(iou(place_grid(d.part_grids(p), d.scale[p], d.translation[p]),
                                  d.placed_grids(p)))
        shape_iou.append(iou(np.logical_or.reduce(placed), d.placed_grids(ps).any(0)))
    print(category, "part IoU mean", np.mean(part_iou), "binary", np.mean(binary_iou),
          "shape IoU mean", np.mean(shape_iou), "min", np.min(shape_iou))
    assert np.mean(part_iou) >= 0.9, np.round(part_iou, 3)
    assert np.mean(shape_iou) >= 0.9 and np.min(shape_iou) >= 0.85, np.round(shape_iou, 3)
    assert np.mean(part_iou) > np.mean(binary_iou)
    # fractions agree with the binary grid where they are certain
    f = d.part_fractions(ps[0])
    g = d.part_grids(ps[0])
    assert ((f == 1) <= g).all() and ((f == 0) <= ~g).all()


def test_bad_shapes_skipped(tmp_path):
    one = Shape("lonely", "chair", [Part("seat", *box((0, 0, 0), (1, 1, 1)))])
    odd = Shape("oddlabel", "chair", [Part("seat", *box((0, 0, 0), (1, 1, 1))),
                                     Part("wheel", *box((0, 0, 1), (1, 1, 2)))])
    s = preprocess([one, SHAPES[0], odd], "chair", tmp_path, samples=256, progress=False)
    assert s.n_shapes == 1
    assert any("lonely" in w for w in s.warnings) and any("wheel" in w for w in s.warnings)


def test_corrupt_files(built, tmp_path):
    import shutil
    d = tmp_path / "d"
    shutil.copytree(built[0], d)
    (d / "shapes.npz").write_bytes(b"garbage")
    with pytest.raises(DatasetError, match="shapes.npz"):
        load_dataset(d)
    (d / "parts.npz").unlink()
    with pytest.raises(DatasetError, match="parts.npz"):
        load_dataset(d)
    with pytest.raises(DatasetError, match="meta.json"):
        load_dataset(tmp_path / "nothing")


def test_label_frequency_counts_training_shapes_only(built):
    """What synthesis plans label sets from: per label, the fraction of *training* shapes that
    have it (arms only on the odd boxy chairs)."""
    from weights_tools.train import dataset_summary, label_frequency

    _, _, d = built
    train = [int(s) for s in d.meta["split"]["train"]]
    freq = label_frequency(d)
    assert list(freq) == d.labels
    assert freq["seat"] == freq["back"] == freq["legs"] == 1.0
    assert freq["arms"] == pytest.approx(sum(i % 2 for i in train) / len(train), abs=1e-4)
    assert dataset_summary(d, "x")["label_frequency"] == freq


def test_sampler_data_must_be_another_dataset_of_the_category(built, tmp_path):
    """``train --stage sampler --sampler-data``: another dataset of the same category is read
    whole (every part, shapes of both splits); the training dataset itself or another category
    is refused."""
    from weights_tools.train import _other_dataset

    a, summary, ds = built
    b = tmp_path / "b"
    other = preprocess(SHAPES[:3], "chair", b, samples=1024, seed=4, progress=False)
    data, info = _other_dataset(str(b), ds)
    assert info["hash"] == other.hash and info["n_shapes"] == 3
    assert data.part32.shape[0] == sum(len(s.parts) for s in SHAPES[:3])
    with pytest.raises(SystemExit, match="training dataset itself"):
        _other_dataset(str(a), ds)
    c = tmp_path / "c"
    plane = Shape("plane", "airplane", [Part("body", *box((-0.2, -1, -0.2), (0.2, 1, 0.2))),
                                        Part("wings", *box((-1, -0.2, -0.05), (1, 0.2, 0.05)))])
    preprocess([plane, plane], "airplane", c, samples=256, seed=0, progress=False)
    with pytest.raises(SystemExit, match="not this category"):
        _other_dataset(str(c), ds)
