"""Scene-level settings shown in the sidebar panel."""
from __future__ import annotations

import bpy

CATEGORIES = [("chair", "Chair", ""), ("airplane", "Airplane", ""), ("guitar", "Guitar", "")]
MODELS = [("cimle", "cIMLE", "Conditional implicit maximum likelihood estimation"),
          ("cddpm", "cDDPM", "Conditional denoising diffusion"),
          ("mdn", "MDN", "Mixture density network"),
          ("cgan", "cGAN", "Conditional GAN")]
# Label order per category as in docs/CONVENTIONS.md (the engine's manifest has the same).
LABELS = {"chair": ("seat", "back", "legs", "arms"),
          "airplane": ("body", "wings", "tail", "engines"),
          "guitar": ("body", "neck", "head")}
ANY = "ANY"


def _part_type_items(self, context):  # dynamic enum: the labels of the chosen category
    items = [(ANY, "Any", "Let the model choose the kind of part")]
    items += [(lb, lb.title(), f"Only suggest {lb}") for lb in LABELS.get(self.category, ())]
    _part_type_items.cache = items  # Blender needs the strings kept alive
    return items


def _select_suggestion(self, context) -> None:
    """Clicking a row in the suggestion list selects and activates that object."""
    from . import scene as dp_scene

    obj = dp_scene.list_object(self.suggestion_index)
    if obj is not None and obj.name in context.view_layer.objects:
        dp_scene.select_only(context, [obj], obj)


class DP_SceneSettings(bpy.types.PropertyGroup):
    category: bpy.props.EnumProperty(name="Category", items=CATEGORIES)  # type: ignore[valid-type]
    model: bpy.props.EnumProperty(  # type: ignore[valid-type]
        name="Model", items=MODELS, default="cimle",
        description="Which learned part suggestion network proposes the parts")
    count: bpy.props.IntProperty(  # type: ignore[valid-type]
        name="Suggestions", description="How many suggestions to show (N)",
        default=4, min=1, max=16)
    seed: bpy.props.IntProperty(name="Seed", default=0, min=0)  # type: ignore[valid-type]
    random_seed: bpy.props.BoolProperty(  # type: ignore[valid-type]
        name="Random", description="Draw a new random seed for every call (written back to Seed)",
        default=False)
    resolution: bpy.props.EnumProperty(  # type: ignore[valid-type]
        name="Mesh Resolution", items=[("64", "64", ""), ("128", "128", "")], default="64")
    part_type: bpy.props.EnumProperty(  # type: ignore[valid-type]
        name="Part Type", items=_part_type_items,
        description="Only suggest parts of this kind (Any: the model decides)")
    suggestion_index: bpy.props.IntProperty(  # type: ignore[valid-type]
        name="Suggestion", default=0, min=0, update=_select_suggestion)

    @property
    def label(self) -> str | None:
        return None if self.part_type in ("", ANY) else self.part_type


classes = (DP_SceneSettings,)


def register_extra() -> None:
    bpy.types.Scene.diverse_parts = bpy.props.PointerProperty(type=DP_SceneSettings)


def unregister_extra() -> None:
    del bpy.types.Scene.diverse_parts
