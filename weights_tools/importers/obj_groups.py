"""OBJ files with one group (``g``/``o``) per part -> Shapes; a directory of .obj is a dataset.

Group name = part label; groups with the same name are merged into one part (e.g. four leg
groups named ``legs``). Polygons are fan-triangulated, negative (relative) indices are
supported, ``v`` coordinates are taken as-is (Z up, front -Y). Faces before any group have no
label: that shape is skipped with a message (guessing a label would corrupt the label set).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..dataset import DatasetSummary, ShapeSkipped, preprocess
from ..shapes import Part, Shape


def read_obj(path: str | Path, category: str = "custom") -> Shape:
    """Parse one OBJ into a Shape (raises ShapeSkipped naming the file and problem)."""
    path = Path(path)
    try:
        text = path.read_text(errors="replace")
    except OSError as e:
        raise ShapeSkipped(f"{path}: cannot read ({e})") from None
    verts: list[list[float]] = []
    groups: dict[str, list[list[int]]] = {}
    current: str | None = None
    unlabelled = 0
    for n, line in enumerate(text.splitlines(), 1):
        tok = line.split()
        if not tok or tok[0].startswith("#"):
            continue
        try:
            if tok[0] == "v":
                verts.append([float(x) for x in tok[1:4]])
            elif tok[0] in ("g", "o"):
                current = " ".join(tok[1:]).strip() or None
            elif tok[0] == "f":
                idx = [int(t.split("/")[0]) for t in tok[1:]]
                idx = [i - 1 if i > 0 else len(verts) + i for i in idx]
                if len(idx) < 3 or min(idx) < 0 or max(idx) >= len(verts):
                    raise ValueError("bad face")
                if current is None:
                    unlabelled += 1
                    continue
                tris = groups.setdefault(current, [])
                tris += [[idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1)]
        except (ValueError, IndexError):
            raise ShapeSkipped(f"{path}:{n}: malformed line {line.strip()[:60]!r}") from None
    if unlabelled:
        raise ShapeSkipped(f"{path}: {unlabelled} face(s) come before any 'g'/'o' group, so "
                           "they have no part label")
    v = np.asarray(verts, np.float64).reshape(-1, 3)
    parts = []
    for label, tris in groups.items():
        if not tris:
            continue
        f = np.asarray(tris, np.int64)
        used, local = np.unique(f, return_inverse=True)  # per-part vertices only
        parts.append(Part(label, v[used], local.reshape(-1, 3)))
    return Shape(path.stem, category, parts)


def import_obj_dir(src: str | Path, out_dir: str | Path, category: str = "custom",
                   **kw) -> DatasetSummary:
    src = Path(src)
    files = [src] if src.is_file() else sorted(src.glob("*.obj"))
    shapes, warn = [], [] if files else [f"{src}: no .obj files"]
    for f in files:
        try:
            shapes.append(read_obj(f, category))
        except ShapeSkipped as e:
            warn.append(f"skipped {e}")
    return preprocess(shapes, category, out_dir, source=f"obj:{src}", warnings=warn, **kw)
