"""Procedural airplanes: body (fuselage), wings, tail and optional engines.

Nose points to -Y, wings span X, Z up. Wings and tail surfaces are lofted airfoil sections; the
fuselage is a lofted tube with a rounded nose and an up-swept tail cone.
"""
from __future__ import annotations

import numpy as np

from . import primitives as pm
from ..shapes import Part

WING_TYPES = ("straight", "swept", "delta")
TAIL_TYPES = ("conventional", "t_tail", "v_tail")
MIN_THICKNESS = 0.035  # of the airplane's extent (span or length): 2.2 voxels at 64^3
ENGINE_LAYOUTS = ("under2", "under4", "rear2")
# label -> the generator parameter that names its part's type (weights_tools.part_types)
PART_TYPES = {"wings": "wing_type", "tail": "tail_type", "engines": "engine_layout"}
WING_MOUNTS = {"straight": "high", "swept": "low", "delta": "mid"}


class _Body:
    """Fuselage profile: radius and centre height as functions of y."""

    def __init__(self, rng, L: float):
        self.L = L
        self.R = L * rng.uniform(0.04, 0.07)
        self.h = rng.uniform(1.0, 1.2)  # cross-section height / width
        self.nose = L * rng.uniform(0.08, 0.18)
        self.tail = L * rng.uniform(0.22, 0.35)
        self.tail_r = rng.uniform(0.12, 0.3)
        self.upsweep = self.R * rng.uniform(0.2, 0.7)
        y0, y1 = -L / 2, L / 2
        s = np.linspace(0, 1, 7)[1:]
        yn = y0 + self.nose * (1 - (1 - s) ** 1.0)
        rn = self.R * np.sqrt(1 - (1 - s) ** 2)
        yt = y1 - self.tail + self.tail * np.linspace(0, 1, 7)
        rt = self.R * (1 - (1 - self.tail_r) * np.linspace(0, 1, 7) ** 1.3)
        self.ys = np.r_[y0, yn, yt]
        self.rs = np.r_[0.0, rn, rt]
        self.zs = np.r_[-0.2 * self.R, -0.2 * self.R * (1 - s), self.upsweep * np.linspace(0, 1, 7) ** 1.5]

    def r(self, y):
        return np.interp(y, self.ys, self.rs)

    def z(self, y):
        return np.interp(y, self.ys, self.zs)

    def mesh(self) -> pm.Mesh:
        c = pm.circle2d(18)
        rings = [np.c_[c[:, 0] * r, np.full(len(c), y), z + c[:, 1] * r * self.h]
                 for y, r, z in zip(self.ys[1:], self.rs[1:], self.zs[1:])]
        return pm.loft(rings, start=(0, self.ys[0], self.zs[0]))


def _lifting(left_tip, root, right_tip, chords, thick, min_thickness=0.0) -> pm.Mesh:
    """One closed surface from left tip through the root to the right tip (chord along +Y)."""
    secs = []
    for le, c in zip((left_tip, root, right_tip), chords):
        secs.append((le, c, (0, 1, 0), (0, 0, 1)))
    return pm.wing_panel(secs, thick=thick, n=10, min_thickness=min_thickness)


