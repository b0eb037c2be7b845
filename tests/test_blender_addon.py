"""The Blender layer with real bpy data: registration, polls, error reports, the job runner
(cancel during a real engine call), big meshes, and a scripted session with the shipped chair
weights (skipped until they exist: untrained models decode no usable part)."""
from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

import diverse_parts  # noqa: E402
from diverse_parts.blender import jobs  # noqa: E402
from diverse_parts.blender import scene as dp_scene  # noqa: E402
from diverse_parts.engine.pipeline import SHAPE_BOX  # noqa: E402
from diverse_parts.engine.voxelize import voxelize_triangles  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "diverse_parts" / "weights"
HAVE_SHIPPED = (SHIPPED / "chair" / "manifest.json").is_file()
# Another folder of chair weights to run the session tests with (e.g. a training run's).
TEST_WEIGHTS = os.environ.get("DIVERSE_PARTS_TEST_WEIGHTS", "")
needs_shipped = pytest.mark.skipif(not (HAVE_SHIPPED or TEST_WEIGHTS),
                                   reason="shipped chair weights not trained yet")


def _untrained_bundle(directory: Path) -> Path:
    """A tiny bundle of untrained chair models (real files, real loader)."""
    import torch

    from diverse_parts.engine import weights
    from diverse_parts.engine.models.classifier import ClassifierConfig, LabelClassifier
    from diverse_parts.engine.models.config import (AutoencoderConfig, ImplicitConfig,
                                                    LocalizerConfig)
    from diverse_parts.engine.models.implicit import ImplicitDecoder
    from diverse_parts.engine.models.pcn import Localizer, PartAutoencoder
    from diverse_parts.engine.models.prior import LatentPrior, PriorConfig
    from diverse_parts.engine.models.psn import make_psn

    torch.manual_seed(0)
    d = directory / "chair"
    d.mkdir(parents=True, exist_ok=True)
    labels = ("seat", "back", "legs", "arms")
    ae = PartAutoencoder(AutoencoderConfig())
    weights.save_module(d, "pcn", ae.eval(), ae.cfg)
    loc = Localizer(LocalizerConfig(assembly_aware=True))
    weights.save_module(d, "localizer", loc.eval(), loc.cfg)
    loc0 = Localizer(LocalizerConfig())
    weights.save_module(d, "localizer_geometry_only", loc0.eval(), loc0.cfg)
    dec = ImplicitDecoder(ImplicitConfig())
    weights.save_module(d, "decoder", dec, dec.cfg)
    clf = LabelClassifier(ClassifierConfig(labels=labels))
    weights.save_module(d, "classifier", clf.eval(), clf.config)
    prior = LatentPrior(PriorConfig())
    weights.save_module(d, "prior", prior, prior.config)
    psn = make_psn("cimle")
    weights.save_module(d, "psn_cimle", psn.eval(), psn.config)
    weights.write_manifest(d, {"labels": list(labels), "category": "chair"})
    return directory


@pytest.fixture(scope="module")
def weights_dir(tmp_path_factory):
    """Shipped weights when trained (no extra folder), else an untrained bundle."""
    old = os.environ.get(jobs.WEIGHTS_ENV)
    path = TEST_WEIGHTS or ("" if HAVE_SHIPPED
                            else str(_untrained_bundle(tmp_path_factory.mktemp("w"))))
    if path:
        os.environ[jobs.WEIGHTS_ENV] = path
    else:
        os.environ.pop(jobs.WEIGHTS_ENV, None)
    yield path
    jobs.clear_sessions()
    if old is None:
        os.environ.pop(jobs.WEIGHTS_ENV, None)
    else:
        os.environ[jobs.WEIGHTS_ENV] = old


@pytest.fixture()
def addon(weights_dir):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    diverse_parts.register()
    yield bpy.context.scene
    diverse_parts.unregister()


