"""Procedural chairs: seat, back, legs (one part, many components) and optional arms.

Parameter space follows the procedural chair library used by the paper: width/depth 20-40,
leg height as a fraction of chair height 0.2-0.7, and discrete leg/seat/back/arm types, plus
continuous variation (thicknesses, back tilt and height, slats). Units are arbitrary; Z up,
front is -Y.
"""
from __future__ import annotations

import numpy as np

from . import primitives as pm
from ..shapes import Part

LEG_TYPES = ("round", "office", "basic", "support")
SEAT_TYPES = ("basic", "curved")
BACK_TYPES = ("basic", "office")
ARM_TYPES = ("basic", "curved", "office")
# label -> the generator parameter that names its part's type (weights_tools.part_types)
PART_TYPES = {"seat": "seat_type", "back": "back_type", "legs": "leg_type", "arms": "arm_type"}

EPS = 0.4  # overlap at joins (units), well under 1% of a chair's longest side


def _inside(x: float, y: float, W: float, D: float, e: float | None, level: float = 0.9):
    """Pull (x, y) towards the centre until it lies inside the seat outline (superellipse
    exponent ``e``; None means a rectangular seat) so legs and arms stay under/on the seat."""
    if e is None:
        return x, y
    f = abs(2 * x / W) ** e + abs(2 * y / D) ** e
    k = min(1.0, (level / f) ** (1 / e)) if f > 0 else 1.0
    return x * k, y * k


def _seat(rng, kind, W, D, z0, t, e) -> pm.Mesh:
    if kind == "basic":
        return pm.box((0, 0, z0 + t / 2), (W, D, t))
    # Cushion: superellipse outline, straight sides, then a bulged top closed by a raised fan.
    out = pm.superellipse2d(W / 2, D / 2, e, 40)
    bulge = rng.uniform(0.15, 0.5) * t
    rings = [np.c_[out, np.full(len(out), z0)], np.c_[out, np.full(len(out), z0 + 0.75 * t)],
             np.c_[out * 0.93, np.full(len(out), z0 + t)],
             np.c_[out * 0.75, np.full(len(out), z0 + t + bulge * 0.7)]]
    return pm.loft(rings, start=(0, 0, z0), end=(0, 0, z0 + t + bulge))


def _back(rng, kind, W, D, ztop_seat, H_back, tilt, p) -> pm.Mesh:
    tb = rng.uniform(1.2, 3.0)
    y = D / 2 - tb / 2
    z0 = ztop_seat - EPS
    comps = []
    if kind == "basic":
        bw = W * rng.uniform(0.85, 1.0)
        slats = rng.random() < 0.4
        p["back_slats"] = int(rng.integers(2, 6)) if slats else 0
        if slats:
            rail_h = H_back * rng.uniform(0.15, 0.3)
            post_w = rng.uniform(1.5, 3.0)
            # Two side posts, a top rail and vertical slats between them.
            for sx in (-1, 1):
                comps.append(pm.box((sx * (bw / 2 - post_w / 2), y, z0 + H_back / 2), (post_w, tb, H_back)))
            comps.append(pm.box((0, y, z0 + H_back - rail_h / 2), (bw - 2 * post_w + 2 * EPS, tb * 0.9, rail_h)))
            n = p["back_slats"]
            sw = (bw - 2 * post_w) / (2 * n + 1)
            xs = -bw / 2 + post_w + sw * (1.5 + 2 * np.arange(n))
            for x in xs:
                comps.append(pm.box((x, y, z0 + (H_back - rail_h) / 2 + EPS / 2),
                                    (sw, tb * 0.6, H_back - rail_h + EPS * 2)))
        else:
            comps.append(pm.box((0, y, z0 + H_back / 2), (bw, tb, H_back)))
    else:
        # Office: rounded panel on a stem rising from the seat's rear.
        p["back_slats"] = 0
        gap = H_back * rng.uniform(0.1, 0.3)
        ph = H_back - gap
        pw = W * rng.uniform(0.7, 0.95)
        e = rng.uniform(2.2, 4.0)
        out = pm.superellipse2d(pw / 2, ph / 2, e, 40)
        comps.append(pm.slab(out, (0, y, z0 + gap + ph / 2), (1, 0, 0), (0, 0, 1), tb * 1.3, bevel=0.04))
        sw = rng.uniform(2.0, 4.0)
        comps.append(pm.box((0, y + tb * 0.3, z0 + (gap + ph * 0.3) / 2), (sw, tb * 0.8, gap + ph * 0.3)))
    pivot = (0, D / 2, ztop_seat)
    return pm.transform(pm.merge(comps), pm.rot_x(-tilt), pivot=pivot)  # top leans to +Y (rear)


