"""Stage-by-stage timings (medians of repeated runs), for `python -m diverse_parts bench`."""
from __future__ import annotations

import statistics
import time
from typing import Callable

import numpy as np


def median_time(fn: Callable[[], object], repeats: int, warmup: int = 1) -> float:
    """Median wall time of ``fn()`` in seconds over ``repeats`` runs after ``warmup`` runs."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def torus_mesh(n_triangles: int, R: float = 0.7, r: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """A closed torus with about ``n_triangles`` triangles (ratio of rings 5:2)."""
    n_v = max(3, int(round((n_triangles / 5.0) ** 0.5)))
    n_u = max(3, int(round(n_triangles / (2 * n_v))))
    u = np.linspace(0, 2 * np.pi, n_u, endpoint=False)
    w = np.linspace(0, 2 * np.pi, n_v, endpoint=False)
    uu, ww = np.meshgrid(u, w, indexing="ij")
    verts = np.stack([(R + r * np.cos(ww)) * np.cos(uu), (R + r * np.cos(ww)) * np.sin(uu),
                      r * np.sin(ww)], -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n_u), np.arange(n_v), indexing="ij")
    a = i * n_v + j
    b = ((i + 1) % n_u) * n_v + j
    c = ((i + 1) % n_u) * n_v + (j + 1) % n_v
    d = i * n_v + (j + 1) % n_v
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3),
                            np.stack([a, c, d], -1).reshape(-1, 3)])
    return verts, faces.astype(np.int64)


def bench_voxelizer(n_triangles: int = 50_000, res: int = 64, repeats: int = 15) -> dict:
    from .voxelize import voxelize

    verts, faces = torus_mesh(n_triangles)
    seconds = median_time(lambda: voxelize(verts, faces, res, [-1.1] * 3, [1.1] * 3), repeats)
    return {"triangles": int(len(faces)), "resolution": res, "repeats": repeats,
            "median_s": seconds}
