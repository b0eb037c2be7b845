"""The headless Python API: batch synthesis, suggestions and part rerolls on bpy data.

Works in ``blender -b -P script.py`` (installed: ``from bl_ext.<repo>.diverse_parts import
api``) and in the ``bpy`` module (``from diverse_parts import api``)::

    from diverse_parts import api
    chairs = api.generate_shapes("chair", count=4, seed=0)    # one collection per shape
    api.reroll_part(chairs[0], "back", seed=1)                 # a new back, the rest kept
    sugs = api.suggest(list(chairs[1].objects)[:2], n=4)        # 4 parts completing 2 parts
    api.adopt(sugs[0])                                          # into the "DP Assembly"

Engine errors (unknown category/model, unusable assemblies, missing weights) are raised as
``CategoryError`` / ``AssemblyError`` / ``WeightsError``; API misuse as ``DiversePartsError``.
Weights: the shipped ones, or the folder in ``$DIVERSE_PARTS_WEIGHTS`` (looked in first).
"""
from __future__ import annotations

import json
import re
from typing import Iterable, Sequence, Union

import bpy
import numpy as np

from .blender import jobs
from .blender import scene as dp_scene
from .blender.preferences import session_options
from .engine.assembly import Assembly, AssemblyError, Frame
from .engine.pipeline import MAX_N, Suggestion
from .engine.session import CATEGORIES, CategoryError, Session, SynthesizedShape
from .engine.spread import MAX_POOL, spread_pick_shapes
from .engine.weights import WeightsError

__all__ = ["generate_shapes", "suggest", "reroll_part", "adopt", "typical_parts",
           "DiversePartsError", "CategoryError", "AssemblyError", "WeightsError"]

# Parts of a typical shape (docs/CONVENTIONS.md): chairs and airplanes mostly have their
# optional fourth part (arms / engines), guitars always have three.
TYPICAL_PARTS = {"chair": 4, "airplane": 4, "guitar": 3}
PROP_CATEGORY = "dp_category"   # on a shape collection
PROP_FRAME = "dp_frame"         # on a shape collection: its world <-> model frame (JSON)
PROP_SEED = "dp_seed"
PROP_MODEL = "dp_model"

Target = Union[bpy.types.Collection, Sequence[bpy.types.Object]]


class DiversePartsError(RuntimeError):
    """A request the API cannot carry out; the message says why."""


# ---- sessions ------------------------------------------------------------------------------

def session(category: str, snap: bool | None = None,
            vary_placement: bool | None = None) -> Session:
    """The cached engine session of a category (weights loaded once per process). ``snap`` and
    ``vary_placement`` override the add-on's preferences (None: the preference, or the default
    where the add-on has none, as in the ``bpy`` module)."""
    if category not in CATEGORIES:
        raise CategoryError(f"unknown category {category!r}; categories: {', '.join(CATEGORIES)}")
    opts = session_options()
    if snap is not None:
        opts["snap"] = bool(snap)
    if vary_placement is not None:
        opts["vary_placement"] = bool(vary_placement)
    return jobs.get_session(category, **opts)


def check_model(sess: Session, model: str) -> None:
    if model not in sess.psn_kinds:
        raise AssemblyError(f"unknown suggestion model {model!r}; available for "
                            f"{sess.category}: {', '.join(sess.psn_kinds)}")


def typical_parts(sess: Session) -> int:
    """Typical part count: the bundle's part-count histogram when it has one, else the table."""
    hist = (sess.manifest.get("dataset") or {}).get("part_count_histogram")
    if isinstance(hist, dict) and hist:
        return int(max(hist, key=lambda k: hist[k]))
    return TYPICAL_PARTS.get(sess.category, len(sess.labels))


def shape_seed(seed: int, k: int) -> int:
    """Shape k's seed depends only on (seed, k): any split of the work gives the same shapes."""
    return int(np.random.SeedSequence([int(seed), int(k)]).generate_state(1)[0])


