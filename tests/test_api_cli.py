"""The headless API and the generate / reroll commands on the shipped chair weights:
determinism, shards == one run, resume, the .blend / .glb outputs, rerolls that touch only the
named part, and clear failures for bad input (skipped only while the weights are missing)."""
from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from diverse_parts import api, cli  # noqa: E402
from diverse_parts.__main__ import main as dp_main  # noqa: E402
from diverse_parts.blender import jobs  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
HAVE_SHIPPED = (ROOT / "diverse_parts" / "weights" / "chair" / "manifest.json").is_file()
# Another folder of chair weights to run these tests with (e.g. a training run's export).
TEST_WEIGHTS = os.environ.get("DIVERSE_PARTS_TEST_WEIGHTS", "")
pytestmark = pytest.mark.skipif(not (HAVE_SHIPPED or TEST_WEIGHTS),
                                reason="shipped chair weights not trained yet "
                                "(diverse_parts/weights/chair/manifest.json is missing)")

SMALL = ["--category", "chair", "--count", "2", "--iterations", "1", "--seed", "3"]
PER_SHAPE = (".obj", ".mtl", ".glb", ".png", ".npz", ".json")


@pytest.fixture(scope="module", autouse=True)
def weights():
    """The shipped weights (no extra folder), or $DIVERSE_PARTS_TEST_WEIGHTS."""
    old = os.environ.pop(jobs.WEIGHTS_ENV, None)
    if TEST_WEIGHTS:
        os.environ[jobs.WEIGHTS_ENV] = TEST_WEIGHTS
    jobs.clear_sessions()
    was_registered = hasattr(bpy.types.Scene, "diverse_parts")
    yield
    jobs.clear_sessions()
    # The API registers the add-on on first use; leave Blender as this module found it, so
    # tests that register it themselves run in any order.
    if not was_registered and hasattr(bpy.types.Scene, "diverse_parts"):
        import diverse_parts

        diverse_parts.unregister()
    os.environ.pop(jobs.WEIGHTS_ENV, None)
    if old is not None:
        os.environ[jobs.WEIGHTS_ENV] = old


@pytest.fixture(scope="module")
def runs(weights, tmp_path_factory):
    """One unsharded run, and the same shapes again as two shards in another folder."""
    base = tmp_path_factory.mktemp("gen")
    one, sharded = base / "one", base / "sharded"
    assert dp_main(["generate", *SMALL, "--out", str(one)]) == 0
    for i in range(2):
        assert dp_main(["generate", *SMALL, "--shard", f"{i}/2", "--out", str(sharded)]) == 0
    return one, sharded


def _blend_parts(path: Path) -> dict:
    """{(collection, object): (label, name of mesh, vertex bytes, face bytes, matrix)}."""
    bpy.ops.wm.open_mainfile(filepath=str(path))
    out = {}
    for coll in bpy.data.collections:
        for o in coll.objects:
            co = np.empty(len(o.data.vertices) * 3, np.float32)
            o.data.vertices.foreach_get("co", co)
            fv = np.empty(len(o.data.loops), np.int32)
            o.data.loops.foreach_get("vertex_index", fv)
            out[(coll.name, o.name)] = (o.get("dp_label"), o.data.name, co.tobytes(),
                                        fv.tobytes(), tuple(map(tuple, o.matrix_world)),
                                        dict(o.items()).keys(),
                                        tuple(m.name for m in o.data.materials))
    return out


def test_seeded_runs_are_identical_and_shards_equal_one_run(runs):
    one, sharded = runs
    names = sorted(p.stem for p in one.glob("chair_*.json"))
    assert names == ["chair_0000", "chair_0001"]
    for name in names:
        for ext in PER_SHAPE:  # made twice, in different processes' orders: same bytes
            assert (one / f"{name}{ext}").read_bytes() == (sharded / f"{name}{ext}").read_bytes()
    whole = _blend_parts(one / "shapes.blend")
    parts = {**_blend_parts(sharded / "shapes-0-of-2.blend"),
             **_blend_parts(sharded / "shapes-1-of-2.blend")}
    assert whole == parts
    assert (one / "contact.png").stat().st_size > 0
    assert not list(one.glob(".*")), "temporary files left behind"


def test_a_rerun_resumes_and_changes_nothing(runs):
    one, _ = runs
    before = {p.name: p.read_bytes() for p in one.glob("chair_*")}
    assert dp_main(["generate", *SMALL, "--out", str(one)]) == 0
    assert {p.name: p.read_bytes() for p in one.glob("chair_*")} == before


