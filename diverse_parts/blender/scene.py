"""Moving data between Blender and the engine (main thread only).

* evaluated mesh objects -> ``PartMesh`` in world coordinates (modifiers, world matrix);
* engine ``Suggestion`` -> mesh objects laid out beside linked instances of the assembly;
* the "DP Assembly" / "DP Suggestions" collections, per-label materials, and the engine state
  (frame, round, latents) kept as custom properties so it survives save / reload and undo.
"""
from __future__ import annotations

import json
import uuid
from typing import Iterable

import bpy
import numpy as np

from ..engine.assembly import AssemblyError, Frame, PartMesh
from ..engine.pipeline import Suggestion
from ..render import label_color

ASSEMBLY = "DP Assembly"
SUGGESTIONS = "DP Suggestions"
CONTEXT = "DP Context"          # the parts a replacement is conditioned on (not in the scene)
PROP_UID = "dp_uid"             # stable id of an assembly part (survives renames and moves)
PROP_LABEL = "dp_label"
PROP_SUGGESTION = "dp_suggestion"   # JSON: round id, index, label, scale, translation, offset
PROP_LATENT = "dp_latent"
PROP_INSTANCE = "dp_instance"
SCENE_FRAME = "dp_frame"
SCENE_ROUND = "dp_round"



# ---- collections ---------------------------------------------------------------------------

def get_collection(scene: bpy.types.Scene, name: str, create: bool = True,
                   linked: bool = True) -> bpy.types.Collection | None:
    coll = bpy.data.collections.get(name)
    if coll is None and create:
        coll = bpy.data.collections.new(name)
    if coll is not None and linked and coll.name not in scene.collection.children:
        scene.collection.children.link(coll)
    return coll


def is_suggestion(obj: bpy.types.Object | None) -> bool:
    return obj is not None and PROP_SUGGESTION in obj.keys()


def is_instance(obj: bpy.types.Object | None) -> bool:
    return obj is not None and PROP_INSTANCE in obj.keys()


def suggestion_objects(scene: bpy.types.Scene) -> list[bpy.types.Object]:
    coll = bpy.data.collections.get(SUGGESTIONS)
    objs = [o for o in coll.objects if is_suggestion(o)] if coll else []
    return sorted(objs, key=lambda o: suggestion_info(o)["index"])


def list_object(index: int) -> bpy.types.Object | None:
    """The suggestion at a row of the panel's list (rows index the collection's objects)."""
    coll = bpy.data.collections.get(SUGGESTIONS)
    if coll is None or not 0 <= index < len(coll.objects):
        return None
    obj = coll.objects[index]
    return obj if is_suggestion(obj) else None


def list_index(obj: bpy.types.Object) -> int:
    coll = bpy.data.collections.get(SUGGESTIONS)
    return list(coll.objects).index(obj) if coll is not None and obj.name in coll.objects else 0


def suggestion_info(obj: bpy.types.Object) -> dict:
    return json.loads(obj[PROP_SUGGESTION])


def assembly_objects(scene: bpy.types.Scene) -> list[bpy.types.Object]:
    coll = bpy.data.collections.get(ASSEMBLY)
    return [o for o in coll.objects if o.type == "MESH"] if coll else []


def ensure_uid(obj: bpy.types.Object, taken: set[str]) -> str:
    """A part's stable id; a duplicated object copies its id, so duplicates get a fresh one."""
    uid = obj.get(PROP_UID)
    if not isinstance(uid, str) or uid in taken:
        uid = uuid.uuid4().hex
        obj[PROP_UID] = uid
    taken.add(uid)
    return uid


def set_assembly(scene: bpy.types.Scene, objs: list[bpy.types.Object]) -> list[str]:
    """Make "DP Assembly" hold exactly ``objs`` (linked, not moved); returns their uids."""
    coll = get_collection(scene, ASSEMBLY)
    keep = set(o.name for o in objs)
    for o in list(coll.objects):
        if o.name not in keep:
            if len(o.users_collection) == 1:   # never orphan an object: move it up
                scene.collection.objects.link(o)
            coll.objects.unlink(o)
    taken: set[str] = set()
    uids = []
    for o in objs:
        if o.name not in coll.objects:
            coll.objects.link(o)
        uids.append(ensure_uid(o, taken))
    return uids


def objects_by_uid(scene: bpy.types.Scene, uids: Iterable[str]) -> list[bpy.types.Object]:
    table = {o.get(PROP_UID): o for o in scene.objects if o.type == "MESH"}
    return [table[u] for u in uids if u in table]


# ---- Blender -> engine ---------------------------------------------------------------------

MAX_TRIANGLES = 200_000   # above this a part is simplified before it reaches the engine
CLUSTER_CELLS = 256       # vertex-clustering cells along the longest side (4 per model voxel)