def _box(name, size=(1.0, 1.0, 0.15), location=(0.0, 0.0, 0.0), scale=1.0):
    """A closed box mesh object linked to the scene, selected and active."""
    hx, hy, hz = (s / 2 for s in size)
    v = np.array([[x, y, z] for x in (-hx, hx) for y in (-hy, hy) for z in (-hz, hz)])
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata(v.tolist(), [], quads)
    obj = bpy.data.objects.new(name, mesh)
    obj.location = location
    obj.scale = (scale,) * 3
    bpy.context.scene.collection.objects.link(obj)
    return obj


def _select(*objs):
    bpy.ops.object.select_all(action="DESELECT")
    for o in objs:
        o.select_set(True)
    if objs:
        bpy.context.view_layer.objects.active = objs[-1]


def _suggestions():
    return dp_scene.suggestion_objects(bpy.context.scene)


def _torus_mesh(name, n_u, n_v, R=0.7, r=0.3):
    """A closed torus of 2 * n_u * n_v triangles, built vectorised with foreach_set."""
    u = np.linspace(0, 2 * np.pi, n_u, endpoint=False)[:, None]
    w = np.linspace(0, 2 * np.pi, n_v, endpoint=False)[None, :]
    v = np.stack([(R + r * np.cos(w)) * np.cos(u), (R + r * np.cos(w)) * np.sin(u),
                  np.broadcast_to(r * np.sin(w), (n_u, n_v))], -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n_u), np.arange(n_v), indexing="ij")
    a, b = i * n_v + j, ((i + 1) % n_u) * n_v + j
    c, d = ((i + 1) % n_u) * n_v + (j + 1) % n_v, i * n_v + (j + 1) % n_v
    f = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3),
                        np.stack([a, c, d], -1).reshape(-1, 3)])
    mesh = dp_scene.new_mesh(name, v, f)
    obj = bpy.data.objects.new(name, mesh)
    bpy.context.scene.collection.objects.link(obj)
    return obj


# ---- registration, polls, messages ---------------------------------------------------------

def test_register_unregister_twice(weights_dir):
    for _ in range(2):
        diverse_parts.register()
        assert hasattr(bpy.types, "DP_PT_main") and hasattr(bpy.types, "DP_UL_suggestions")
        for name in ("new_initial", "suggest", "adopt", "reroll", "reroll_one",
                     "replace_part", "clear", "cancel"):
            assert hasattr(bpy.ops.diverse_parts, name)
            getattr(bpy.ops.diverse_parts, name).get_rna_type()
        diverse_parts.unregister()
    assert not hasattr(bpy.types.Scene, "diverse_parts")


def test_poll_false_with_nothing_selected(addon):
    _select()
    ops = bpy.ops.diverse_parts
    assert not ops.suggest.poll()
    assert not ops.adopt.poll()
    assert not ops.reroll.poll()
    assert not ops.reroll_one.poll()
    assert not ops.replace_part.poll()
    assert not ops.clear.poll()
    with pytest.raises(RuntimeError, match="Select the mesh objects"):
        ops.suggest()


def test_non_mesh_selection_is_reported(addon):
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    addon.collection.objects.link(cam)
    _select(cam)
    with pytest.raises(RuntimeError, match="'?Cam'? is not a mesh object"):
        bpy.ops.diverse_parts.suggest()
    assert not _suggestions()


def test_empty_mesh_is_reported(addon):
    obj = bpy.data.objects.new("Nothing", bpy.data.meshes.new("Nothing"))
    addon.collection.objects.link(obj)
    _select(obj)
    with pytest.raises(RuntimeError, match="'Nothing' has an empty mesh"):
        bpy.ops.diverse_parts.suggest()
    assert bpy.data.collections.get(dp_scene.ASSEMBLY) is None  # nothing was touched


def test_flat_mesh_is_reported(addon):
    mesh = bpy.data.meshes.new("Sheet")
    mesh.from_pydata([(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)], [], [(0, 1, 2, 3)])
    obj = bpy.data.objects.new("Sheet", mesh)
    addon.collection.objects.link(obj)
    _select(obj)
    with pytest.raises(RuntimeError, match="encloses no volume|no extent"):
        bpy.ops.diverse_parts.suggest()
    assert not _suggestions()