def test_a_rerun_choosing_among_more_suggestions_makes_the_shapes_again(runs, tmp_path, capsys):
    """``--choose-from 4`` (each round keeps one of 4 suggestions at random) is part of a
    shape's record, so a resumed folder made with the default does not count as complete."""
    import shutil

    one, _ = runs
    again = tmp_path / "again"
    shutil.copytree(one, again)
    capsys.readouterr()
    assert dp_main(["generate", *SMALL, "--choose-from", "4", "--out", str(again)]) == 0
    assert "2 shapes made, 0 already complete" in capsys.readouterr().out
    for k in range(2):
        rec = json.loads((again / f"chair_000{k}.json").read_text())
        assert rec["params"]["choose_from"] == 4
        assert "choose_from" not in json.loads((one / f"chair_000{k}.json").read_text())["params"]


def test_a_rerun_on_other_weights_makes_the_shapes_again(runs, tmp_path, capsys, monkeypatch):
    """A shape's record names the weights that made it (the bundle's fingerprint), so a folder
    resumed after the bundle changed (here one setting, by ``export --set``) is made again
    rather than finished with the old weights' shapes; on the same weights it resumes."""
    import shutil

    from weights_tools import export

    one, _ = runs
    bundle = tmp_path / "weights" / "chair"
    shutil.copytree(api.session("chair").bundle, bundle)
    assert export.main(["--out", str(bundle), "--set", "psn_cimle.bank_pull=0.3"]) == 0
    again = tmp_path / "again"
    shutil.copytree(one, again)
    monkeypatch.setenv(jobs.WEIGHTS_ENV, str(bundle.parent))  # restored after the test
    jobs.clear_sessions()
    try:
        capsys.readouterr()
        for made, done in ((2, 0), (0, 2)):
            assert dp_main(["generate", *SMALL, "--out", str(again)]) == 0
            assert f"{made} shapes made, {done} already complete" in capsys.readouterr().out
    finally:
        jobs.clear_sessions()  # later tests load the weights they expect
    for k in range(2):
        new, first = (json.loads((d / f"chair_000{k}.json").read_text())["params"]
                      for d in (again, one))
        assert new["weights"] != first["weights"]
        assert {**new, "weights": None} == {**first, "weights": None}


def test_a_rerun_without_the_snap_makes_the_shapes_again(runs, tmp_path, capsys):
    """``--no-snap`` (a session option, the add-on's Snap Into Contact preference) is part of a
    shape's record, so a folder made with the snap is made again, and then resumes. Placement
    draws switched off change nothing for the chair, whose bundle has none, so its record and
    the folder stay as they were."""
    import shutil

    one, _ = runs
    again = tmp_path / "again"
    shutil.copytree(one, again)
    capsys.readouterr()
    for flags, made, done in ((["--fixed-placement"], 0, 2), (["--no-snap"], 2, 0),
                              (["--no-snap"], 0, 2)):
        assert dp_main(["generate", *SMALL, *flags, "--out", str(again)]) == 0
        assert f"{made} shapes made, {done} already complete" in capsys.readouterr().out
    for k in range(2):
        new, first = (json.loads((d / f"chair_000{k}.json").read_text())["params"]
                      for d in (again, one))
        assert new.pop("filters") == {"snap_voxels": 0.0} and new == first
    assert api.session("chair").shape_options() == {}  # the default session is untouched


def test_a_pooled_batch_keeps_the_spread_of_the_shapes_grown_and_resumes(runs, tmp_path,
                                                                           capsys):
    """``--pool 2``: 4 shapes grown from (seed, j), the 2 kept that differ most (engine/spread),
    each with the rank it was grown as; the same as the API's ``generate_shapes(pool=2)``."""
    out = tmp_path / "pooled"
    capsys.readouterr()
    assert dp_main(["generate", *SMALL, "--pool", "2", "--out", str(out)]) == 0
    assert "2 shapes made, 0 already complete" in capsys.readouterr().out
    sess = api.session("chair")
    grown = [api.synthesize_shape(sess, j, "cimle", 1, 3) for j in range(4)]
    want = api.pool_shapes(grown, 2)
    assert len(want) == 2 and want == sorted(want)

    def broken(shape):  # its added part 5 voxels off the rest: a fault the regrowths leave
        last = dataclasses.replace(shape.parts[-1],
                                   scores={**shape.parts[-1].scores, "gap_voxels": 5.0})
        return dataclasses.replace(shape, parts=shape.parts[:-1] + [last])

    marked = [broken(s) if j == want[0] else s for j, s in enumerate(grown)]
    whole = [j for j, s in enumerate(marked) if not s.faulty()]
    assert marked[want[0]].faulty() and len(whole) >= 2
    assert set(api.pool_shapes(marked, 2)) <= set(whole)  # the spread is of the whole ones
    only = [s if j == whole[0] else broken(s) for j, s in enumerate(grown)]
    assert whole[0] in api.pool_shapes(only, 2)   # too few whole: the faulty ones fill in
    recs = [json.loads((out / f"chair_000{k}.json").read_text()) for k in range(2)]
    assert [r["grown_as"] for r in recs] == want
    assert all(r["params"]["pool"] == 2 and r["params"]["count"] == 2 for r in recs)
    for k, j in enumerate(want):  # shape k is the pool's j-th, part for part
        parts = cli.load_parts(out, f"chair_000{k}")
        assert [p[2] for p in parts] == [p.label for p in grown[j].parts]
        assert all(np.array_equal(a[0], b.verts) for a, b in zip(parts, grown[j].parts))
    before = {p.name: p.read_bytes() for p in out.glob("chair_*")}
    assert dp_main(["generate", *SMALL, "--pool", "2", "--out", str(out)]) == 0
    assert "0 shapes made, 2 already complete" in capsys.readouterr().out
    assert {p.name: p.read_bytes() for p in out.glob("chair_*")} == before
    bpy.ops.wm.read_factory_settings(use_empty=True)
    colls = api.generate_shapes("chair", count=2, iterations=1, seed=3, pool=2)
    assert [c["dp_grown_as"] for c in colls] == want and all(c["dp_pool"] == 2 for c in colls)
    assert "dp_grown_as" not in api.generate_shapes("chair", count=1, iterations=1, seed=3)[0]