def synthesize_shape(sess: Session, k: int, model: str = "cimle", iterations: int | None = None,
                     seed: int = 0, resolution: int = 64, retries: int = 2,
                     choose_from: int = 1) -> SynthesizedShape:
    """Shape k of a seeded batch: one initial part, then ``iterations`` automated rounds, each
    keeping one of ``choose_from`` suggestions at random; grown again up to ``retries`` times
    while a part is left off the rest."""
    check_model(sess, model)
    its = typical_parts(sess) - 1 if iterations is None else int(iterations)
    return sess.synthesize(iterations=its, branching=1, seed=shape_seed(seed, k), model=model,
                           resolution=resolution, retries=retries, choose_from=choose_from)[0]


# ---- shape collections ---------------------------------------------------------------------

def part_object_name(shape_name: str, label: str, taken: set[str]) -> str:
    """``chair_0003_back``; a label repeated within a shape gets ``_2``, ``_3``..."""
    base, i = f"{shape_name}_{label}", 2
    name = base
    while name in taken:
        name, i = f"{base}_{i}", i + 1
    taken.add(name)
    return name


def shape_collection(name: str, parts: Iterable[tuple[np.ndarray, np.ndarray, str]],
                     parent: bpy.types.Collection, category: str,
                     offset: tuple[float, float, float] = (0.0, 0.0, 0.0),
                     faults: Sequence[str] = (), **props) -> bpy.types.Collection:
    """A collection holding one mesh object per part (named by label, coloured by label).

    Mesh data stays in the shape's own coordinates; ``offset`` only sets the objects'
    locations (laying shapes out side by side), and is recorded as the collection's frame.
    ``faults`` (``SynthesizedShape.faults``), if any, go into its "dp_faults" property.
    """
    coll = bpy.data.collections.new(name)
    parent.children.link(coll)
    coll[PROP_CATEGORY] = category
    coll[PROP_FRAME] = json.dumps(Frame(tuple(float(v) for v in offset), 1.0).to_dict())
    if faults:
        props = {**props, "faults": "; ".join(faults)}
    for key, value in props.items():
        coll[f"dp_{key}"] = value
    taken: set[str] = set()
    for verts, faces, label in parts:
        obj_name = part_object_name(name, label, taken)
        obj = bpy.data.objects.new(obj_name, dp_scene.new_mesh(obj_name, verts, faces))
        obj.data.materials.append(dp_scene.label_material(label))
        obj[dp_scene.PROP_LABEL] = label
        obj.location = offset
        coll.objects.link(obj)
    return coll


def _parent_collection(collection: bpy.types.Collection | str | None) -> bpy.types.Collection:
    scene = bpy.context.scene
    if collection is None:
        return scene.collection
    if isinstance(collection, bpy.types.Collection):
        return collection
    if isinstance(collection, str):
        return dp_scene.get_collection(scene, collection)
    raise DiversePartsError(f"collection must be a bpy Collection, a name or None, "
                            f"got {type(collection).__name__}")


