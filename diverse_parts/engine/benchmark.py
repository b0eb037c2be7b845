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


# The paper's GPU figures (RTX 2080 Ti), from docs/reference notes: one round of 4 suggestions.
PAPER_GPU_SECONDS = {"cimle": 13.0, "cddpm": 38.0, "mdn": None, "cgan": None}
PAPER_GPU_LATENTS = {"mdn": 0.73, "cgan": 0.083, "cimle": 0.069, "cddpm": 25.0}


def bench_suggest(category: str = "chair", n: int = 4, resolution: int = 64, repeats: int = 5,
                  models: list[str] | None = None, weights_dir: str | None = None) -> dict:
    """Median end-to-end and per-stage seconds of ``Session.suggest`` for each PSN.

    The assembly is one initial part sampled from the category's latent prior (seed 0), given
    in world coordinates without a frame, so every run also estimates the frame.
    """
    import resource
    import torch

    from .assembly import Assembly, AssemblyError, PartMesh
    from .session import Session

    session = Session(category, weights_dir=weights_dir)
    start = session.initial_parts(1, seed=0, label=session.labels[0])[0]
    kinds = models or session.psn_kinds
    out: dict = {"n": n, "resolution": resolution, "threads": torch.get_num_threads(),
                 "category": category, "repeats": repeats, "models": {}}
    for kind in kinds:
        runs = []

        def once() -> None:
            asm = Assembly([PartMesh(start.verts, start.faces)])
            t0 = time.perf_counter()
            rnd = session.suggest(asm, n=n, model=kind, seed=1, resolution=resolution)
            runs.append((time.perf_counter() - t0, rnd.timings))

        try:
            once()  # warm-up (first-call allocations, lazy inits)
        except AssemblyError as exc:  # e.g. a collapsed cGAN: reported, not timed
            out["models"][kind] = {"error": str(exc)}
            continue
        runs.clear()
        for _ in range(repeats):
            once()
        stages = sorted({k for _, t in runs for k in t})
        out["models"][kind] = {
            "end_to_end_s": statistics.median(r[0] for r in runs),
            "stages_s": {k: statistics.median(t.get(k, 0.0) for _, t in runs) for k in stages},
        }
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return out