def test_missing_category_is_reported(addon, monkeypatch, tmp_path):
    from diverse_parts.engine import session as session_mod

    # An installation whose shipped folder lacks guitar weights (a real, empty folder).
    monkeypatch.setattr(session_mod, "SHIPPED_WEIGHTS", tmp_path)
    monkeypatch.delenv(jobs.WEIGHTS_ENV, raising=False)
    jobs.clear_sessions()
    addon.diverse_parts.category = "guitar"
    _select(_box("Body"))
    with pytest.raises(RuntimeError, match="no weights for category 'guitar'"):
        bpy.ops.diverse_parts.suggest()


@needs_shipped
def test_a_part_type_the_model_never_offers_is_reported(addon):
    """Asked for backs, the shipped chair cGAN (collapsed onto legs for a bare seat) offers
    none: the step says so and hands back no legs in their place, and nothing is created."""
    settings = addon.diverse_parts
    settings.category, settings.model, settings.count = "chair", "cgan", 4
    settings.part_type = "back"
    _select(_box("Seat", size=(0.9, 0.84, 0.14)))
    with pytest.raises(RuntimeError, match="offered no back part"):
        bpy.ops.diverse_parts.suggest()
    assert not _suggestions() and dp_scene.read_round(addon) is None
    assert bpy.data.collections.get(dp_scene.ASSEMBLY) is None


@needs_shipped
def test_a_suggestion_shown_though_it_failed_a_check_says_why(addon, capfd):
    """Asked for 8 arms for a bare seat (seed 0), the shipped chair cIMLE finds 4 that pass
    every check; the round fills the other slots with the least bad of the rest, and each of
    those says why (its properties, the list row, the step's warning), the others nothing."""
    from diverse_parts.blender.operators import caveat_note

    settings = addon.diverse_parts
    settings.category, settings.model, settings.count = "chair", "cimle", 8
    settings.part_type, settings.seed = "arms", 0
    _select(_box("Seat", size=(0.9, 0.84, 0.14)))
    capfd.readouterr()
    assert bpy.ops.diverse_parts.suggest() == {"FINISHED"}
    out = capfd.readouterr()
    shown = _suggestions()
    cav = [dp_scene.suggestion_info(o)["caveats"] for o in shown]
    assert len(shown) == 8 and all(isinstance(c, list) for c in cav)
    flagged = [o.name for o, c in zip(shown, cav) if c]
    assert 0 < len(flagged) < 8
    assert all(any(w in r for w in ("off the assembly", "inside the assembly", "unlike any",
                                    "wrong side", "much like"))
               for c in cav for r in c)
    from diverse_parts import api

    assert [api.caveats(o) for o in shown] == cav
    note = caveat_note(shown)
    assert note.startswith(f"{len(flagged)} of 8 suggestions may look wrong")
    assert all(name in note for name in flagged)
    assert note in out.out + out.err  # the step's warning
    settings.part_type, settings.count = "ANY", 3  # a round whose parts all pass: no marks
    assert bpy.ops.diverse_parts.reroll() == {"FINISHED"}
    assert caveat_note(_suggestions()) is None


def test_replacing_the_only_part_is_reported(addon):
    seat = _box("Seat")
    _select(seat)
    with pytest.raises(RuntimeError, match="replacing 'Seat' needs other parts"):
        bpy.ops.diverse_parts.replace_part()


def test_world_space_evaluated_geometry(addon):
    obj = _box("Seat", size=(1.0, 1.0, 1.0), location=(5.0, 0.0, 0.0), scale=2.0)
    obj.modifiers.new("sub", "SUBSURF").levels = 1
    part = dp_scene.part_from_object(obj, bpy.context.evaluated_depsgraph_get())
    assert len(part.faces) == 6 * 4 * 2                     # modifier applied, triangulated
    assert np.allclose(part.verts.mean(0), (5.0, 0.0, 0.0), atol=1e-5)  # world transform
    assert part.verts[:, 0].max() > 5.5


