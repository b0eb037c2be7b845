"""Add-on preferences: device, CPU threads, folder of extra weights, default N."""
from __future__ import annotations

import bpy


def addon_package() -> str:
    # Installed as bl_ext.<repo>.diverse_parts; in tests as plain diverse_parts.
    return __package__.rsplit(".", 1)[0]


def get_preferences(context: bpy.types.Context | None = None) -> "DP_AddonPreferences | None":
    """The add-on preferences, or None when the package is registered without being enabled
    as an add-on (e.g. ``diverse_parts.register()`` in the bpy module)."""
    context = context or bpy.context
    addon = context.preferences.addons.get(addon_package())
    return addon.preferences if addon is not None else None


def session_options(context: bpy.types.Context | None = None) -> dict:
    """What the engine Session is built from: device, threads, extra weights folder, snap,
    placement draws."""
    from .jobs import resolve_weights_dir

    prefs = get_preferences(context)
    return {"device": prefs.device.lower() if prefs else "cpu",
            "threads": (prefs.threads or None) if prefs else None,
            "weights_dir": resolve_weights_dir(prefs.weights_dir if prefs else "",
                                               addon_package()),
            "snap": bool(prefs.snap_contact) if prefs else True,
            "vary_placement": bool(prefs.vary_placement) if prefs else True}


def _default_n_changed(self, context: bpy.types.Context) -> None:
    settings = getattr(context.scene, "diverse_parts", None) if context.scene else None
    if settings is not None:
        settings.count = self.default_n


class DP_AddonPreferences(bpy.types.AddonPreferences):
    bl_idname = addon_package()

    device: bpy.props.EnumProperty(  # type: ignore[valid-type]
        name="Device",
        items=[("CPU", "CPU", "Run the models on the CPU"),
               ("CUDA", "CUDA", "Run the models on an NVIDIA GPU when one is available")],
        default="CPU",
    )
    threads: bpy.props.IntProperty(  # type: ignore[valid-type]
        name="CPU Threads", description="Threads for inference (0 = all cores)",
        default=0, min=0, max=256,
    )
    weights_dir: bpy.props.StringProperty(  # type: ignore[valid-type]
        name="Extra Weights Folder",
        description="Folder with user-trained weights (empty: the extension's user directory)",
        subtype="DIR_PATH", default="",
    )
    default_n: bpy.props.IntProperty(  # type: ignore[valid-type]
        name="Default Suggestions", default=4, min=1, max=16,
        description="How many suggestions to show; changing it also sets the current scene's",
        update=_default_n_changed,
    )

    snap_contact: bpy.props.BoolProperty(  # type: ignore[valid-type]
        name="Snap Into Contact",
        description="Move a suggested part that stops just short of the selection (up to 4 "
                    "voxels of 64) onto it",
        default=True,
    )
    vary_placement: bpy.props.BoolProperty(  # type: ignore[valid-type]
        name="Vary Placement",
        description="Where the selection leaves a part's place open (an airplane's wings low, "
                    "mid or high), draw each suggestion's place from what the training shapes "
                    "show instead of always the average one",
        default=True,
    )

    def draw(self, context: bpy.types.Context) -> None:
        layout = self.layout
        layout.prop(self, "device")
        layout.prop(self, "threads")
        layout.prop(self, "weights_dir")
        from .jobs import resolve_weights_dir

        used = resolve_weights_dir(self.weights_dir, addon_package())
        layout.label(text=f"Looking in: {used or '(shipped weights only)'}", icon="FILE_FOLDER")
        layout.prop(self, "default_n")
        layout.prop(self, "snap_contact")
        layout.prop(self, "vary_placement")


classes = (DP_AddonPreferences,)
