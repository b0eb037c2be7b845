"""Headless Workbench contact sheets of part-labelled shapes (the product's renderer).

All shapes go into one temporary scene, each normalised and laid out on a grid in the plane
facing an orthographic camera that looks from front-left-above (-X, -Y, +Z); a single render is
much faster than one render per tile. The temporary scene and everything made for it is removed
afterwards, so rendering never changes the artist's file. ``weights_tools.render`` delegates here.
"""
from __future__ import annotations

import colorsys
import os
import zlib
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

ShapeParts = Sequence[tuple[np.ndarray, np.ndarray, str]]   # (verts, faces, label) per part

# Fixed colours for the known labels (index order of docs/CONVENTIONS.md), distinct by hue.
_PALETTE = {
    "seat": (0.90, 0.33, 0.25), "body": (0.90, 0.33, 0.25),
    "back": (0.25, 0.55, 0.90), "wings": (0.25, 0.55, 0.90), "neck": (0.25, 0.55, 0.90),
    "legs": (0.30, 0.75, 0.35), "tail": (0.30, 0.75, 0.35), "head": (0.30, 0.75, 0.35),
    "arms": (0.95, 0.75, 0.20), "engines": (0.95, 0.75, 0.20),
}

# Default camera direction (looking from front-left-above toward the origin).
VIEW_DIR = np.array([1.0, 1.0, -0.8]) / np.linalg.norm([1.0, 1.0, -0.8])


def label_color(label: str) -> tuple[float, float, float]:
    """Stable colour of a label: fixed palette, else a hue from a CRC of the name."""
    if label in _PALETTE:
        return _PALETTE[label]
    h = (zlib.crc32(label.encode()) % 360) / 360.0
    return colorsys.hsv_to_rgb(h, 0.65, 0.9)


