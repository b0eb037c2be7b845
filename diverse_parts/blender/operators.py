"""Operators (their bl_idnames are the public scripting API)."""
from __future__ import annotations

classes: tuple = ()