def _legs(rng, kind, W, D, z_top, e, p) -> pm.Mesh:
    """Legs from the floor (z=0) to ``z_top`` (slightly inside the seat's bottom)."""
    th = rng.uniform(1.2, 3.0)
    p["leg_thickness"] = float(th)
    inset = rng.uniform(0.3, 1.5) + th / 2
    cx, cy = W / 2 - inset, D / 2 - inset
    cx, cy = _inside(cx, cy, W, D, e, 0.85)
    corners = [(sx * cx, sy * cy) for sx in (-1, 1) for sy in (-1, 1)]
    comps = []
    if kind == "basic":
        for x, y in corners:
            comps.append(pm.box((x, y, z_top / 2), (th, th, z_top)))
    elif kind == "round":
        splay = rng.uniform(0.0, 0.12) * z_top
        taper = rng.uniform(0.55, 1.0)
        p["leg_splay"] = float(splay)
        for x, y in corners:
            bot = (x + np.sign(x) * splay, y + np.sign(y) * splay, 0.0)
            comps.append(pm.cylinder(bot, (x, y, z_top), th / 2 * taper, th / 2, n=14))
    elif kind == "office":
        r_col = rng.uniform(1.0, 2.2)
        spoke = min(W, D) * rng.uniform(0.45, 0.65)
        zb = rng.uniform(1.2, 2.5)  # spokes sit on casters above the floor
        comps.append(pm.cylinder((0, 0, zb * 0.8), (0, 0, z_top), r_col, r_col * 0.8, n=16))
        comps.append(pm.cylinder((0, 0, zb * 0.5), (0, 0, zb * 1.6), r_col * 1.6, n=16))
        a0 = rng.uniform(0, 2 * np.pi / 5)
        for k in range(5):
            a = a0 + 2 * np.pi * k / 5
            tip = np.array([np.cos(a) * spoke, np.sin(a) * spoke, zb])
            comps.append(pm.cylinder((0, 0, zb * 1.2), tip, th * 0.5, th * 0.35, n=10))
            comps.append(pm.cylinder(tip + (0, 0, 0.3), (tip[0], tip[1], 0.0), zb * 0.45, n=10))
    else:  # support: legs joined by stretchers, or a sled frame
        sled = rng.random() < 0.4
        p["leg_support"] = "sled" if sled else "stretcher"
        r = th / 2
        if sled:
            zr = r
            for sx in (-1, 1):
                x = sx * cx
                comps.append(pm.cylinder((x, -cy - r, zr), (x, cy + r, zr), r, n=12))  # runner
                for sy in (-1, 1):
                    comps.append(pm.cylinder((x, sy * cy, zr), (x, sy * cy, z_top), r, n=12))
            if rng.random() < 0.5:
                comps.append(pm.cylinder((-cx, cy, zr), (cx, cy, zr), r * 0.8, n=10))
        else:
            for x, y in corners:
                comps.append(pm.box((x, y, z_top / 2), (th, th, z_top)))
            zs = z_top * rng.uniform(0.2, 0.45)
            h_style = rng.random() < 0.5
            sr = th * 0.3
            if h_style:  # H stretcher: two side bars and a cross bar
                for sx in (-1, 1):
                    comps.append(pm.cylinder((sx * cx, -cy, zs), (sx * cx, cy, zs), sr, n=10))
                comps.append(pm.cylinder((-cx, 0, zs), (cx, 0, zs), sr, n=10))
            else:  # box stretcher all round
                for sy in (-1, 1):
                    comps.append(pm.cylinder((-cx, sy * cy, zs), (cx, sy * cy, zs), sr, n=10))
                for sx in (-1, 1):
                    comps.append(pm.cylinder((sx * cx, -cy, zs * 1.1), (sx * cx, cy, zs * 1.1), sr, n=10))
    return pm.merge(comps)


