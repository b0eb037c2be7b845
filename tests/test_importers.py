"""Importers: PQ-NET fixtures (part counts, placement round trip), OBJ groups, .blend collections,
and bad inputs (each reported by name while the rest imports)."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from tests.meshes import cube
from weights_tools.dataset import iou, load_dataset, place_grid

FIXTURES = Path(__file__).resolve().parents[2] / "shared" / "data" / "partnet_chairs"


def test_pqnet_fixtures(tmp_path):
    h5py = pytest.importorskip("h5py")
    if not FIXTURES.is_dir():
        pytest.skip(f"fixtures not found: {FIXTURES}")
    from weights_tools.importers.pqnet import import_pqnet, to_ours

    src = tmp_path / "src"
    shutil.copytree(FIXTURES, src)
    (src / "999.h5").write_bytes(b"not an hdf5 file")
    s = import_pqnet(src, tmp_path / "out", samples=256, progress=False)
    assert any("999.h5" in w for w in s.warnings)
    d = load_dataset(tmp_path / "out")
    files = sorted(FIXTURES.glob("*.h5"))
    assert len(d) == len(files) == 8
    for i, name in enumerate(d.names):
        with h5py.File(FIXTURES / f"{name}.h5", "r") as f:
            n = int(f.attrs["n_parts"])
            mask = to_ours(f["shape_voxel64"][:])
        parts = list(d.parts_of_shape(i))
        assert len(parts) == n
        for k, p in enumerate(parts):
            placed = place_grid(d.part_fractions(p), d.scale[p], d.translation[p])
            assert iou(placed, mask == k + 1) >= 0.9, (name, k)
    # Our frame is Z up: every chair is tall along Z.
    assert np.ptp(d.surface_points[:, :, 2], axis=1).min() > 0.3


def _box_obj(lo, hi) -> tuple[list[str], list[str]]:
    v, f = cube(size=1.0)
    v = (v + 0.5) * (np.asarray(hi) - lo) + lo
    vs = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in v]
    # Quads fan-triangulated by the reader; write them with negative (relative) indices.
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    fs = ["f " + " ".join(f"{q - 8}/1" for q in quad) for quad in quads]
    return vs, fs


def _write_obj(path: Path, groups: list[tuple[str | None, tuple, tuple]]) -> None:
    lines = ["# test"]
    for label, lo, hi in groups:
        vs, fs = _box_obj(lo, hi)
        lines += vs + ([f"g {label}"] if label else []) + fs
    path.write_text("\n".join(lines) + "\n")


CHAIR = [("seat", (0, 0, 0.4), (1, 1, 0.7)), ("back", (0, 0.7, 0.7), (1, 1, 1.5)),
         ("legs", (0, 0, 0), (1, 1, 0.4))]


def test_obj_groups(tmp_path):
    from weights_tools.importers.obj_groups import import_obj_dir

    src = tmp_path / "objs"
    src.mkdir()
    _write_obj(src / "a.obj", CHAIR)
    _write_obj(src / "b.obj", CHAIR[:2] + [("legs", (0, 0, 0), (0.3, 0.3, 0.4)),
                                           ("legs", (0.7, 0.7, 0), (1, 1, 0.4))])
    _write_obj(src / "c_one_part.obj", CHAIR[:1])
    _write_obj(src / "d_unlabelled.obj", [(None, (0, 0, 0), (1, 1, 1))] + CHAIR)
    s = import_obj_dir(src, tmp_path / "out", category="chair", samples=256, progress=False)
    assert any("c_one_part" in w and "part" in w for w in s.warnings)
    assert any("d_unlabelled" in w and "before any" in w for w in s.warnings)
    d = load_dataset(tmp_path / "out")
    assert d.names == ["a", "b"]
    for i in range(2):
        ps = list(d.parts_of_shape(i))
        assert [d.label_name(p) for p in ps] == ["seat", "back", "legs"]
        v = np.concatenate([d.part_mesh(p)[0] for p in ps])
        # bbox 1 x 1 x 1.5 -> shape frame: centred, longest (Z) side 1
        np.testing.assert_allclose(v.max(0) - v.min(0), [1 / 1.5, 1 / 1.5, 1], atol=1e-5)
    assert len(d.part_mesh(int(d.part_ptr[1]) + 2)[1]) == 24  # two merged leg boxes


def test_blend_collections(tmp_path):
    bpy = pytest.importorskip("bpy")
    from weights_tools.importers.blend_collections import import_blend

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene

    def add_box(coll, name, lo, hi, label=None):
        v, f = cube(size=1.0)
        v = (v + 0.5) * (np.asarray(hi, float) - lo) + lo
        me = bpy.data.meshes.new(name)
        me.from_pydata(v.tolist(), [], f.tolist())
        ob = bpy.data.objects.new(name, me)
        if label:
            ob["dp_label"] = label
        coll.objects.link(ob)
        return ob

    for k, name in enumerate(["chair_a", "chair_b"]):
        c = bpy.data.collections.new(name)
        scene.collection.children.link(c)
        for label, lo, hi in CHAIR:
            lo = np.asarray(lo, float) + [k, 0, 0]
            hi = np.asarray(hi, float) + [k, 0, 0]
            add_box(c, f"{label}.00{k + 1}" if k else label, lo, hi)
        if k:  # an extra leg object labelled by property, and a non-mesh object
            add_box(c, "leg_extra", [k, 0, 0], [k + 0.2, 0.2, 0.4], label="legs")
            c.objects.link(bpy.data.objects.new("an_empty", None))
    scene.collection.children.link(bpy.data.collections.new("empty_one"))
    lonely = bpy.data.collections.new("lonely")
    scene.collection.children.link(lonely)
    add_box(lonely, "seat", (0, 0, 0), (1, 1, 1))
    path = tmp_path / "shapes.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))

    s = import_blend(path, tmp_path / "out", category="chair", samples=256, progress=False)
    assert any("empty_one" in w for w in s.warnings)
    assert any("an_empty" in w for w in s.warnings)
    assert any("lonely" in w for w in s.warnings)
    d = load_dataset(tmp_path / "out")
    assert d.names == ["chair_a", "chair_b"]
    for i in range(2):
        ps = list(d.parts_of_shape(i))
        assert sorted(d.label_name(p) for p in ps) == ["back", "legs", "seat"]
        v = np.concatenate([d.part_mesh(p)[0] for p in ps])
        np.testing.assert_allclose(v.max(0) - v.min(0), [1 / 1.5, 1 / 1.5, 1], atol=1e-5)
