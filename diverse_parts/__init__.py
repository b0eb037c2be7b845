"""Diverse Parts: learned, diverse part suggestions for building 3D shapes part by part.

The package is both a Blender extension (``register``/``unregister``) and a plain Python
package whose ``engine`` subpackage runs without Blender. bpy is imported lazily so that the
engine, benchmarks and CLI work in any Python 3.11 with the pinned dependencies.
"""
from __future__ import annotations


def register() -> None:
    from . import blender

    blender.register()


def unregister() -> None:
    from . import blender

    blender.unregister()