def _arms(rng, kind, W, D, z_seat_top, z_seat_bot, H_arm, e, p) -> pm.Mesh:
    aw = rng.uniform(1.5, 3.5)
    za = z_seat_top + H_arm
    comps = []
    for sx in (-1, 1):
        # Arms attach over the seat's front half, where a rounded seat is narrower.
        x = sx * _inside(W / 2 - aw / 2, -D * 0.3, W, D, e, 0.92)[0]
        if kind == "basic":
            # Front post plus a straight rest running back to the chair's rear.
            y_post = -D / 2 + aw / 2 + D * 0.08
            comps.append(pm.box((x, y_post, (z_seat_top - EPS + za) / 2), (aw, aw, za - z_seat_top + EPS)))
            comps.append(pm.box((x, 0.0, za + aw / 3), (aw * 1.1, D, aw * 0.8)))
        elif kind == "curved":
            # A tube rising from the seat's front side and bending back over to the rear.
            phi = np.linspace(0, np.pi / 2, 10)
            y0, ry = -D / 2 + D * 0.12, D * rng.uniform(0.25, 0.45)
            zs = z_seat_top - EPS
            ys = np.r_[y0 + ry * (1 - np.cos(phi)), np.linspace(y0 + ry, D / 2 - 1.0, 5)[1:]]
            zz = np.r_[zs + (za - zs) * np.sin(phi), np.full(4, za)]
            path = np.stack([np.full_like(ys, x), ys, zz], 1)
            comps.append(pm.sweep_tube(path, aw / 2, n=12))
        else:  # office: L bracket bolted under the seat plus a padded rest
            zb = z_seat_bot + EPS
            comps.append(pm.box((x + sx * aw * 0.3, -D * 0.05, (zb + za) / 2), (aw * 0.5, aw * 1.6, za - zb)))
            pad = pm.superellipse2d(aw * 0.75, D * 0.3, 3.0, 24)
            comps.append(pm.slab(pad, (x + sx * aw * 0.3, -D * 0.05, za + aw * 0.25), (1, 0, 0), (0, 1, 0),
                                 aw * 0.6, bevel=0.06))
    return pm.merge(comps)


def generate(rng: np.random.Generator) -> tuple[list[Part], dict]:
    W = float(rng.uniform(20, 40))
    D = float(rng.uniform(20, 40)) * 0.5 + W * 0.45  # depth loosely follows width
    D = float(np.clip(D, 20, 40))
    H = float(rng.uniform(55, 85))
    leg_frac = float(rng.uniform(0.2, 0.7))
    leg_type = LEG_TYPES[rng.integers(len(LEG_TYPES))]
    seat_type = SEAT_TYPES[rng.integers(len(SEAT_TYPES))]
    back_type = BACK_TYPES[rng.integers(len(BACK_TYPES))]
    has_arms = rng.random() < 0.7
    arm_type = ARM_TYPES[rng.integers(len(ARM_TYPES))] if has_arms else "none"
    e_seat = None if seat_type == "basic" else float(rng.uniform(2.5, 5.0))
    t_seat = float(rng.uniform(1.5, 5.0) if seat_type == "basic" else rng.uniform(3.0, 7.0))
    leg_h = leg_frac * H
    back_h = H - leg_h - t_seat
    tilt = float(rng.uniform(0.0, 0.3))
    p = dict(width=W, depth=D, height=H, leg_frac=leg_frac, leg_type=leg_type,
             seat_type=seat_type, back_type=back_type, arm_type=arm_type,
             seat_thickness=t_seat, seat_exponent=e_seat or 0.0, back_height=back_h, back_tilt=tilt)
    z_top = leg_h + t_seat
    parts = [
        Part("seat", *_seat(rng, seat_type, W, D, leg_h, t_seat, e_seat)),
        Part("back", *_back(rng, back_type, W, D, z_top, back_h, tilt, p)),
        Part("legs", *_legs(rng, leg_type, W, D, leg_h + EPS, e_seat, p)),
    ]
    if has_arms:
        h_arm = float(min(back_h * rng.uniform(0.3, 0.55), 18.0))
        p["arm_height"] = h_arm
        parts.append(Part("arms", *_arms(rng, arm_type, W, D, z_top, leg_h, h_arm, e_seat, p)))
    return parts, p