def generate_shapes(category: str, model: str = "cimle", count: int = 1,
                    iterations: int | None = None, seed: int = 0,
                    collection: bpy.types.Collection | str | None = None,
                    resolution: int = 64, retries: int = 2, choose_from: int = 1,
                    pool: int = 1, snap: bool | None = None,
                    vary_placement: bool | None = None) -> list[bpy.types.Collection]:
    """Automated iterative synthesis (``Session.synthesize``): ``count`` shapes, each a new
    collection ``<category>_<k>`` (k = 0..count-1) inside ``collection`` (default: the
    scene's), with one mesh object per part named ``<collection>_<label>`` and coloured by label.

    ``iterations``: rounds after the initial part (default: the category's typical part count
    minus one). With ``pool`` 1, shape k depends only on (seed, k). Shapes are laid out along
    +X, 1.5 apart.
    ``retries``: a shape left with a part off the rest (legs hanging under the seat) or like no
    real part is grown again from a seed derived from its own, up to this many times (0:
    never). A shape still so after them says what in its collection's "dp_faults" property
    ("legs off the rest").
    ``choose_from``: each round shows this many suggestions and keeps one at random, as an
    artist picking among the sidebar's would (1, the default: the round's first pick, an
    ordinary sample of the model; more: one of a farthest-point spread).
    ``pool``: grow ``count * pool`` shapes (shape j from (seed, j)) and keep the ``count`` that
    differ most from each other (``pool_shapes``): a batch without near-duplicates. 1, the
    default, keeps every shape grown.
    ``snap``, ``vary_placement``: the add-on's Snap Into Contact and Vary Placement for these
    shapes (None: its preferences, on where it has none; see ``session``).
    """
    if not isinstance(count, int) or count < 1:
        raise DiversePartsError(f"count must be a positive integer, got {count!r}")
    if not isinstance(retries, int) or retries < 0:
        raise DiversePartsError(f"retries must be a non-negative integer, got {retries!r}")
    if not isinstance(choose_from, int) or not 1 <= choose_from <= MAX_N:
        raise DiversePartsError(f"choose_from must be an integer from 1 to {MAX_N}, "
                                f"got {choose_from!r}")
    check_pool(pool)
    sess = session(category, snap, vary_placement)
    check_model(sess, model)
    parent = _parent_collection(collection)  # before growing: a bad name loses no work
    grown = [synthesize_shape(sess, j, model, iterations, seed, resolution, retries,
                              choose_from) for j in range(count * pool)]
    out = []
    for k, j in enumerate(pool_shapes(grown, count)):
        shape = grown[j]
        out.append(shape_collection(  # faults the regrowths left are named on it
            f"{category}_{k:04d}", [(p.verts, p.faces, p.label) for p in shape.parts],
            parent, category, layout_offset(k), faults=shape.faults(), seed=seed, model=model,
            **({"grown_as": j, "pool": pool} if pool > 1 else {})))
    return out


def check_pool(pool: int) -> None:
    if not isinstance(pool, int) or isinstance(pool, bool) or not 1 <= pool <= MAX_POOL:
        raise DiversePartsError(f"pool must be an integer from 1 to {MAX_POOL}, got {pool!r}")


def pool_shapes(grown: Sequence[SynthesizedShape], count: int) -> list[int]:
    """Which ``count`` of the grown shapes a batch keeps, in the order grown: all of them when
    no more were grown, else the farthest-first spread by the Chamfer distance between their
    normalised surfaces (``engine.spread``), so no two kept shapes are near-duplicates. The
    spread is of the whole shapes (``SynthesizedShape.faulty`` false); faulty ones are kept
    only where fewer than ``count`` grew whole."""
    return spread_pick_shapes([[(p.verts, p.faces) for p in s.parts] for s in grown], count,
                              whole=[not s.faulty() for s in grown])


def place_collection(coll: bpy.types.Collection, offset: tuple[float, float, float]) -> None:
    """Move a shape's objects to ``offset`` (mesh data untouched) and record the frame."""
    for obj in coll.objects:
        obj.location = offset
    coll[PROP_FRAME] = json.dumps(Frame(tuple(float(v) for v in offset), 1.0).to_dict())


def layout_offset(k: int, per_row: int = 10, step: float = 1.5) -> tuple[float, float, float]:
    """Where shape k is shown (by k alone, so shard files and a whole run agree)."""
    row, col = divmod(int(k), per_row)
    return (col * step, -row * step, 0.0)


# ---- parts of an existing assembly ---------------------------------------------------------

_SUFFIX = re.compile(r"\.\d{3,}$")


def part_label(obj: bpy.types.Object) -> str:
    """A part's label: its ``dp_label`` property, else its name without a ``.001`` suffix."""
    label = obj.get(dp_scene.PROP_LABEL)
    return label if isinstance(label, str) and label else _SUFFIX.sub("", obj.name)


