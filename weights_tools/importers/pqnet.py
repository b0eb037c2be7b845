"""PQ-NET / PartNet HDF5 -> our dataset format, straight from their voxels.

Their arrays are indexed ``[up, width, depth]`` with the chair's back at low depth (PartNet is
ShapeNet's Y-up, front +Z), verified by rendering the fixtures (docs in the report). Ours are
``[x, y, z]`` with Z up and the front at -Y, so ``ours[i, j, k] = theirs[k, i, R-1-j]``.
Their shape grid is already centred on the shape (with ~5 voxels of padding): we keep it as the
shape frame box rather than resampling (resampling a 64^3 mask would alias thin legs), so the
shape's longest side is ~0.85 instead of 1 (recorded in meta.json as ``shape_frame``).
Their part box is ``size.max()`` voxels wide (= ``scales * 64``), centred at ``translations``
(voxel indices), so ``s = scales`` and ``t = (index + 0.5) / R - 0.5`` after the axis change.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from diverse_parts.engine.meshing import MeshingError, grid_to_mesh

from ..dataset import (SURFACE_POINTS, DatasetSummary, PartRecord, ShapeRecord, ShapeSkipped,
                       _rng, occupancy_samples, surface_samples, write_dataset)

LABELS = ["part"]  # PartNet fine-grained parts carry no semantic names in this format


def to_ours(grid: np.ndarray) -> np.ndarray:
    """Their ``[up, width, depth]`` grid -> ours ``[x, y, z]`` (Z up, back at +Y)."""
    return np.ascontiguousarray(np.asarray(grid).transpose(1, 2, 0)[:, ::-1, :])


def index_to_ours(idx: np.ndarray, res: int) -> np.ndarray:
    """Their (fractional) voxel indices [..., 3] -> our voxel indices [..., 3]."""
    idx = np.asarray(idx, np.float64)
    return np.stack([idx[..., 1], res - 1 - idx[..., 2], idx[..., 0]], axis=-1)


def read_pqnet(path: Path, samples: int, seed: int, index: int) -> ShapeRecord:
    import h5py

    try:
        with h5py.File(path, "r") as f:
            n = int(f.attrs["n_parts"])
            pgs = f["parts_voxel_scaled64"][:]
            scales = f["scales"][:].reshape(-1)
            trans = f["translations"][:].reshape(-1, 3)
            shape_vox = f["shape_voxel64"][:]
    except (OSError, KeyError, ValueError) as e:
        raise ShapeSkipped(f"{path}: not a readable PQ-NET HDF5 file ({e})") from None
    res = shape_vox.shape[0]
    if len(pgs) != n or len(scales) != n or len(trans) != n or shape_vox.shape != (res,) * 3:
        raise ShapeSkipped(f"{path}: n_parts={n} disagrees with its arrays")
    if n < 2:
        raise ShapeSkipped(f"{path}: has {n} part(s); at least 2 are needed")
    shape_vox = to_ours(shape_vox)
    t_all = (index_to_ours(trans, res) + 0.5) / res - 0.5
    parts = []
    for i in range(n):
        part_grid = to_ours(pgs[i]).astype(bool)
        placed = shape_vox == i + 1
        if not part_grid.any() or not placed.any():
            raise ShapeSkipped(f"{path}: part {i} is empty")
        try:
            verts, faces = grid_to_mesh(placed, -0.5, 0.5)
        except MeshingError as e:
            raise ShapeSkipped(f"{path}: part {i}: {e}") from None
        pts, occ = occupancy_samples(part_grid, samples, _rng(seed, index, i, 1))
        parts.append(PartRecord(0, float(scales[i]), t_all[i], part_grid, placed, pts, occ,
                                verts, faces))
    surf = surface_samples([(p.verts, p.faces) for p in parts], SURFACE_POINTS,
                           _rng(seed, index, 0, 2))
    return ShapeRecord(path.stem, parts, surf)


def import_pqnet(src: str | Path, out_dir: str | Path, category: str = "chair",
                 resolution: int = 64, samples: int = 8192, seed: int = 0,
                 progress: bool = True) -> DatasetSummary:
    from tqdm import tqdm

    t0 = time.perf_counter()
    files = sorted(Path(src).glob("*.h5"), key=lambda p: (len(p.stem), p.stem))
    warn: list[str] = [] if files else [f"{src}: no *.h5 files"]
    records = []
    for i, f in enumerate(tqdm(files, desc="import pqnet", disable=not progress,
                               file=sys.stderr)):
        try:
            rec = read_pqnet(f, samples, seed, i)
        except ShapeSkipped as e:
            warn.append(f"skipped {e}")
            continue
        if rec.parts[0].part_grid.shape[0] != resolution:
            warn.append(f"skipped {f}: its grids are {rec.parts[0].part_grid.shape[0]}^3, "
                        f"not {resolution}^3")
            continue
        records.append(rec)
    return write_dataset(records, category, LABELS, out_dir, resolution, samples, seed,
                         f"pqnet:{src}", warn, t0,
                         extra_meta={"shape_frame": "pqnet grid box (shape centred, "
                                                   "not rescaled to longest side 1)"})
