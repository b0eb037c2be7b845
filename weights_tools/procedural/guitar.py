"""Procedural guitars: body, neck and head (exactly three parts).

The guitar stands up: long axis Z (head on top), strings face -Y, thin along Y. Body and head
outlines are unions of ellipses around a common centre, so they are star-shaped and can be
capped by a centre fan (see ``primitives.polar_union_outline``).
"""
from __future__ import annotations

import numpy as np

from . import primitives as pm
from ..shapes import Part

BODY_TYPES = ("acoustic", "double_cut", "single_cut", "bass", "v", "round")
HEAD_TYPES = ("3+3", "inline")
HEAD_ANGLES = ("straight", "angled")
# label -> the generator parameter that names its part's type (weights_tools.part_types)
PART_TYPES = {"body": "body_type", "head": "head_type"}

X, Z = (1.0, 0.0, 0.0), (0.0, 0.0, 1.0)


def _horn(c, tip, width) -> tuple:
    """Elongated ellipse from near the centre ``c`` out to ``tip`` (it contains ``c``)."""
    c, tip = np.asarray(c, float), np.asarray(tip, float)
    d = tip - c
    half = np.linalg.norm(d) / 2
    mid = c + d * 0.55
    return (mid[0], mid[1], half * 1.12, width, np.arctan2(d[1], d[0]))


def _body_outline(rng, kind: str) -> tuple[np.ndarray, np.ndarray, float, dict]:
    """Outline (x, z) with the body bottom at z=0, its fan centre, and thickness."""
    p = {}
    if kind == "acoustic":
        Lb = rng.uniform(45, 52)
        r1 = Lb * rng.uniform(0.29, 0.34)
        r2 = r1 * rng.uniform(0.72, 0.85)
        e = [(0, r1, r1, r1 * 1.04, 0.0), (0, Lb - r2, r2, r2 * 1.04, 0.0)]
        lo, hi = Lb - 2 * r2 * 1.04, 2 * r1 * 1.04  # z span covered by both ellipses
        cen = (0.0, (max(lo, r1) + min(hi, Lb - r2)) / 2)
        thick = rng.uniform(8, 12)
    elif kind in ("double_cut", "bass"):
        Lb = rng.uniform(36, 44) * (1.1 if kind == "bass" else 1.0)
        W = Lb * rng.uniform(0.72, 0.85)
        cen = (0.0, Lb * 0.42)
        e = [(0, Lb * 0.4, W / 2, Lb * 0.4, 0.0)]
        # Lower bout offset a little for "offset" bodies.
        off = rng.uniform(-0.08, 0.08) * W
        e.append((off, Lb * 0.3, W * 0.52, Lb * 0.3, 0.0))
        hl = rng.uniform(0.12, 0.3) * Lb * (1.6 if kind == "bass" else 1.0)
        hr = hl * rng.uniform(0.55, 1.0)  # treble horn is usually shorter
        hw = W * rng.uniform(0.05, 0.07)
        e.append(_horn(cen, (-W * rng.uniform(0.3, 0.42), Lb * 0.75 + hl), hw))
        e.append(_horn(cen, (W * rng.uniform(0.3, 0.42), Lb * 0.75 + hr), hw))
        thick = rng.uniform(3.5, 5.0)
        p["horn_length"] = float(hl)
    elif kind == "single_cut":
        Lb = rng.uniform(40, 46)
        W = Lb * rng.uniform(0.7, 0.8)
        cen = (0.0, Lb * 0.4)
        e = [(0, Lb * 0.33, W / 2, Lb * 0.33, 0.0),
             (-W * 0.12, Lb * 0.62, W * 0.38, Lb * 0.36, 0.0)]
        e.append(_horn(cen, (W * rng.uniform(0.2, 0.32), Lb * rng.uniform(0.85, 0.98)), W * 0.09))
        thick = rng.uniform(4.5, 6.0)
    elif kind == "v":
        Lb = rng.uniform(45, 55)
        a = np.radians(rng.uniform(18, 30))
        cen = (0.0, Lb * 0.82)
        ww = Lb * rng.uniform(0.14, 0.2)
        e = [_horn(cen, (s * Lb * np.sin(a), Lb * 0.82 - Lb * np.cos(a)), ww) for s in (-1, 1)]
        e.append((0, Lb * 0.85, Lb * 0.13, Lb * 0.15, 0.0))
        thick = rng.uniform(3.5, 4.5)
    else:  # round (mandolin / banjo-like)
        Lb = rng.uniform(30, 40)
        cen = (0.0, Lb / 2)
        e = [(0, Lb / 2, Lb * rng.uniform(0.42, 0.52), Lb / 2, 0.0)]
        thick = rng.uniform(5, 10)
    out = pm.polar_union_outline(e, n=96, centre=cen, smooth=3)
    zmin = out[:, 1].min()
    out[:, 1] -= zmin
    cen = np.array([cen[0], cen[1] - zmin])
    return out, cen, float(thick), p