def simplify_triangles(verts: np.ndarray, faces: np.ndarray, cells: int = CLUSTER_CELLS
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Vertex clustering: merge the vertices in each cell (at their mean, which keeps the
    bounding box), drop collapsed triangles. Unlike dropping triangles it makes no holes, and
    the engine voxelizes each part several times (frame, condition, label) at 64^3, so a
    quarter voxel is far below what it can see."""
    lo, hi = verts.min(0), verts.max(0)
    size = float((hi - lo).max()) or 1.0
    q = np.minimum(((verts - lo) / size * cells).astype(np.int64), cells - 1)
    key = (q[:, 0] * (cells + 1) + q[:, 1]) * (cells + 1) + q[:, 2]
    uniq, inverse = np.unique(key, return_inverse=True)
    count = np.bincount(inverse, minlength=len(uniq)).astype(np.float64)
    merged = np.stack([np.bincount(inverse, verts[:, k], len(uniq)) for k in range(3)], 1)
    merged /= count[:, None]
    f = inverse[faces]
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    return merged, f[keep]

def check_part_object(obj: bpy.types.Object) -> None:
    if obj.type != "MESH":
        raise AssemblyError(f"{obj.name!r} is a {obj.type.lower()} object; select mesh objects "
                            f"for the assembly")


def part_from_object(obj: bpy.types.Object, depsgraph: bpy.types.Depsgraph,
                     max_triangles: int | None = MAX_TRIANGLES) -> PartMesh:
    """The evaluated mesh (modifiers applied) as world-space triangles (simplified above
    ``MAX_TRIANGLES``)."""
    check_part_object(obj)
    ob_eval = obj.evaluated_get(depsgraph)
    mesh = ob_eval.to_mesh()
    try:
        mesh.calc_loop_triangles()
        nv, nt = len(mesh.vertices), len(mesh.loop_triangles)
        if nv == 0 or nt == 0:
            raise AssemblyError(f"{obj.name!r} has an empty mesh ({nv} vertices, {nt} faces); "
                                f"it cannot be used as a part")
        co = np.empty(nv * 3, dtype=np.float32)
        mesh.vertices.foreach_get("co", co)
        tri = np.empty(nt * 3, dtype=np.int32)
        mesh.loop_triangles.foreach_get("vertices", tri)
    finally:
        ob_eval.to_mesh_clear()
    m = np.array(ob_eval.matrix_world, dtype=np.float64)
    verts = co.reshape(-1, 3).astype(np.float64) @ m[:3, :3].T + m[:3, 3]
    faces = tri.reshape(-1, 3)
    if max_triangles is not None and len(faces) > max_triangles:
        verts, faces = simplify_triangles(verts, faces)
    label = obj.get(PROP_LABEL)
    return PartMesh(verts, faces, label if isinstance(label, str) else None,
                    obj.name)


# ---- engine -> Blender ---------------------------------------------------------------------

def label_material(label: str) -> bpy.types.Material:
    name = f"DP {label}"
    mat = bpy.data.materials.get(name)
    if mat is None:
        mat = bpy.data.materials.new(name)
        rgb = label_color(label)  # one palette for materials and contact sheets
        mat.diffuse_color = (*rgb, 1.0)   # viewport / Workbench colour
        if bpy.app.version < (5, 0, 0):  # 5.0 materials always have nodes (use_nodes deprecated)
            mat.use_nodes = True
        bsdf = mat.node_tree.nodes.get("Principled BSDF") if mat.node_tree else None
        if bsdf is not None:
            bsdf.inputs["Base Color"].default_value = (*rgb, 1.0)
    return mat


def new_mesh(name: str, verts: np.ndarray, faces: np.ndarray) -> bpy.types.Mesh:
    mesh = bpy.data.meshes.new(name)
    fill_mesh(mesh, verts, faces)
    return mesh


def fill_mesh(mesh: bpy.types.Mesh, verts: np.ndarray, faces: np.ndarray) -> None:
    """Triangles into a mesh with foreach_set (from_pydata is slow for 100k faces)."""
    mesh.clear_geometry()
    verts = np.asarray(verts, dtype=np.float32).reshape(-1, 3)
    faces = np.asarray(faces, dtype=np.int32).reshape(-1, 3)
    mesh.vertices.add(len(verts))
    mesh.vertices.foreach_set("co", verts.ravel())
    mesh.loops.add(faces.size)
    mesh.loops.foreach_set("vertex_index", faces.ravel())
    mesh.polygons.add(len(faces))
    mesh.polygons.foreach_set("loop_start", np.arange(0, faces.size, 3, dtype=np.int32))
    mesh.update(calc_edges=True)
    mesh.shade_smooth()


def suggestion_object(sug: Suggestion, round_id: str, index: int,
                      offset: tuple[float, float, float],
                      coll: bpy.types.Collection) -> bpy.types.Object:
    """A suggestion at its true place moved by ``offset`` (recorded for adopt)."""
    name = f"DP {sug.label} {index + 1}"
    obj = bpy.data.objects.new(name, new_mesh(name, sug.verts, sug.faces))
    obj.data.materials.append(label_material(sug.label))
    obj.location = offset
    write_suggestion_props(obj, sug, round_id, index, offset)
    coll.objects.link(obj)
    return obj


def write_suggestion_props(obj: bpy.types.Object, sug: Suggestion, round_id: str, index: int,
                           offset: tuple[float, float, float]) -> None:
    obj[PROP_SUGGESTION] = json.dumps({
        "round": round_id, "index": index, "label": sug.label,
        "label_prob": float(sug.label_prob), "scale": float(sug.scale),
        "translation": [float(v) for v in sug.translation],
        "offset": [float(v) for v in offset], "caveats": sug.caveats()})
    obj[PROP_LATENT] = [float(v) for v in np.asarray(sug.latent).ravel()]
    obj[PROP_LABEL] = sug.label


def replace_suggestion_mesh(obj: bpy.types.Object, sug: Suggestion) -> None:
    """Swap a suggestion's geometry in place (a reroll keeps the slot and the object)."""
    old = obj.data
    name = f"DP {sug.label} {suggestion_info(obj)['index'] + 1}"
    obj.data = new_mesh(name, sug.verts, sug.faces)
    obj.data.materials.append(label_material(sug.label))
    obj.name = name
    if old.users == 0:
        bpy.data.meshes.remove(old)


def instance_empty(coll_to_instance: bpy.types.Collection, offset: tuple[float, float, float],
                   coll: bpy.types.Collection, index: int) -> bpy.types.Object:
    """A linked instance of the assembly (not a copy) beside suggestion ``index``."""
    obj = bpy.data.objects.new(f"DP assembly {index + 1}", None)
    obj.instance_type = "COLLECTION"
    obj.instance_collection = coll_to_instance
    obj.location = offset
    obj.empty_display_size = 0.01
    obj[PROP_INSTANCE] = index
    coll.objects.link(obj)
    return obj


def layout_offsets(parts: list[np.ndarray], suggestions: list[np.ndarray],
                   count: int) -> list[tuple[float, float, float]]:
    """Slots along +X: wide enough for the assembly plus the widest suggestion, with a gap."""
    pts = [p for p in parts + suggestions if len(p)]
    if not pts:
        return [(0.0, 0.0, 0.0)] * count
    allp = np.concatenate(pts)
    lo, hi = allp.min(0), allp.max(0)
    size = float((hi - lo).max()) or 1.0
    step = float(hi[0] - lo[0]) + 0.3 * size
    return [((i + 1) * step, 0.0, 0.0) for i in range(count)]


def remove_object(obj: bpy.types.Object) -> None:
    data = obj.data
    bpy.data.objects.remove(obj, do_unlink=True)
    if isinstance(data, bpy.types.Mesh) and data.users == 0:
        bpy.data.meshes.remove(data)


def clear_suggestions(scene: bpy.types.Scene) -> int:
    """Remove every suggestion and assembly instance; returns how many suggestions went."""
    coll = bpy.data.collections.get(SUGGESTIONS)
    n = 0
    if coll is not None:
        for obj in list(coll.objects):
            if is_suggestion(obj) or is_instance(obj):
                n += is_suggestion(obj)
                remove_object(obj)
    ctx = bpy.data.collections.get(CONTEXT)
    if ctx is not None:
        bpy.data.collections.remove(ctx)
    if SCENE_ROUND in scene.keys():
        del scene[SCENE_ROUND]
    return n


def context_collection(objs: list[bpy.types.Object]) -> bpy.types.Collection:
    """An unlinked collection holding (linking, not copying) the parts a replacement keeps."""
    old = bpy.data.collections.get(CONTEXT)
    if old is not None:
        bpy.data.collections.remove(old)
    coll = bpy.data.collections.new(CONTEXT)
    for o in objs:
        coll.objects.link(o)
    return coll


# ---- scene state ---------------------------------------------------------------------------

def read_frame(scene: bpy.types.Scene) -> Frame | None:
    raw = scene.get(SCENE_FRAME)
    return Frame.from_dict(json.loads(raw)) if isinstance(raw, str) else None


def write_frame(scene: bpy.types.Scene, frame: Frame) -> None:
    scene[SCENE_FRAME] = json.dumps(frame.to_dict())


def read_round(scene: bpy.types.Scene) -> dict | None:
    raw = scene.get(SCENE_ROUND)
    return json.loads(raw) if isinstance(raw, str) else None


def write_round(scene: bpy.types.Scene, state: dict) -> None:
    scene[SCENE_ROUND] = json.dumps(state)


def select_only(context: bpy.types.Context, objs: list[bpy.types.Object],
                active: bpy.types.Object | None) -> None:
    # scene.objects, not view_layer.objects: right after removing objects the view layer's
    # object list can hold stale (None) entries until it is resynced.
    view_layer = context.view_layer
    names = {o.name for o in objs}
    for o in context.scene.objects:
        try:
            o.select_set(o.name in names, view_layer=view_layer)
        except RuntimeError:  # not in this view layer (excluded collection)
            pass
    if active is not None and active.name in view_layer.objects:
        view_layer.objects.active = active
