"""Closed, outward-oriented triangle-mesh primitives built with numpy.

Every function returns ``(verts [V,3] float64, faces [F,3] int64)`` for one or more closed,
consistently oriented components. Orientation is fixed at the end of each builder from the
signed volume, so callers can use any (even left-handed) frame without thinking about winding.
"""
from __future__ import annotations

import numpy as np

Mesh = tuple[np.ndarray, np.ndarray]


def signed_volume(verts: np.ndarray, faces: np.ndarray) -> float:
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def _orient(verts: np.ndarray, faces: np.ndarray) -> Mesh:
    # One closed component: flip all faces if the enclosed volume comes out negative.
    if signed_volume(verts, faces) < 0:
        faces = faces[:, ::-1]
    return np.asarray(verts, np.float64), np.ascontiguousarray(faces, dtype=np.int64)


def merge(meshes: list[Mesh]) -> Mesh:
    """Concatenate meshes (components stay separate)."""
    vs, fs, off = [], [], 0
    for v, f in meshes:
        vs.append(v)
        fs.append(f + off)
        off += len(v)
    return np.concatenate(vs), np.concatenate(fs)


def transform(mesh: Mesh, rot: np.ndarray | None = None, offset=(0.0, 0.0, 0.0),
              pivot=(0.0, 0.0, 0.0)) -> Mesh:
    """Rotate about ``pivot`` by ``rot`` then translate; keeps orientation for proper rotations."""
    v, f = mesh
    p = np.asarray(pivot, float)
    if rot is not None:
        v = (v - p) @ np.asarray(rot).T + p
    return v + np.asarray(offset, float), f


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def box(center, size) -> Mesh:
    """Axis-aligned box."""
    c, h = np.asarray(center, float), np.asarray(size, float) / 2
    corners = np.array([[x, y, z] for z in (-1, 1) for y in (-1, 1) for x in (-1, 1)], float)
    faces = np.array([[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
                      [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]])
    return _orient(c + corners * h, faces)


def loft(rings: list[np.ndarray], start=None, end=None) -> Mesh:
    """Closed tube through rings of equal vertex count (each ring a closed loop, [n,3]).

    Ends are closed by a fan to ``start``/``end`` (a point; a point off the ring plane gives a
    cone/nose, default the ring centroid gives a flat cap). Each ring must be star-shaped about
    its cap point for the fan to be valid.
    """
    rings = [np.asarray(r, float) for r in rings]
    n, m = len(rings[0]), len(rings)
    verts = np.concatenate(rings + [np.asarray(start if start is not None else rings[0].mean(0),
                                               float)[None],
                                    np.asarray(end if end is not None else rings[-1].mean(0),
                                               float)[None]])
    i = np.arange(n)
    j = (i + 1) % n
    faces = []
    for k in range(m - 1):
        a, b = k * n + i, (k + 1) * n + i
        a2, b2 = k * n + j, (k + 1) * n + j
        faces.append(np.stack([a, a2, b2], 1))
        faces.append(np.stack([a, b2, b], 1))
    s_idx, e_idx = m * n, m * n + 1
    faces.append(np.stack([np.full(n, s_idx), j, i], 1))
    faces.append(np.stack([np.full(n, e_idx), (m - 1) * n + i, (m - 1) * n + j], 1))
    return _orient(verts, np.concatenate(faces))


def _frame(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors perpendicular to ``axis`` (and to each other)."""
    a = axis / np.linalg.norm(axis)
    ref = np.array([0.0, 0.0, 1.0]) if abs(a[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(a, ref)
    u /= np.linalg.norm(u)
    return u, np.cross(a, u)


def circle2d(n: int) -> np.ndarray:
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([np.cos(t), np.sin(t)], 1)


def cylinder(p0, p1, r0: float, r1: float | None = None, n: int = 16) -> Mesh:
    """(Tapered) cylinder between two points, with flat caps."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    r1 = r0 if r1 is None else r1
    u, w = _frame(p1 - p0)
    c = circle2d(n)
    ring = c[:, :1] * u + c[:, 1:] * w
    return loft([p0 + r0 * ring, p1 + r1 * ring])


def sweep_tube(path: np.ndarray, radius, n: int = 12) -> Mesh:
    """Round tube along a polyline ``path`` [k,3] (radius scalar or per point), flat caps."""
    path = np.asarray(path, float)
    r = np.broadcast_to(np.asarray(radius, float), (len(path),))
    tang = np.gradient(path, axis=0)
    u_prev = None
    c = circle2d(n)
    rings = []
    for p, t, rr in zip(path, tang, r):
        t = t / np.linalg.norm(t)
        if u_prev is None:
            u, _ = _frame(t)
        else:  # parallel transport keeps rings from twisting
            u = u_prev - t * (u_prev @ t)
            u /= np.linalg.norm(u)
        w = np.cross(t, u)
        u_prev = u
        rings.append(p + rr * (c[:, :1] * u + c[:, 1:] * w))
    return loft(rings)


def superellipse2d(a: float, b: float, e: float = 4.0, n: int = 32) -> np.ndarray:
    """Closed outline |x/a|^e + |y/b|^e = 1 (e=2 ellipse, large e -> rounded rectangle)."""
    t = np.linspace(0, 2 * np.pi, n, endpoint=False) + np.pi / n
    c, s = np.cos(t), np.sin(t)
    return np.stack([a * np.sign(c) * np.abs(c) ** (2 / e), b * np.sign(s) * np.abs(s) ** (2 / e)], 1)


def plane_points(pts2d: np.ndarray, origin, u, v) -> np.ndarray:
    """Map 2-D points into the 3-D plane origin + x u + y v."""
    return np.asarray(origin, float) + pts2d[:, :1] * np.asarray(u, float) + pts2d[:, 1:] * np.asarray(v, float)


def slab(outline2d: np.ndarray, origin, u, v, thickness: float, centre2d=(0.0, 0.0),
         bevel: float = 0.0) -> Mesh:
    """Extrude a star-shaped 2-D outline (about ``centre2d``) along u x v by ``thickness``.

    The slab is centred on the plane; ``bevel`` > 0 shrinks the two faces' outlines by that
    fraction (towards the centre) so the edges look rounded.
    """
    u, v = np.asarray(u, float), np.asarray(v, float)
    w = np.cross(u, v)
    w /= np.linalg.norm(w)
    cen = np.asarray(centre2d, float)
    o = np.asarray(origin, float)
    h = thickness / 2
    if bevel > 0:
        inner = cen + (outline2d - cen) * (1 - bevel)
        layers = [(inner, -h), (outline2d, -h * 0.55), (outline2d, h * 0.55), (inner, h)]
    else:
        layers = [(outline2d, -h), (outline2d, h)]
    rings = [plane_points(p, o + w * z, u, v) for p, z in layers]
    c3 = plane_points(cen[None], o, u, v)[0]
    return loft(rings, start=c3 - w * h, end=c3 + w * h)


def polar_union_outline(ellipses: list[tuple], n: int = 96, centre=(0.0, 0.0),
                        smooth: int = 2) -> np.ndarray:
    """Outline of a union of ellipses that all contain ``centre``, sampled by angle.

    Each ellipse is (cx, cy, a, b, angle). Because every ellipse contains the centre, the union is
    star-shaped about it: r(theta) = max over ellipses of the ray exit distance. A circular
    moving average of r(theta) softens the corners and keeps the outline star-shaped.
    """
    cen = np.asarray(centre, float)
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    d = np.stack([np.cos(t), np.sin(t)], 1)
    r = np.zeros(n)
    for cx, cy, a, b, ang in ellipses:
        ca, sa = np.cos(ang), np.sin(ang)
        rot = np.array([[ca, sa], [-sa, ca]])  # world -> ellipse frame
        p = rot @ (cen - np.array([cx, cy]))
        dd = d @ rot.T
        # Solve |(p + s dd) / (a, b)|^2 = 1 for the positive root s.
        A = (dd[:, 0] / a) ** 2 + (dd[:, 1] / b) ** 2
        B = 2 * (p[0] * dd[:, 0] / a ** 2 + p[1] * dd[:, 1] / b ** 2)
        C = (p[0] / a) ** 2 + (p[1] / b) ** 2 - 1
        if C >= 0:
            raise ValueError("ellipse does not contain the outline centre")
        s = (-B + np.sqrt(B * B - 4 * A * C)) / (2 * A)
        r = np.maximum(r, s)
    for _ in range(smooth):
        r = (np.roll(r, 1) + 2 * r + np.roll(r, -1)) / 4
    return cen + d * r[:, None]


def airfoil2d(chord: float, thick: float, n: int = 10) -> np.ndarray:
    """Convex symmetric airfoil-ish loop (NACA 4-digit thickness), leading edge at x=0, x->+chord.

    2n+1 points; (nearly) convex, so a point at 30% chord serves as fan centre.
    """
    beta = np.linspace(0, np.pi, n + 1)[1:]
    x = 0.5 * (1 - np.cos(beta))
    yt = 5 * thick * (0.2969 * np.sqrt(x) - 0.126 * x - 0.3516 * x ** 2 + 0.2843 * x ** 3
                      - 0.1036 * x ** 4)
    yt = np.maximum(yt, thick * 0.08)  # keep a finite trailing edge: no zero-area triangles
    upper = np.stack([x, yt], 1)[::-1]  # trailing edge -> leading edge
    lower = np.stack([x, -yt], 1)        # leading edge -> trailing edge
    return np.concatenate([upper, [[0.0, 0.0]], lower]) * chord


def wing_panel(sections: list[tuple], thick: float = 0.1, n: int = 10,
               min_thickness: float = 0.0) -> Mesh:
    """Loft airfoil sections into a closed lifting surface.

    ``sections``: list of (le_point [3], chord, chord_dir [3], thick_dir [3]); the airfoil at each
    section starts at le_point and runs along chord_dir, with thickness along thick_dir.
    ``thick`` is relative to the chord; ``min_thickness`` (absolute) thickens small sections.
    """
    rings = []
    for le, chord, cdir, tdir in sections:
        foil = airfoil2d(1.0, max(thick, min_thickness / max(chord, 1e-9)), n)
        rings.append(plane_points(foil * chord, le, cdir, tdir))
    # The fan centre at 30% chord lies inside the convex foil.
    c0 = np.asarray(sections[0][0], float) + 0.3 * sections[0][1] * np.asarray(sections[0][2], float)
    c1 = np.asarray(sections[-1][0], float) + 0.3 * sections[-1][1] * np.asarray(sections[-1][2], float)
    return loft(rings, start=c0, end=c1)