def generate(rng: np.random.Generator) -> tuple[list[Part], dict]:
    L = float(rng.uniform(30, 40))
    body = _Body(rng, L)
    R = body.R
    wing_type = WING_TYPES[rng.integers(3)]
    if wing_type == "straight":
        sweep, taper, c_root, b = rng.uniform(0, 8), rng.uniform(0.45, 1.0), rng.uniform(0.11, 0.18), rng.uniform(0.4, 0.6)
    elif wing_type == "swept":
        sweep, taper, c_root, b = rng.uniform(25, 40), rng.uniform(0.25, 0.45), rng.uniform(0.15, 0.24), rng.uniform(0.35, 0.55)
    else:
        sweep, taper, c_root, b = rng.uniform(45, 62), rng.uniform(0.04, 0.15), rng.uniform(0.35, 0.5), rng.uniform(0.2, 0.32)
    c_root *= L
    b *= L
    # Lifting surfaces at least ~2.2 voxels thick in the 64^3 shape grid: real airfoils are
    # thinner, but thinner parts vanish from the voxel grids the models learn from.
    t_min = MIN_THICKNESS * max(L, 2 * b)
    tan_sw = np.tan(np.radians(sweep))
    dihedral = float(rng.uniform(-3, 7))
    tan_dh = np.tan(np.radians(dihedral))
    rng.integers(3)  # was an independent mount; drawn still so that every later draw stays
    # Where the wing sits on the fuselage goes with its planform, as on real aircraft
    # (straight-wing turboprops and freighters high, swept airliners low, deltas mid). Drawn
    # independently, it was the one placement the rest of the shape could not tell: without
    # under-wing engines a placement head could only put every wing at mid height.
    mount = WING_MOUNTS[wing_type]
    z_m = {"low": -0.55, "mid": 0.0, "high": 0.55}[mount] * R * body.h
    if wing_type == "delta":
        y_le = L / 2 - body.tail * 0.5 - c_root
    else:
        y_le = -L / 2 + L * rng.uniform(0.45, 0.55) - c_root * 0.5
    t_w = float(rng.uniform(0.08, 0.13))
    tip_le = lambda sx: (sx * b, y_le + b * tan_sw, z_m + b * tan_dh)
    wings = _lifting(tip_le(-1), (0, y_le, z_m), tip_le(1), (c_root * taper, c_root, c_root * taper), t_w, t_min)

    # Tail: vertical fin (always except V-tail) plus horizontal stabilizer.
    tail_type = TAIL_TYPES[rng.integers(3)]
    cf = L * rng.uniform(0.12, 0.2)
    hf = L * rng.uniform(0.1, 0.17)
    sw_f = np.tan(np.radians(rng.uniform(25, 50)))
    tf = rng.uniform(0.4, 0.75)
    y_fin = L / 2 - cf * 1.02
    z_fin = body.z(y_fin + cf * 0.5)
    cs = L * rng.uniform(0.08, 0.14)
    bs = L * rng.uniform(0.12, 0.2)
    sw_s = np.tan(np.radians(rng.uniform(15, 40)))
    ts = rng.uniform(0.4, 0.7)
    comps = []
    if tail_type == "v_tail":
        g = np.radians(rng.uniform(30, 50))
        bv = bs * 1.1
        y_r = L / 2 - cs * 1.1
        z_r = body.z(y_r + cs * 0.5)
        secs = []
        for sx in (-1, 0, 1):
            le = (sx * bv * np.cos(g), y_r + abs(sx) * bv * sw_s, z_r + abs(sx) * bv * np.sin(g))
            tdir = (0, 0, 1) if sx == 0 else (-sx * np.sin(g), 0, np.cos(g))
            secs.append((le, cs * (ts if sx else 1.0), (0, 1, 0), tdir))
        comps.append(pm.wing_panel(secs, thick=0.1, min_thickness=t_min))
    else:
        fin = [((0, y_fin, z_fin), cf, (0, 1, 0), (1, 0, 0)),
               ((0, y_fin + hf * sw_f, z_fin + hf), cf * tf, (0, 1, 0), (1, 0, 0))]
        comps.append(pm.wing_panel(fin, thick=0.11, min_thickness=t_min))
        if tail_type == "conventional":
            y_s = L / 2 - cs * 1.05
            z_s = body.z(y_s + cs * 0.5)
        else:  # T-tail: stabilizer across the fin tip
            y_s = y_fin + hf * sw_f + cf * tf * 0.5 - cs * 0.5
            z_s = z_fin + hf - 0.03 * cf * tf
            bs *= 0.85
        comps.append(_lifting((-bs, y_s + bs * sw_s, z_s), (0, y_s, z_s), (bs, y_s + bs * sw_s, z_s),
                              (cs * ts, cs, cs * ts), 0.1, t_min))
    parts = [Part("body", *body.mesh()), Part("wings", *wings), Part("tail", *pm.merge(comps))]
    p = dict(length=L, body_radius=R, wing_type=wing_type, sweep=float(sweep), taper=float(taper),
             root_chord=float(c_root), half_span=float(b), dihedral=dihedral, mount=mount,
             tail_type=tail_type, fin_height=float(hf), stab_span=float(bs))

    has_eng = rng.random() < 0.75
    layout = "none"
    if has_eng:
        layout = ENGINE_LAYOUTS[rng.integers(3)]
        if layout == "rear2" and tail_type == "v_tail":
            layout = "under2"
        if wing_type == "delta" and layout == "under4":
            layout = "under2"
        rn = R * rng.uniform(0.35, 0.6)
        ln = L * rng.uniform(0.08, 0.14)
        c = pm.circle2d(14)
        prof = np.array([0.85, 1.0, 1.0, 0.75])
        at = np.array([0.0, 0.15, 0.7, 1.0])

        def nacelle(cx, cy_front, cz):
            rings = [np.c_[cx + c[:, 0] * rn * k, np.full(14, cy_front + a * ln), cz + c[:, 1] * rn * k]
                     for k, a in zip(prof, at)]
            return pm.loft(rings, start=(cx, cy_front + 0.08 * ln, cz))  # recessed intake

        eng = []
        if layout == "rear2":
            y_e = L / 2 - body.tail * rng.uniform(0.55, 0.9)
            for sx in (-1, 1):
                cx = sx * (body.r(y_e + ln / 2) + rn * 1.3)
                cz = body.z(y_e + ln / 2) + R * 0.25
                eng.append(nacelle(cx, y_e, cz))
                eng.append(pm.box((cx / 2, y_e + ln * 0.5, cz), (abs(cx), ln * 0.4, rn * 0.35)))
        else:
            fr = [rng.uniform(0.28, 0.4)] if layout == "under2" else [rng.uniform(0.25, 0.33), rng.uniform(0.55, 0.68)]
            for f in fr:
                for sx in (-1, 1):
                    x = sx * f * b
                    yw = y_le + abs(x) * tan_sw
                    zw = z_m + abs(x) * tan_dh
                    chord = c_root * (1 - (1 - taper) * abs(x) / b)
                    cz = zw - chord * t_w / 2 - rn * 1.25
                    y0 = yw - ln * rng.uniform(0.35, 0.6)
                    eng.append(nacelle(x, y0, cz))
                    eng.append(pm.box((x, y0 + ln * 0.55, (cz + zw) / 2), (rn * 0.3, ln * 0.5, zw - cz)))
        parts.append(Part("engines", *pm.merge(eng)))
        p["engine_radius"] = float(rn)
    p["engine_layout"] = layout
    return parts, p