# ---- showing, picking, adopting, undoing (engine-free suggestions) ----------------------

def _shown_round(scene, seat, n=3):
    """Suggestions shown by the operators' own code path, made from known boxes."""
    from diverse_parts.blender import operators
    from diverse_parts.engine.assembly import Frame
    from diverse_parts.engine.pipeline import Suggestion

    uids = dp_scene.set_assembly(scene, [seat])
    sugs = []
    for i, label in enumerate(("back", "legs", "arms")[:n]):
        v = np.array([[x, y, z] for x in (-.5, .5) for y in (-.5, .5) for z in (-.5, .5)])
        v = v * (0.2, 0.8, 0.6) + (0.1 * i, 0.4, 0.4)
        f = np.array([(0, 1, 3), (0, 3, 2), (4, 6, 7), (4, 7, 5), (0, 4, 5), (0, 5, 1),
                      (2, 3, 7), (2, 7, 6), (0, 2, 6), (0, 6, 4), (1, 5, 7), (1, 7, 3)])
        sugs.append(Suggestion(v, f, label, 0.9, np.full(128, 0.1 * i, np.float32), 0.5,
                               np.zeros(3)))
    state = operators._round_state("suggest", scene.diverse_parts, 0, n, uids)
    operators._show_round(bpy.context, sugs, state, Frame((0.0, 0.0, 0.0), 1.0), [seat],
                          lambda: dp_scene.get_collection(scene, dp_scene.ASSEMBLY))
    return sugs


def test_show_pick_adopt_undo_clear(addon):
    scene = addon
    seat = _box("Seat")
    sugs = _shown_round(scene, seat)
    shown = _suggestions()
    assert [dp_scene.suggestion_info(o)["label"] for o in shown] == ["back", "legs", "arms"]
    coll = bpy.data.collections[dp_scene.SUGGESTIONS]
    assert coll.name in scene.collection.children
    inst = [o for o in coll.objects if dp_scene.is_instance(o)]
    assert len(inst) == 3 and all(o.instance_type == "COLLECTION" and o.instance_collection
                                  == bpy.data.collections[dp_scene.ASSEMBLY] for o in inst)
    offsets = [np.array(dp_scene.suggestion_info(o)["offset"]) for o in shown]
    assert all(off[0] > 1.0 for off in offsets) and offsets[0][0] < offsets[1][0]
    for o, i in zip(inst, range(3)):  # each instance sits in its suggestion's slot
        assert np.allclose(o.location, offsets[i])
    # a click in the list selects and activates that suggestion
    scene.diverse_parts.suggestion_index = dp_scene.list_index(shown[2])
    assert bpy.context.view_layer.objects.active == shown[2] and shown[2].select_get()
    assert not seat.select_get()
    # adopt the "legs": at its true place, named and coloured by label, the rest removed
    bpy.context.view_layer.objects.active = shown[1]
    bpy.ops.ed.undo_push(message="shown")
    assert bpy.ops.diverse_parts.adopt("EXEC_DEFAULT", True) == {"FINISHED"}
    parts = dp_scene.assembly_objects(scene)
    assert sorted(o.name for o in parts) == ["Seat", "legs"]
    legs = bpy.data.objects["legs"]
    assert np.allclose(_bbox(legs)[0], sugs[1].verts.min(0), atol=1e-5)
    assert legs.active_material.name == "DP legs"
    assert dp_scene.PROP_SUGGESTION not in legs.keys() and legs[dp_scene.PROP_LABEL] == "legs"
    assert isinstance(legs.get(dp_scene.PROP_UID), str)
    assert not _suggestions() and not len(bpy.data.collections[dp_scene.SUGGESTIONS].objects)
    assert dp_scene.read_round(scene) is None
    assert legs.select_get() and bpy.data.objects["Seat"].select_get()  # ready to suggest
    # Ctrl-Z brings the suggestions back
    bpy.ops.ed.undo()
    assert len(_suggestions()) == 3
    assert [o.name for o in dp_scene.assembly_objects(bpy.context.scene)] == ["Seat"]
    assert dp_scene.read_round(bpy.context.scene)["kind"] == "suggest"
    # clear removes suggestions and instances, nothing else
    assert bpy.ops.diverse_parts.clear() == {"FINISHED"}
    assert not _suggestions() and "Seat" in bpy.data.objects
    assert not len(bpy.data.collections[dp_scene.SUGGESTIONS].objects)