def _camera_axes(view: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    right = np.cross(view, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, view)
    return right, up


def _look_at_quat(direction: np.ndarray):
    from mathutils import Vector
    return Vector(direction.tolist()).to_track_quat("-Z", "Y")


def render_contact_sheet(shapes: list[ShapeParts], out_png: str | os.PathLike, cols: int = 4,
                         tile: int = 256, title: str | None = None,
                         names: list[str] | None = None, view_dir=None,
                         color: Callable[[str], tuple[float, float, float]] = label_color
                         ) -> str:
    """Render shapes (each a list of (verts, faces, label)) on a grid into ``out_png``.

    ``view_dir``: direction the camera looks along (default ``VIEW_DIR``, from -X -Y +Z).
    ``color``: label -> RGB. The PNG appears only when complete (rendered to a temporary name
    in the same folder, then renamed).
    """
    import bpy

    if not shapes:
        raise ValueError("render_contact_sheet: no shapes to render")
    view = VIEW_DIR if view_dir is None else np.asarray(view_dir, float) / np.linalg.norm(view_dir)
    out_png = Path(out_png)
    scene = bpy.data.scenes.new("DP contact sheet")
    made: list = []   # every ID block made here, removed afterwards
    try:
        _build(bpy, scene, made, shapes, view, cols, tile, title, names, color)
        tmp = out_png.with_name(f".{out_png.stem}.partial.png")
        scene.render.filepath = str(tmp)
        bpy.ops.render.render(write_still=True, scene=scene.name)
        os.replace(tmp, out_png)
    finally:
        for block in made:
            _remove(bpy, block)
        bpy.data.scenes.remove(scene)
    return str(out_png)


def _build(bpy, scene, made: list, shapes, view, cols, tile, title, names, color) -> None:
    right, up = _camera_axes(view)
    cols = max(1, min(cols, len(shapes)))
    rows = (len(shapes) + cols - 1) // cols
    cell = 1.0  # world size of a tile
    for i, parts in enumerate(shapes):
        allv = np.concatenate([np.asarray(v, float) for v, _, _ in parts])
        lo, hi = allv.min(0), allv.max(0)
        c = (lo + hi) / 2
        # Scale so the projected extent fills ~85% of the tile.
        proj = (allv - c) @ np.stack([right, up], 1)
        ext = max(float(np.ptp(proj[:, 0])), float(np.ptp(proj[:, 1])), 1e-9)
        s = 0.85 * cell / ext
        pc = (proj.max(0) + proj.min(0)) / 2
        r, q = divmod(i, cols)
        centre = (q - (cols - 1) / 2) * cell * right - (r - (rows - 1) / 2) * cell * up
        centre = centre - (pc[0] * right + pc[1] * up) * s
        for j, (v, f, label) in enumerate(parts):
            v = (np.asarray(v, float) - c) * s + centre
            f = np.asarray(f, np.int64)
            me = bpy.data.meshes.new(f"s{i}_{j}_{label}")
            made.append(me)
            me.vertices.add(len(v))
            me.vertices.foreach_set("co", v.astype(np.float32).ravel())
            me.loops.add(f.size)
            me.loops.foreach_set("vertex_index", f.astype(np.int32).ravel())
            me.polygons.add(len(f))
            me.polygons.foreach_set("loop_start", np.arange(0, f.size, 3, dtype=np.int32))
            me.update()
            me.validate()
            ob = bpy.data.objects.new(me.name, me)
            made.insert(0, ob)  # objects before their data
            ob.color = (*color(label), 1.0)
            scene.collection.objects.link(ob)
        if names:
            _text(bpy, scene, made, names[i],
                  centre - 0.45 * cell * up - 0.45 * cell * right, right, up, 0.05,
                  (0.2, 0.2, 0.2))
    if title:
        _text(bpy, scene, made, title,
              (rows / 2 * cell + 0.05) * up - cols / 2 * cell * right + 0.02 * right,
              right, up, 0.09, (0.0, 0.0, 0.0))
    extra = 0.2 if title else 0.0
    cam_data = bpy.data.cameras.new("cam")
    cam_data.type = "ORTHO"
    cam_data.ortho_scale = max(cols, rows + extra) * cell
    cam = bpy.data.objects.new("cam", cam_data)
    made[:0] = [cam]
    made.append(cam_data)
    cam.location = (-view * 20 + up * extra / 2).tolist()
    cam.rotation_mode = "QUATERNION"
    cam.rotation_quaternion = _look_at_quat(view)
    cam_data.clip_end = 100
    scene.collection.objects.link(cam)
    scene.camera = cam

    scene.render.engine = "BLENDER_WORKBENCH"
    sh = scene.display.shading
    sh.light = "STUDIO"
    sh.color_type = "OBJECT"
    sh.show_object_outline = True
    sh.show_cavity = True
    sh.cavity_type = "WORLD"
    world = bpy.data.worlds.new("w")
    made.append(world)
    world.color = (1.0, 1.0, 1.0)
    scene.world = world
    scene.view_settings.view_transform = "Standard"
    scene.render.resolution_x = cols * tile
    scene.render.resolution_y = int(round((rows + extra) * tile))
    scene.render.resolution_percentage = 100
    scene.render.film_transparent = False
    scene.render.use_file_extension = False   # the temporary name already ends in .png
    scene.render.image_settings.file_format = "PNG"
    # No date / render-time metadata in the PNG: the same shapes give the same bytes.
    for prop in scene.render.bl_rna.properties:
        if prop.identifier.startswith("use_stamp") and prop.type == "BOOLEAN":
            setattr(scene.render, prop.identifier, False)


def _text(bpy, scene, made: list, body: str, loc, right, up, size: float, color) -> None:
    from mathutils import Matrix

    cu = bpy.data.curves.new("txt", "FONT")
    cu.body = body
    cu.size = size
    ob = bpy.data.objects.new("txt", cu)
    made.insert(0, ob)
    made.append(cu)
    # Lay the text in the plane facing the camera.
    normal = np.cross(right, up)
    m = Matrix(np.c_[np.stack([right, up, normal], 1), np.asarray(loc, float)].tolist()
               + [[0, 0, 0, 1]])
    ob.matrix_world = m
    ob.color = (*color, 1.0)
    scene.collection.objects.link(ob)


def _remove(bpy, block) -> None:
    # Objects come first in ``made``, so their data has no users left when it is removed.
    kind = {"Object": bpy.data.objects, "Mesh": bpy.data.meshes, "TextCurve": bpy.data.curves,
            "Camera": bpy.data.cameras, "World": bpy.data.worlds}[type(block).__name__]
    kind.remove(block)
