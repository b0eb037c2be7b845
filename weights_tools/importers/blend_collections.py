"""A .blend file -> Shapes: each child collection of the scene collection (or of a named
collection) is one shape, its mesh objects (including nested collections) are the parts.

Label = object custom property ``dp_label``, else the object name without a ``.001`` suffix;
objects with the same label are merged into one part. Geometry is the evaluated mesh
(modifiers applied) in world space. Opening the file replaces the current Blender session.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..dataset import DatasetSummary, preprocess
from ..shapes import Part, Shape

_SUFFIX = re.compile(r"\.\d{3}$")


def part_label(obj) -> str:
    label = obj.get("dp_label")
    return str(label) if label else _SUFFIX.sub("", obj.name)


def _world_triangles(obj, depsgraph) -> tuple[np.ndarray, np.ndarray]:
    ev = obj.evaluated_get(depsgraph)
    mesh = ev.to_mesh()
    try:
        mesh.calc_loop_triangles()
        v = np.empty(len(mesh.vertices) * 3, np.float64)
        mesh.vertices.foreach_get("co", v)
        f = np.empty(len(mesh.loop_triangles) * 3, np.int64)
        mesh.loop_triangles.foreach_get("vertices", f)
    finally:
        ev.to_mesh_clear()
    m = np.array(obj.matrix_world, np.float64)
    v = v.reshape(-1, 3) @ m[:3, :3].T + m[:3, 3]
    return v, f.reshape(-1, 3)


def read_blend(path: str | Path, category: str = "custom", collection: str | None = None
               ) -> tuple[list[Shape], list[str]]:
    import bpy

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such .blend file")
    bpy.ops.wm.open_mainfile(filepath=str(path))
    if collection:
        parent = bpy.data.collections.get(collection)
        if parent is None:
            raise ValueError(f"{path}: no collection named {collection!r}")
    else:
        parent = bpy.context.scene.collection
    depsgraph = bpy.context.evaluated_depsgraph_get()
    shapes, warn = [], []
    for coll in parent.children:
        objs = sorted(coll.all_objects, key=lambda o: o.name)
        if not objs:
            warn.append(f"skipped collection {coll.name!r}: it is empty")
            continue
        merged: dict[str, tuple[list, list]] = {}
        for obj in objs:
            if obj.type != "MESH":
                warn.append(f"collection {coll.name!r}: object {obj.name!r} is a {obj.type}, "
                            "not a mesh: ignored")
                continue
            v, f = _world_triangles(obj, depsgraph)
            if len(f) == 0:
                warn.append(f"collection {coll.name!r}: mesh {obj.name!r} has no faces: ignored")
                continue
            vs, fs = merged.setdefault(part_label(obj), ([], []))
            fs.append(f + sum(len(x) for x in vs))
            vs.append(v)
        parts = [Part(l, np.concatenate(vs), np.concatenate(fs)) for l, (vs, fs) in merged.items()]
        shapes.append(Shape(coll.name, category, parts))
    if not parent.children:
        warn.append(f"{path}: collection {parent.name!r} has no child collections (shapes)")
    return shapes, warn


def import_blend(path: str | Path, out_dir: str | Path, category: str = "custom",
                 collection: str | None = None, **kw) -> DatasetSummary:
    shapes, warn = read_blend(path, category, collection)
    return preprocess(shapes, category, out_dir, source=f"blend:{path}", warnings=warn, **kw)