def assembly_objects(target: Target) -> list[bpy.types.Object]:
    """The mesh objects of a collection (directly in it) or of an object list."""
    if isinstance(target, bpy.types.Collection):
        objs = [o for o in target.objects if o.type == "MESH"]
        where = f"collection {target.name!r}"
    elif isinstance(target, bpy.types.Object):
        raise DiversePartsError("pass the assembly (a collection or a list of its objects), "
                                "not a single object")
    else:
        objs = [o for o in target if o.type == "MESH"]
        where = "the objects given"
    if not objs:
        raise AssemblyError(f"{where} holds no mesh objects: nothing to reroll")
    return objs


def find_part(objs: Sequence[bpy.types.Object], key: str) -> bpy.types.Object:
    """The part named ``key`` (object name), else the one part labelled ``key``."""
    for o in objs:
        if o.name == key:
            return o
    hits = [o for o in objs if part_label(o) == key]
    if len(hits) == 1:
        return hits[0]
    if hits:
        raise AssemblyError(f"{len(hits)} parts are labelled {key!r} "
                            f"({', '.join(o.name for o in hits)}); name the object instead")
    have = ", ".join(f"{o.name} ({part_label(o)})" for o in objs)
    raise AssemblyError(f"no part named or labelled {key!r}; the assembly has {have}")


def infer_category(objs: Sequence[bpy.types.Object], coll: bpy.types.Collection | None
                   ) -> str:
    if coll is not None and isinstance(coll.get(PROP_CATEGORY), str):
        return coll[PROP_CATEGORY]
    from .blender.properties import LABELS

    labels = {part_label(o) for o in objs}
    fits = [c for c in CATEGORIES if labels <= set(LABELS[c])]
    if len(fits) == 1:
        return fits[0]
    raise DiversePartsError(f"cannot tell the category from the labels {sorted(labels)}; "
                            f"pass category= (one of {', '.join(CATEGORIES)})")


def part_variants(target: Target, part: str, n: int = 1, seed: int = 0, model: str = "cimle",
                  category: str | None = None, resolution: int = 64
                  ) -> tuple[bpy.types.Object, list[Suggestion]]:
    """n replacements for one part (``Session.replace``), conditioned on the other parts."""
    objs = assembly_objects(target)
    obj = find_part(objs, part)
    coll = target if isinstance(target, bpy.types.Collection) else None
    sess = session(category or infer_category(objs, coll))
    check_model(sess, model)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    parts = []
    for o in objs:
        pm = dp_scene.part_from_object(o, depsgraph)
        if pm.label is None and part_label(o) in sess.labels:
            pm.label = part_label(o)   # a label given by the object name
        parts.append(pm)
    raw = coll.get(PROP_FRAME) if coll is not None else None
    frame = Frame.from_dict(json.loads(raw)) if isinstance(raw, str) else None
    rnd = sess.replace(Assembly(parts, frame), objs.index(obj), n=n, model=model, seed=seed,
                       resolution=resolution)
    return obj, rnd.suggestions


def variant_mesh(obj: bpy.types.Object, sug: Suggestion) -> bpy.types.Mesh:
    """New mesh data for ``obj`` from a suggestion: world coordinates -> the object's local
    ones, the current mesh's materials (else the label's)."""
    inv = np.linalg.inv(np.array(obj.matrix_world, dtype=np.float64))
    local = np.asarray(sug.verts, np.float64) @ inv[:3, :3].T + inv[:3, 3]
    mesh = dp_scene.new_mesh(f"{obj.data.name} variant", local, sug.faces)
    for mat in obj.data.materials:
        mesh.materials.append(mat)
    if not obj.data.materials:
        mesh.materials.append(dp_scene.label_material(sug.label))
    return mesh


def assign_part_mesh(obj: bpy.types.Object, mesh: bpy.types.Mesh) -> None:
    """Swap ``obj``'s data; the object keeps its name, transform, properties and modifiers.
    The old mesh stays for any other object using it, else it is dropped when saved, and its
    name passes to the new mesh."""
    old = obj.data
    obj.data = mesh
    if old.users == 0:
        name = old.name
        old.name = f"{name} (replaced)"
        mesh.name = name


