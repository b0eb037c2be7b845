"""Headless Blender (Workbench) contact sheets of part-labelled shapes.

All shapes go into one scene, each normalised and laid out on a grid in the plane facing an
orthographic camera that looks from front-left-above (-X, -Y, +Z); a single render is much
faster than one render per tile.
"""
from __future__ import annotations

import colorsys
import zlib
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .shapes import Shape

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


def render_contact_sheet(shapes: list[list[tuple[np.ndarray, np.ndarray, str]]], out_png: str,
                         cols: int = 4, tile: int = 256, title: str | None = None,
                         names: list[str] | None = None, view_dir=None) -> str:
    """Render shapes (each a list of (verts, faces, label)) on a grid into ``out_png``.

    ``view_dir``: direction the camera looks along (default ``VIEW_DIR``, from -X -Y +Z).
    """
    import bpy

    view = VIEW_DIR if view_dir is None else np.asarray(view_dir, float) / np.linalg.norm(view_dir)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    right, up = _camera_axes(view)
    cols = max(1, min(cols, len(shapes)))
    rows = (len(shapes) + cols - 1) // cols
    cell = 1.0  # world size of a tile
    mats = {}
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
            me.vertices.add(len(v))
            me.vertices.foreach_set("co", v.astype(np.float32).ravel())
            me.loops.add(f.size)
            me.loops.foreach_set("vertex_index", f.astype(np.int32).ravel())
            me.polygons.add(len(f))
            me.polygons.foreach_set("loop_start", np.arange(0, f.size, 3, dtype=np.int32))
            me.update()
            me.validate()
            ob = bpy.data.objects.new(me.name, me)
            ob.color = (*label_color(label), 1.0)
            scene.collection.objects.link(ob)
        if names:
            _text(scene, names[i], centre - 0.45 * cell * up - 0.45 * cell * right, right, up, 0.05,
                  (0.2, 0.2, 0.2))
    if title:
        _text(scene, title, (rows / 2 * cell + 0.05) * up - cols / 2 * cell * right + 0.02 * right,
              right, up, 0.09, (0.0, 0.0, 0.0))
    extra = 0.2 if title else 0.0
    cam_data = bpy.data.cameras.new("cam")
    cam_data.type = "ORTHO"
    cam_data.ortho_scale = max(cols, rows + extra) * cell
    cam = bpy.data.objects.new("cam", cam_data)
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
    world.color = (1.0, 1.0, 1.0)
    scene.world = world
    scene.view_settings.view_transform = "Standard"
    scene.render.resolution_x = cols * tile
    scene.render.resolution_y = int(round((rows + extra) * tile))
    scene.render.resolution_percentage = 100
    scene.render.film_transparent = False
    scene.render.image_settings.file_format = "PNG"
    scene.render.filepath = str(out_png)
    bpy.ops.render.render(write_still=True)
    return str(out_png)


def _text(scene, body: str, loc, right, up, size: float, color) -> None:
    import bpy
    from mathutils import Matrix

    cu = bpy.data.curves.new("txt", "FONT")
    cu.body = body
    cu.size = size
    ob = bpy.data.objects.new("txt", cu)
    # Lay the text in the plane facing the camera.
    normal = np.cross(right, up)
    m = Matrix(np.c_[np.stack([right, up, normal], 1), np.asarray(loc, float)].tolist() + [[0, 0, 0, 1]])
    ob.matrix_world = m
    ob.color = (*color, 1.0)
    scene.collection.objects.link(ob)


def render_shapes(shapes: list["Shape"], out_png: str, cols: int = 4, tile: int = 256,
                  title: str | None = None, show_names: bool = True, view_dir=None) -> str:
    """Contact sheet of ``weights_tools.shapes.Shape`` objects."""
    data = [[(p.verts, p.faces, p.label) for p in s.parts] for s in shapes]
    return render_contact_sheet(data, out_png, cols=cols, tile=tile, title=title,
                                names=[s.name for s in shapes] if show_names else None, view_dir=view_dir)