def test_blend_reopens_with_collections_parts_and_labels(runs):
    one, _ = runs
    parts = _blend_parts(one / "shapes.blend")
    colls = sorted({c for c, _ in parts})
    assert colls == ["chair_0000", "chair_0001"]
    for (coll, name), (label, *_rest) in parts.items():
        assert label in ("seat", "back", "legs", "arms")
        assert name.startswith(f"{coll}_{label}")
    for coll in colls:  # initial part + 1 iteration
        assert sum(c == coll for c, _ in parts) == 2
        rec = json.loads((one / f"{coll}.json").read_text())
        assert sorted(rec["labels"]) == sorted(v[0] for (c, _), v in parts.items() if c == coll)


def test_glb_reimports(runs):
    one, _ = runs
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=str(one / "chair_0000.glb"))
    meshes = [o for o in bpy.context.scene.objects if o.type == "MESH"]
    rec = json.loads((one / "chair_0000.json").read_text())
    assert len(meshes) == len(rec["labels"])
    assert all(len(o.data.polygons) > 0 for o in meshes)


def test_reroll_changes_only_the_named_part(runs, tmp_path):
    one, _ = runs
    src = one / "shapes.blend"
    before = _blend_parts(src)
    assert dp_main(["reroll", "--blend", str(src), "--part", "seat", "--n", "1",
                    "--out", str(tmp_path)]) == 0
    after = _blend_parts(tmp_path / "shapes_seat_1.blend")
    assert after.keys() == before.keys()
    for key, old in before.items():
        new = after[key]
        if old[0] == "seat":
            assert new[2] != old[2], f"{key} was not rerolled"
            assert (new[0], new[1], new[4], new[5], new[6]) == (old[0], old[1], old[4], old[5],
                                                                old[6])
        else:
            assert new == old, f"{key} changed"


def test_api_reroll_part_in_memory(runs):
    one, _ = runs
    bpy.ops.wm.open_mainfile(filepath=str(one / "shapes.blend"))
    coll = bpy.data.collections["chair_0001"]
    others = {o.name: o.data for o in coll.objects if api.part_label(o) != "seat"}
    seat = api.find_part(list(coll.objects), "seat")
    old = seat.data.vertices[0].co.copy()
    meshes = api.reroll_part(coll, "seat", n=1, seed=5)
    assert seat.data == meshes[0] and seat.data.vertices[0].co != old
    assert {o.name: o.data for o in coll.objects if o != seat} == others


def test_api_suggest_and_adopt(runs):
    one, _ = runs
    bpy.ops.wm.open_mainfile(filepath=str(one / "shapes.blend"))
    seat = api.find_part(list(bpy.data.collections["chair_0000"].objects), "seat")
    with pytest.raises(api.AssemblyError, match="unknown suggestion model"):
        api.suggest([seat], n=2, model="nope")
    sugs = api.suggest([seat], n=2, seed=0, category="chair")
    assert 1 <= len(sugs) <= 2 and all(s.name in bpy.data.collections["DP Suggestions"].objects
                                       for s in sugs)
    assert all(isinstance(api.caveats(s), list) for s in sugs)
    adopted = api.adopt(sugs[0])
    assert adopted.name in bpy.data.collections["DP Assembly"].objects
    assert adopted["dp_label"] == adopted.name.split(".")[0]
    with pytest.raises(api.DiversePartsError, match="not a Diverse Parts suggestion"):
        api.adopt(seat)
    with pytest.raises(api.DiversePartsError, match="not a Diverse Parts suggestion"):
        api.caveats(seat)