def reroll_part(target: Target, part: str, n: int = 1, seed: int = 0, model: str = "cimle",
                category: str | None = None, resolution: int = 64) -> list[bpy.types.Mesh]:
    """Reroll one part of an assembly (``Session.replace``), conditioned on the others.

    ``target``: the assembly, a collection (its mesh objects) or a list of objects; ``part``:
    an object name, or a label (``dp_label``, else the name without ``.001``) held by exactly
    one part. Returns up to ``n`` new meshes (diverse, none a copy of the current part); the
    first is assigned to the part object, the others are unused mesh data the caller may assign
    (``obj.data = meshes[i]``; unused ones are not saved). Nothing but that object's ``data``
    changes. The category comes from the collection's ``dp_category``, else the labels.
    """
    obj, sugs = part_variants(target, part, n, seed, model, category, resolution)
    meshes = [variant_mesh(obj, s) for s in sugs]
    assign_part_mesh(obj, meshes[0])
    return meshes


# ---- interactive-style suggestions (the add-on's operators) --------------------------------

def _ensure_registered() -> None:
    # Installed extensions are registered by Blender; the bpy module needs it done once.
    if not hasattr(bpy.types.Scene, "diverse_parts"):
        from . import register

        register()


def _run_operator(op, **override) -> None:
    try:
        with bpy.context.temp_override(**override):
            result = op()
    except RuntimeError as exc:   # the operator's ERROR report
        msg = str(exc).strip()
        raise AssemblyError(msg.split(":", 1)[1].strip() if msg.startswith("Error") else msg
                            ) from None
    if "FINISHED" not in result:
        raise DiversePartsError(f"{op.idname_py()} did not finish ({', '.join(result)})")


def suggest(objects: Sequence[bpy.types.Object], n: int = 4, model: str = "cimle",
            seed: int = 0, category: str = "chair") -> list[bpy.types.Object]:
    """n suggested parts completing ``objects`` (the partial assembly), through the add-on's
    Suggest operator: they appear in "DP Suggestions" beside instances of the assembly, exactly
    as in the panel (so the panel's rerolls work on them). Returns the suggestion objects."""
    from .blender.properties import CATEGORIES as ENUM_CATEGORIES

    objs = list(objects)
    if not objs:
        raise AssemblyError("suggest needs at least one mesh object (the partial assembly)")
    if category not in [c[0] for c in ENUM_CATEGORIES]:
        raise CategoryError(f"unknown category {category!r}; categories: {', '.join(CATEGORIES)}")
    if not 1 <= int(n) <= 16:
        raise DiversePartsError(f"n must be between 1 and 16 (the panel's range), got {n}")
    check_model(session(category), model)
    _ensure_registered()
    scene = bpy.context.scene
    settings = scene.diverse_parts
    settings.category, settings.model = category, model
    settings.count, settings.seed, settings.random_seed = int(n), int(seed), False
    settings.part_type = "ANY"
    _run_operator(bpy.ops.diverse_parts.suggest, selected_objects=objs,
                  active_object=objs[-1], object=objs[-1])
    return dp_scene.suggestion_objects(scene)


def caveats(suggestion_obj: bpy.types.Object) -> list[str]:
    """Why a shown suggestion may look wrong ("off the assembly", "unlike any real legs"...):
    a round shows such a part only when too few passed every check. Empty for the others."""
    if not dp_scene.is_suggestion(suggestion_obj):
        raise DiversePartsError(f"{suggestion_obj.name!r} is not a Diverse Parts suggestion")
    return list(dp_scene.suggestion_info(suggestion_obj).get("caveats") or [])


def adopt(suggestion_obj: bpy.types.Object) -> bpy.types.Object:
    """Move a suggestion into the assembly at its true place (the add-on's Adopt operator);
    the other suggestions are removed. Returns the adopted object (renamed to its label)."""
    if not dp_scene.is_suggestion(suggestion_obj):
        raise DiversePartsError(f"{suggestion_obj.name!r} is not a Diverse Parts suggestion")
    _ensure_registered()
    _run_operator(bpy.ops.diverse_parts.adopt, active_object=suggestion_obj,
                  object=suggestion_obj, selected_objects=[suggestion_obj])
    return suggestion_obj