def test_adopting_a_starting_part_begins_a_new_assembly(addon):
    old = _box("Old seat")
    _shown_round(addon, old, n=2)
    state = dp_scene.read_round(addon)
    state["kind"] = "initial"
    dp_scene.write_round(addon, state)
    bpy.context.view_layer.objects.active = _suggestions()[0]
    assert bpy.ops.diverse_parts.adopt() == {"FINISHED"}
    assert [o.name for o in dp_scene.assembly_objects(addon)] == ["back"]
    assert "Old seat" in addon.collection.objects  # still in the scene, not the assembly


def test_renamed_and_moved_parts_stay_in_the_assembly(addon):
    seat = _box("Seat")
    _shown_round(addon, seat, n=1)
    uid = seat[dp_scene.PROP_UID]
    seat.name = "My seat"
    seat.location.x += 3
    assert [o.name for o in dp_scene.objects_by_uid(addon, [uid])] == ["My seat"]
    dup = seat.copy()                 # a duplicate copies the id: it gets its own on joining
    dup.data = seat.data.copy()
    addon.collection.objects.link(dup)
    uids = dp_scene.set_assembly(addon, [seat, dup])
    assert len(set(uids)) == 2 and uids[0] == uid


def test_frame_is_kept_while_the_assembly_grows(addon):
    from diverse_parts.blender.operators import _frame_for
    from diverse_parts.engine.assembly import Frame

    seat = _box("Seat")
    _shown_round(addon, seat, n=1)
    dp_scene.write_frame(addon, Frame((1.0, 2.0, 3.0), 0.5))
    back = _box("Back")
    assert _frame_for(addon, [seat, back]) == Frame((1.0, 2.0, 3.0), 0.5)  # shares the seat
    assert _frame_for(addon, [back]) is None                               # a new assembly


def test_weights_folder_resolution(monkeypatch, tmp_path):
    monkeypatch.setenv(jobs.WEIGHTS_ENV, str(tmp_path))
    assert jobs.resolve_weights_dir("/elsewhere", "diverse_parts") == str(tmp_path)
    monkeypatch.delenv(jobs.WEIGHTS_ENV)
    assert jobs.resolve_weights_dir(" /elsewhere ", "diverse_parts") == "/elsewhere"
    assert jobs.resolve_weights_dir("", "diverse_parts") == ""  # not an extension: shipped only


def test_snap_preference_reaches_the_session(addon):
    from diverse_parts.blender.preferences import session_options

    opts = session_options()
    assert opts["snap"] is True  # the default when no preferences exist (bpy module use)
    on = jobs.get_session("chair", **opts)
    off = jobs.get_session("chair", **{**opts, "snap": False})
    assert on is not off and on.filters.snap_voxels > 0 and off.filters.snap_voxels == 0
    assert jobs.get_session("chair", **opts) is on  # cached per option set
    assert opts["vary_placement"] is True
    plane = jobs.get_session("airplane", **opts)  # its bundle ships a placement sampler
    fixed = jobs.get_session("airplane", **{**opts, "vary_placement": False})
    assert fixed is not plane and fixed.models.placement_sampler is None
    assert plane.models.placement_sampler is not None  # sessions do not share their models


# ---- the job runner: cancel during a real engine call -------------------------------------

