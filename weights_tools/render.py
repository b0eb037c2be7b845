"""Headless Blender (Workbench) contact sheets of part-labelled shapes.

The renderer itself is the product's (``diverse_parts.render``, shipped with the extension);
this module keeps the developer-side entry points: ``render_contact_sheet`` (which, as before,
starts from an empty factory scene) and ``render_shapes`` for ``weights_tools.shapes.Shape``.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

from diverse_parts import render as _render
from diverse_parts.render import VIEW_DIR, label_color  # noqa: F401  (public names kept)

if TYPE_CHECKING:
    from .shapes import Shape


def render_contact_sheet(shapes, out_png: str, cols: int = 4, tile: int = 256,
                         title: str | None = None, names: list[str] | None = None,
                         view_dir=None) -> str:
    """Render shapes (each a list of (verts, faces, label)) on a grid into ``out_png``.

    ``view_dir``: direction the camera looks along (default ``VIEW_DIR``, from -X -Y +Z).
    """
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    return _render.render_contact_sheet(shapes, out_png, cols=cols, tile=tile, title=title,
                                        names=names, view_dir=view_dir)


def render_shapes(shapes: list["Shape"], out_png: str, cols: int = 4, tile: int = 256,
                  title: str | None = None, show_names: bool = True, view_dir=None) -> str:
    """Contact sheet of ``weights_tools.shapes.Shape`` objects."""
    data = [[(p.verts, p.faces, p.label) for p in s.parts] for s in shapes]
    return render_contact_sheet(data, out_png, cols=cols, tile=tile, title=title,
                                names=[s.name for s in shapes] if show_names else None,
                                view_dir=view_dir)