def test_generate_says_which_shapes_may_look_wrong(tmp_path, capsys):
    """Shape 0 of seed 0 (chair MDN, 3 rounds) is left with its legs off the seat when grown
    once: generate says so in its summary, the shape's record and its collection, and a resumed
    run says it again from the record; grown again (the default), the shape is whole."""
    args = ["generate", "--category", "chair", "--count", "1", "--iterations", "3",
            "--seed", "0", "--model", "mdn"]
    once = tmp_path / "once"
    capsys.readouterr()
    assert dp_main([*args, "--retries", "0", "--out", str(once)]) == 0
    line = "1 shape may look wrong after 0 regrowths: chair_0000 (legs off the rest)"
    assert line in capsys.readouterr().out
    assert json.loads((once / "chair_0000.json").read_text())["faults"] == ["legs off the rest"]
    bpy.ops.wm.open_mainfile(filepath=str(once / "shapes.blend"))
    assert bpy.data.collections["chair_0000"]["dp_faults"] == "legs off the rest"
    assert dp_main([*args, "--retries", "0", "--out", str(once)]) == 0
    assert line in capsys.readouterr().out
    regrown = tmp_path / "regrown"
    assert dp_main([*args, "--out", str(regrown)]) == 0
    assert "may look wrong" not in capsys.readouterr().out
    assert json.loads((regrown / "chair_0000.json").read_text())["faults"] == []
    bpy.ops.wm.read_factory_settings(use_empty=True)
    coll = api.generate_shapes("chair", count=1, iterations=3, seed=0, model="mdn",
                               retries=0)[0]
    assert coll["dp_faults"] == "legs off the rest"


def _fails(argv, capsys) -> str:
    assert dp_main(argv) != 0
    return capsys.readouterr().err


def test_bad_inputs_fail_clearly_and_leave_nothing(runs, tmp_path, capsys):
    one, _ = runs
    out = tmp_path / "out"
    assert "unknown category 'sofa'" in _fails(
        ["generate", "--category", "sofa", "--out", str(out)], capsys)
    assert "unknown suggestion model 'nope'" in _fails(
        ["generate", "--category", "chair", "--model", "nope", "--out", str(out)], capsys)
    assert "--retries must be >= 0" in _fails(
        ["generate", "--category", "chair", "--retries", "-1", "--out", str(out)], capsys)
    assert "--choose-from must be 1..64" in _fails(
        ["generate", "--category", "chair", "--choose-from", "0", "--out", str(out)], capsys)
    assert "--pool must be 1..8" in _fails(
        ["generate", "--category", "chair", "--pool", "0", "--out", str(out)], capsys)
    assert "cannot be split with --shard" in _fails(
        ["generate", *SMALL, "--pool", "2", "--shard", "0/2", "--out", str(out)], capsys)
    assert not out.exists()
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    assert "cannot write to the output folder" in _fails(
        [*["generate"], *SMALL, "--out", str(blocker / "sub")], capsys)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    empty = tmp_path / "empty.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(empty))
    assert "holds no assembly" in _fails(
        ["reroll", "--blend", str(empty), "--part", "back", "--out", str(out)], capsys)
    assert "names no part" in _fails(
        ["reroll", "--blend", str(one / "shapes.blend"), "--part", "wheel", "--out", str(out)],
        capsys)
    assert "no such .blend" in _fails(
        ["reroll", "--blend", str(tmp_path / "missing.blend"), "--part", "back",
         "--out", str(out)], capsys)
    assert not out.exists()
    with pytest.raises(api.CategoryError):
        api.generate_shapes("sofa")
    with pytest.raises(api.AssemblyError, match="unknown suggestion model"):
        api.generate_shapes("chair", model="nope")
    with pytest.raises(api.DiversePartsError, match="retries must be"):
        api.generate_shapes("chair", retries=-1)
    with pytest.raises(api.DiversePartsError, match="choose_from must be"):
        api.generate_shapes("chair", choose_from=65)
    with pytest.raises(api.DiversePartsError, match="pool must be"):
        api.generate_shapes("chair", pool=9)


def test_typical_parts_is_the_bundles_most_common_part_count():
    sess = api.session("chair")
    hist = sess.manifest["dataset"]["part_count_histogram"]
    assert api.typical_parts(sess) == int(max(hist, key=hist.get))
    saved = sess.manifest
    try:  # a bundle whose data has mostly 3-part shapes: 3, not the category table's 4
        sess.manifest = {**saved, "dataset": {**saved["dataset"],
                                              "part_count_histogram": {"3": 9, "4": 1}}}
        assert api.typical_parts(sess) == 3
    finally:
        sess.manifest = saved