def test_cancel_stops_a_real_engine_call_and_changes_nothing(addon, weights_dir):
    from diverse_parts.engine.assembly import Assembly

    seat = _box("Seat")
    part = dp_scene.part_from_object(seat, bpy.context.evaluated_depsgraph_get())
    session = jobs.get_session("chair", "cpu", weights_dir)
    stages = []

    def work(job):
        def progress(fraction, stage):
            stages.append(stage)
            job.cancel()              # the artist presses Esc at the first progress report
            job.progress(fraction, stage)
        return session.suggest(Assembly([part]), 4, "cimle", 0, progress=progress)

    before = set(bpy.data.objects.keys())
    job = jobs.start("Suggest Parts", work)
    assert jobs.busy()
    assert job.done_event.wait(60)
    job.thread.join(5)
    assert stages == ["sample"]
    assert isinstance(job.error, jobs.Cancelled) and job.cancelled and job.result is None
    assert not jobs.busy()
    assert set(bpy.data.objects.keys()) == before
    assert bpy.data.collections.get(dp_scene.SUGGESTIONS) is None


def test_only_one_job_at_a_time(addon):
    release = threading.Event()
    job = jobs.start("wait", lambda job: release.wait(10))
    try:
        assert not bpy.ops.diverse_parts.new_initial.poll()
        with pytest.raises(RuntimeError, match="still running"):
            jobs.start("second", lambda job: None)
    finally:
        release.set()
        job.thread.join(5)
    assert bpy.ops.diverse_parts.new_initial.poll()


# ---- big meshes ----------------------------------------------------------------------------

def _unit_grid(part, lo=None, hi=None):
    tris = part.verts[part.faces]
    if lo is None:
        lo, hi = tris.reshape(-1, 3).min(0), tris.reshape(-1, 3).max(0)
    tris = (tris - (lo + hi) / 2) / float((hi - lo).max())
    return voxelize_triangles(tris, 64, *SHAPE_BOX), lo, hi


def test_two_million_triangles_are_simplified_without_changing_voxels(addon):
    obj = _torus_mesh("Dense", 1000, 1000)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    t0 = time.perf_counter()
    raw = dp_scene.part_from_object(obj, depsgraph, max_triangles=None)
    t1 = time.perf_counter()
    grid, lo, hi = _unit_grid(raw)
    t2 = time.perf_counter()
    part = dp_scene.part_from_object(obj, depsgraph)      # what the engine gets
    t3 = time.perf_counter()
    small, _, _ = _unit_grid(part, lo, hi)
    assert len(raw.faces) == 2_000_000 and len(part.faces) < 1_000_000
    assert grid.sum() > 1000 and not grid[32, 32, 32]      # the torus hole stays empty
    iou = (grid & small).sum() / (grid | small).sum()
    assert iou > 0.97                                        # simplifying changes no voxels
    _select(obj)
    t4 = time.perf_counter()
    try:                            # the whole operator: trained weights suggest, untrained
        bpy.ops.diverse_parts.suggest()   # fail only after conditioning on the mesh
    except RuntimeError as exc:
        assert "no usable part" in str(exc)
    t5 = time.perf_counter()
    print(f"\n2M triangles: Blender -> arrays {t1 - t0:.2f} s, voxelize {t2 - t1:.2f} s, "
          f"extract + simplify to {len(part.faces)} triangles {t3 - t2:.2f} s "
          f"(IoU {iou:.3f}); suggest operator {t5 - t4:.2f} s")


# ---- a scripted session with the shipped chair weights -------------------------------------

def _bbox(obj):
    m = np.array(obj.matrix_world)
    co = np.empty(len(obj.data.vertices) * 3, dtype=np.float32)
    obj.data.vertices.foreach_get("co", co)
    w = co.reshape(-1, 3) @ m[:3, :3].T + m[:3, 3]
    return w.min(0), w.max(0)


