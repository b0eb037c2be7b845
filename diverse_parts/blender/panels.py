"""The "Diverse Parts" tab in the 3D viewport sidebar."""
from __future__ import annotations

import bpy

from . import jobs
from . import scene as dp_scene


class DP_UL_suggestions(bpy.types.UIList):
    """The current suggestions, named by semantic label; empties (assembly instances) hidden."""

    bl_idname = "DP_UL_suggestions"

    def draw_item(self, context, layout, data, item, icon, active_data, active_propname,
                  index=0, flt_flag=0):
        info = dp_scene.suggestion_info(item)
        caveats = info.get("caveats") or []
        row = layout.row(align=True)
        # A part shown only because too few passed every check says why, so it is not adopted
        # unseen.
        row.label(text=f"{index + 1}. {info['label']}",
                  icon="ERROR" if caveats else "MESH_DATA")
        row.label(text=caveats[0] if caveats else item.name)

    def filter_items(self, context, data, propname):
        # The list is the suggestion collection's objects in slot order.
        objs = getattr(data, propname)
        flags = [self.bitflag_filter_item if dp_scene.is_suggestion(o) else 0 for o in objs]
        return flags, []


class DP_PT_main(bpy.types.Panel):
    bl_label = "Diverse Parts"
    bl_idname = "DP_PT_main"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Diverse Parts"

    def draw(self, context: bpy.types.Context) -> None:
        settings = context.scene.diverse_parts
        layout = self.layout
        col = layout.column()
        col.prop(settings, "category")
        col.prop(settings, "model")
        col.prop(settings, "count")
        row = col.row(align=True)
        row.prop(settings, "seed")
        row.prop(settings, "random_seed", toggle=True)
        col.prop(settings, "resolution")
        col.prop(settings, "part_type")

        job = jobs.current()
        if job is not None:
            box = layout.box()
            box.label(text=f"{job.title}: {job.stage}", icon="TIME")
            box.progress(factor=job.fraction, type="BAR",
                         text=f"{int(job.fraction * 100)}%")
            box.operator("diverse_parts.cancel", icon="CANCEL")

        parts = dp_scene.assembly_objects(context.scene)
        layout.label(text=f"Assembly: {len(parts)} part{'s' if len(parts) != 1 else ''}",
                     icon="OUTLINER_COLLECTION")
        col = layout.column(align=True)
        col.operator("diverse_parts.new_initial", icon="ADD")
        col.operator("diverse_parts.suggest", icon="LIGHT")
        col.operator("diverse_parts.replace_part", icon="FILE_REFRESH")

        coll = bpy.data.collections.get(dp_scene.SUGGESTIONS)
        if coll is not None and any(dp_scene.is_suggestion(o) for o in coll.objects):
            state = dp_scene.read_round(context.scene) or {}
            layout.label(text=f"Suggestions ({state.get('model', '?')}, seed "
                              f"{state.get('seed', '?')})")
            layout.template_list("DP_UL_suggestions", "", coll, "objects", settings,
                                 "suggestion_index", rows=4)
            row = layout.row(align=True)
            row.operator("diverse_parts.adopt", icon="CHECKMARK")
            row.operator("diverse_parts.reroll_one", icon="FILE_REFRESH", text="Reroll")
            row = layout.row(align=True)
            row.operator("diverse_parts.reroll", icon="FILE_REFRESH")
            row.operator("diverse_parts.clear", icon="X")


classes = (DP_UL_suggestions, DP_PT_main)
