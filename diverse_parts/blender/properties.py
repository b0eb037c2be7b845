"""Scene-level settings shown in the sidebar panel."""
from __future__ import annotations

import bpy

CATEGORIES = [("chair", "Chair", ""), ("airplane", "Airplane", ""), ("guitar", "Guitar", "")]
MODELS = [("cimle", "cIMLE", "Conditional implicit maximum likelihood estimation"),
          ("cddpm", "cDDPM", "Conditional denoising diffusion"),
          ("mdn", "MDN", "Mixture density network"),
          ("cgan", "cGAN", "Conditional GAN")]


class DP_SceneSettings(bpy.types.PropertyGroup):
    category: bpy.props.EnumProperty(name="Category", items=CATEGORIES)  # type: ignore[valid-type]
    model: bpy.props.EnumProperty(name="Model", items=MODELS)  # type: ignore[valid-type]
    count: bpy.props.IntProperty(name="Suggestions", default=4, min=1, max=16)  # type: ignore[valid-type]
    seed: bpy.props.IntProperty(name="Seed", default=0, min=0)  # type: ignore[valid-type]
    random_seed: bpy.props.BoolProperty(name="Random", default=False)  # type: ignore[valid-type]
    resolution: bpy.props.EnumProperty(  # type: ignore[valid-type]
        name="Mesh Resolution", items=[("64", "64", ""), ("128", "128", "")], default="64")


classes = (DP_SceneSettings,)


def register_extra() -> None:
    bpy.types.Scene.diverse_parts = bpy.props.PointerProperty(type=DP_SceneSettings)


def unregister_extra() -> None:
    del bpy.types.Scene.diverse_parts