def _neck_section(w: float, t: float, n: int = 12) -> np.ndarray:
    """D-shaped section in (x, y): flat fretboard toward -Y, rounded back toward +Y."""
    a = np.linspace(0, np.pi, n)
    back = np.stack([w / 2 * np.cos(a), -t / 2 + t * np.sin(a)], 1)  # from +x round to -x
    return back


def generate(rng: np.random.Generator) -> tuple[list[Part], dict]:
    kind = BODY_TYPES[rng.integers(len(BODY_TYPES))]
    out, cen, thick, p = _body_outline(rng, kind)
    body = [pm.slab(out, (0, 0, 0), X, Z, thick, centre2d=cen, bevel=rng.uniform(0.0, 0.03))]
    # Bridge on the face of the lower body: a small box half sunk into the top.
    zb = float(out[:, 1].max()) * (0.22 if kind != "v" else 0.55)
    bw = rng.uniform(6, 11)
    body.append(pm.box((0, -thick / 2, zb), (bw, 1.0, 1.6)))

    # Neck: from the body's top centre (heel sunk into the body) upwards.
    near = np.abs(out[:, 0]) < 2.5
    z_top = float(out[near, 1].max())
    scale = {"bass": 1.3, "round": 0.7}.get(kind, 1.0)
    neck_len = rng.uniform(42, 50) * scale
    heel = rng.uniform(3, 8)
    w0, w1 = rng.uniform(5.0, 6.2), rng.uniform(4.0, 4.8)
    nt = rng.uniform(2.0, 3.0)
    y_n = -thick / 2 + nt * 0.4  # fretboard just proud of the body face
    z0, z1 = z_top - heel, z_top - heel + neck_len
    rings = []
    for z, w in ((z0, w0), (z1, w1)):
        s = _neck_section(w, nt)
        rings.append(np.c_[s[:, 0], y_n + s[:, 1], np.full(len(s), z)])
    neck = pm.loft(rings)

    # Head: outline above the neck end, tuner posts on the face, optionally tilted back.
    htype = HEAD_TYPES[rng.integers(2)]
    hangle = HEAD_ANGLES[rng.integers(2)]
    lh = rng.uniform(14, 20)
    ht = rng.uniform(1.4, 2.0)
    if htype == "3+3":
        wh = rng.uniform(7, 10)
        hc = (0.0, lh * 0.45)
        e = [(0, lh * 0.55, wh / 2, lh * 0.5, 0.0), (0, lh * 0.2, w1 * 0.55, lh * 0.3, 0.0)]
        posts = [(s * wh * 0.27, lh * f) for s in (-1, 1) for f in (0.35, 0.6, 0.85)]
    else:
        side = 1 if rng.random() < 0.8 else -1
        n_t = 6 if kind != "bass" else 4
        wh = rng.uniform(6, 9)
        hc = (0.0, lh * 0.45)
        e = [(0, lh * 0.5, w1 * 0.55, lh * 0.52, 0.0),
             (side * wh * 0.3, lh * 0.65, lh * 0.42, wh * 0.42, np.radians(side * rng.uniform(70, 85)))]
        posts = [(-side * w1 * 0.12, lh * (0.2 + 0.75 * k / (n_t - 1))) for k in range(n_t)]
    hout = pm.polar_union_outline(e, n=64, centre=hc, smooth=2)
    overlap = 1.0
    z_h = z1 - overlap
    y_h = y_n - nt / 2 + ht / 2 + 0.05
    head = [pm.slab(hout, (0, y_h, z_h), X, Z, ht, centre2d=hc, bevel=0.03)]
    for x, z in posts:
        head.append(pm.cylinder((x, y_h, z_h + z), (x, y_h - ht / 2 - 1.2, z_h + z), 0.45, n=8))
    head = pm.merge(head)
    tilt = 0.0
    if hangle == "angled":
        tilt = float(rng.uniform(0.15, 0.25))
        head = pm.transform(head, pm.rot_x(-tilt), pivot=(0, y_h, z1))  # top tilts to +Y (back)
    p.update(body_type=kind, body_length=float(out[:, 1].max()), body_width=float(np.ptp(out[:, 0])),
             body_thickness=thick, neck_length=float(neck_len), head_type=htype, head_angle=hangle,
             head_tilt=tilt, head_length=float(lh))
    return [Part("body", *pm.merge(body)), Part("neck", *neck), Part("head", *head)], p
