"""The Blender layer: properties, operators, panels, preferences, background jobs.

Each concern lives in its own module and exposes a ``classes`` tuple; registration order
matters (preferences and property groups before the operators and panels that use them).
"""
from __future__ import annotations

import bpy

from . import preferences, properties, operators, panels

_MODULES = (preferences, properties, operators, panels)


def register() -> None:
    for module in _MODULES:
        for cls in module.classes:
            bpy.utils.register_class(cls)
        if hasattr(module, "register_extra"):
            module.register_extra()


def unregister() -> None:
    for module in reversed(_MODULES):
        if hasattr(module, "unregister_extra"):
            module.unregister_extra()
        for cls in reversed(module.classes):
            bpy.utils.unregister_class(cls)
