"""Small analytic test meshes (closed, outward-facing), built with numpy only."""
from __future__ import annotations

import numpy as np


def cube(center=(0.0, 0.0, 0.0), size=1.0) -> tuple[np.ndarray, np.ndarray]:
    h = size / 2.0
    v = np.array([[x, y, z] for x in (-h, h) for y in (-h, h) for z in (-h, h)]) + center
    # Each face as two triangles, counter-clockwise seen from outside.
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    f = []
    for a, b, c, d in quads:
        f += [(a, b, c), (a, c, d)]
    return v.astype(np.float64), np.array(f, dtype=np.int64)


def uv_sphere(radius=1.0, n_lon=96, n_lat=48) -> tuple[np.ndarray, np.ndarray]:
    lat = np.linspace(0, np.pi, n_lat + 1)[1:-1]
    lon = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    ring = np.stack([np.outer(np.sin(lat), np.cos(lon)), np.outer(np.sin(lat), np.sin(lon)),
                     np.repeat(np.cos(lat)[:, None], n_lon, 1)], -1).reshape(-1, 3)
    v = np.vstack([[0, 0, 1], ring, [0, 0, -1]]) * radius
    f = []
    south = len(v) - 1
    for j in range(n_lon):
        jn = (j + 1) % n_lon
        f.append((0, 1 + j, 1 + jn))
        for i in range(n_lat - 2):
            a, b = 1 + i * n_lon + j, 1 + i * n_lon + jn
            c, d = a + n_lon, b + n_lon
            f += [(a, c, d), (a, d, b)]
        base = 1 + (n_lat - 2) * n_lon
        f.append((base + j, south, base + jn))
    return v, np.array(f, dtype=np.int64)


def torus(R=0.7, r=0.3, n_u=128, n_v=48) -> tuple[np.ndarray, np.ndarray]:
    u = np.linspace(0, 2 * np.pi, n_u, endpoint=False)
    w = np.linspace(0, 2 * np.pi, n_v, endpoint=False)
    uu, ww = np.meshgrid(u, w, indexing="ij")
    v = np.stack([(R + r * np.cos(ww)) * np.cos(uu), (R + r * np.cos(ww)) * np.sin(uu),
                  r * np.sin(ww)], -1).reshape(-1, 3)
    f = []
    for i in range(n_u):
        for j in range(n_v):
            a = i * n_v + j
            b = ((i + 1) % n_u) * n_v + j
            c = ((i + 1) % n_u) * n_v + (j + 1) % n_v
            d = i * n_v + (j + 1) % n_v
            f += [(a, b, c), (a, c, d)]
    return v, np.array(f, dtype=np.int64)