@needs_shipped
def test_scripted_session(addon, tmp_path):
    scene = addon
    settings = scene.diverse_parts
    settings.count = 4
    seat = _box("Seat")
    _select(seat)
    assert bpy.ops.diverse_parts.suggest() == {"FINISHED"}
    sugg = _suggestions()
    assert len(sugg) == 4
    labels = [dp_scene.suggestion_info(o)["label"] for o in sugg]
    assert all(lb in ("seat", "back", "legs", "arms") for lb in labels)
    instances = [o for o in bpy.data.collections[dp_scene.SUGGESTIONS].objects
                 if dp_scene.is_instance(o)]
    assert len(instances) == 4
    assert all(o.instance_type == "COLLECTION" and o.instance_collection.name
               == dp_scene.ASSEMBLY for o in instances)
    assert [o.name for o in bpy.data.collections[dp_scene.ASSEMBLY].objects] == ["Seat"]

    # reroll_one: only the active suggestion changes
    target = sugg[1]
    bpy.context.view_layer.objects.active = target
    latents = {o.name: list(o[dp_scene.PROP_LATENT]) for o in sugg}
    assert bpy.ops.diverse_parts.reroll_one() == {"FINISHED"}
    after = _suggestions()
    assert len(after) == 4
    changed = [o for o in after if list(o[dp_scene.PROP_LATENT]) != latents.get(o.name)]
    assert len(changed) == 1 and dp_scene.suggestion_info(changed[0])["index"] == 1

    # adopt: back at its true place, in the assembly, the rest gone
    chosen = after[0]
    offset = np.array(dp_scene.suggestion_info(chosen)["offset"])
    shown_lo, _ = _bbox(chosen)
    bpy.context.view_layer.objects.active = chosen
    bpy.ops.ed.undo_push(message="before adopt")
    # Scripts push undo steps only when asked (the third bpy.ops argument); the UI always does.
    assert bpy.ops.diverse_parts.adopt("EXEC_DEFAULT", True) == {"FINISHED"}
    parts = dp_scene.assembly_objects(scene)
    assert len(parts) == 2 and not _suggestions()
    adopted = [o for o in parts if o.name != "Seat"][0]
    assert np.allclose(_bbox(adopted)[0], shown_lo - offset, atol=1e-4)
    assert adopted.active_material.name.startswith("DP ")
    legs_like = adopted.name

    # undo restores the suggestions
    bpy.ops.ed.undo()
    assert len(_suggestions()) == 4
    assert len(dp_scene.assembly_objects(bpy.context.scene)) == 1
    bpy.ops.ed.redo()
    scene = bpy.context.scene
    assert len(dp_scene.assembly_objects(scene)) == 2 and not _suggestions()

    # replace the seat: the other part is untouched
    other = bpy.data.objects[legs_like]
    other_m = np.array(other.matrix_world)
    other_co = np.array([v.co for v in other.data.vertices])
    seat = bpy.data.objects["Seat"]
    _select(other, seat)
    assert bpy.ops.diverse_parts.replace_part() == {"FINISHED"}
    assert 1 <= len(_suggestions()) <= 4
    other = bpy.data.objects[legs_like]
    assert np.allclose(np.array(other.matrix_world), other_m)
    assert np.allclose(np.array([v.co for v in other.data.vertices]), other_co)
    seed = bpy.context.scene.diverse_parts.seed
    assert bpy.ops.diverse_parts.reroll() == {"FINISHED"}        # all again, a new seed
    assert bpy.context.scene.diverse_parts.seed == seed + 1 and _suggestions()
    assert bpy.ops.diverse_parts.clear() == {"FINISHED"}

    # save, reload, suggest again (state from custom properties; condition rebuilt)
    path = str(tmp_path / "session.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.open_mainfile(filepath=path)
    scene = bpy.context.scene
    assert dp_scene.read_frame(scene) is not None
    _select(*dp_scene.assembly_objects(scene))
    assert bpy.ops.diverse_parts.suggest() == {"FINISHED"}
    assert _suggestions()
    from diverse_parts.blender import operators
    operators._conditions.clear()  # as after a restart: reroll_one rebuilds the condition
    bpy.context.view_layer.objects.active = _suggestions()[0]
    assert bpy.ops.diverse_parts.reroll_one() == {"FINISHED"}


@needs_shipped
def test_artist_scale_is_kept(addon):
    settings = addon.diverse_parts
    settings.count = 2
    small = _box("Seat")
    _select(small)
    assert bpy.ops.diverse_parts.suggest() == {"FINISHED"}
    size1 = np.mean([np.ptp(np.array(_bbox(o)), 0).max() for o in _suggestions()])
    bpy.ops.diverse_parts.clear()
    small.scale = (100.0, 100.0, 100.0)
    small.location = (300.0, 0.0, 0.0)
    dp_scene.set_assembly(addon, [])       # a new assembly: a new frame is estimated
    _select(small)
    assert bpy.ops.diverse_parts.suggest() == {"FINISHED"}
    size100 = np.mean([np.ptp(np.array(_bbox(o)), 0).max() for o in _suggestions()])
    assert 50 < size100 / size1 < 200


# ---- docs/blender_session.png: `PYTHONPATH=. python tests/test_blender_addon.py [out.png]` ----

def render_session(out: str, n: int = 4) -> None:
    """A 3-step session (seat; suggest + adopt twice; suggest n) rendered with Workbench."""
    from mathutils import Vector

    bpy.ops.wm.read_factory_settings(use_empty=True)
    diverse_parts.register()
    scene = bpy.context.scene
    settings = scene.diverse_parts
    settings.count = n
    seat = _box("Seat", size=(0.5, 0.5, 0.08), location=(0, 0, 0.45))
    _select(seat)
    for step in range(2):
        settings.seed = step
        assert bpy.ops.diverse_parts.suggest() == {"FINISHED"}
        bpy.context.view_layer.objects.active = _suggestions()[0]
        assert bpy.ops.diverse_parts.adopt() == {"FINISHED"}
    settings.seed = 7
    assert bpy.ops.diverse_parts.suggest() == {"FINISHED"}
    print("assembly", [o.name for o in dp_scene.assembly_objects(scene)],
          "suggestions", [o.name for o in _suggestions()])
    # Frame everything: the assembly, the suggestions and the instanced copies.
    asm = [o.matrix_world @ Vector(c) for o in dp_scene.assembly_objects(scene)
           for c in o.bound_box]
    pts = list(asm) + [o.matrix_world @ Vector(c) for o in _suggestions() for c in o.bound_box]
    for o in bpy.data.collections[dp_scene.SUGGESTIONS].objects:
        if dp_scene.is_instance(o):
            pts += [p + o.location for p in asm]
    p = np.array([tuple(v) for v in pts])
    lo, hi = p.min(0), p.max(0)
    size = float((hi - lo).max())
    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    scene.collection.objects.link(cam)
    cam.data.type = "ORTHO"
    view = Vector((0.25, -1.0, 0.45)).normalized()
    cam.location = Vector(((lo + hi) / 2).tolist()) + view * 20 * size
    cam.rotation_euler = (-view).to_track_quat("-Z", "Y").to_euler()
    cam.data.ortho_scale = float(hi[0] - lo[0]) * 1.15
    cam.data.clip_end = 100 * size
    scene.camera = cam
    r = scene.render
    r.engine = "BLENDER_WORKBENCH"
    r.resolution_x, r.resolution_y = 1600, 700
    shading = scene.display.shading
    shading.light, shading.color_type = "STUDIO", "MATERIAL"
    shading.show_shadows, shading.show_object_outline = True, True
    r.filepath = out
    bpy.ops.render.render(write_still=True)


if __name__ == "__main__":
    import sys

    render_session(sys.argv[1] if len(sys.argv) > 1 else str(ROOT / "docs" / "blender_session.png"))
