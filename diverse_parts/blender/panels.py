"""The "Diverse Parts" tab in the 3D viewport sidebar."""
from __future__ import annotations

import bpy


class DP_PT_main(bpy.types.Panel):
    bl_label = "Diverse Parts"
    bl_idname = "DP_PT_main"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Diverse Parts"

    def draw(self, context: bpy.types.Context) -> None:
        settings = context.scene.diverse_parts
        col = self.layout.column()
        col.prop(settings, "category")
        col.prop(settings, "model")
        col.prop(settings, "count")
        row = col.row(align=True)
        row.prop(settings, "seed")
        row.prop(settings, "random_seed", toggle=True)
        col.prop(settings, "resolution")


classes = (DP_PT_main,)
