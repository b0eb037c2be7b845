"""Part datasets on disk: preprocessing labelled shapes into the format of docs/CONVENTIONS.md,
and loading it back (`load_dataset`).

Per part we store the normalised part grid, the part placed in the shape grid, the placement
(s, t) with ``x_shape = s * q_part + t``, occupancy samples in the part frame with exact labels
(voxel centres of a finer grid), and the part mesh in the shape frame. Per shape we store its
name, its part range and 2048 surface points.
"""
from __future__ import annotations

import hashlib
import json
import sys
import time
import zipfile
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from diverse_parts.engine.spread import surface_samples
from diverse_parts.engine.voxelize import VoxelizeError, voxelize

from .disjoint import PartSwallowed, disjoint_parts
from .shapes import LABELS, Shape

SURFACE_POINTS = 2048
FINE_RESOLUTION = 128  # occupancy labels come from this grid's voxel centres (exact labels)
FORMAT_VERSION = 2  # 2: adds fractions.npz (format 1 directories still load)
_FILES = ("parts.npz", "shapes.npz", "meshes.npz", "fractions.npz")


class DatasetError(RuntimeError):
    """A dataset directory is missing, incomplete or corrupt; the message names the file."""


class ShapeSkipped(ValueError):
    """This shape cannot go into the dataset; the message says why (the import goes on)."""


@dataclass
class PartRecord:
    label: int
    scale: float
    translation: np.ndarray  # [3] shape frame
    part_grid: np.ndarray  # bool [R, R, R]
    placed_grid: np.ndarray  # bool [R, R, R]
    sample_points: np.ndarray  # [K, 3] part frame
    sample_occ: np.ndarray  # [K] 0/1
    verts: np.ndarray  # [V, 3] shape frame
    faces: np.ndarray  # [F, 3]
    # uint8 [R, R, R]: how many of the 2x2x2 sub-voxel centres (the 2R grid) lie inside, 0..8.
    # A binary grid only knows each face to half a voxel; resampling these fractions with
    # (s, t) reproduces the placed grid far better (chairs: mean part IoU 0.85 -> 0.91).
    part_fraction: np.ndarray | None = None


@dataclass
class ShapeRecord:
    name: str
    parts: list[PartRecord]
    surface_points: np.ndarray  # [2048, 3] shape frame


@dataclass
class DatasetSummary:
    out_dir: Path
    category: str
    labels: list[str]
    n_shapes: int
    n_parts: int
    label_counts: dict[str, int]
    part_count_histogram: dict[str, int]
    split_sizes: dict[str, int]
    hash: str
    seconds: float
    warnings: list[str] = field(default_factory=list)

    def report(self) -> str:
        lines = [f"dataset {self.out_dir}: {self.n_shapes} shapes, {self.n_parts} parts "
                 f"({self.category}), train {self.split_sizes['train']} / test "
                 f"{self.split_sizes['test']}, {self.seconds:.1f} s",
                 "parts per label: " + ", ".join(f"{k} {v}" for k, v in self.label_counts.items()),
                 "shapes by part count: " + ", ".join(
                     f"{k} parts: {v}" for k, v in self.part_count_histogram.items())]
        if self.warnings:
            lines.append(f"{len(self.warnings)} warning(s):")
            lines += [f"  - {w}" for w in self.warnings]
        return "\n".join(lines)


# ----------------------------------------------------------------------------- preprocessing

def label_set(category: str, shapes: Sequence[Shape] = ()) -> list[str]:
    """The category's fixed label order, or for other categories the labels in first-seen order."""
    if category in LABELS:
        return list(LABELS[category])
    seen: dict[str, None] = {}
    for s in shapes:
        for p in s.parts:
            seen.setdefault(p.label, None)
    return list(seen)


def _rng(seed: int, *keys: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), *map(int, keys)]))


def _dilate3(g: np.ndarray, outside: bool = False) -> np.ndarray:
    """3x3x3 binary dilation as three separable 1-D passes (much faster than scipy.ndimage for
    bool grids); ``outside`` is the value assumed beyond the grid border."""
    out = g.copy()
    for ax in range(3):
        cur = out.copy()
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[ax], hi[ax] = slice(0, -1), slice(1, None)
        out[tuple(lo)] |= cur[tuple(hi)]
        out[tuple(hi)] |= cur[tuple(lo)]
        if outside:
            edge0 = [slice(None)] * 3
            edge1 = [slice(None)] * 3
            edge0[ax], edge1[ax] = 0, -1
            out[tuple(edge0)] = True
            out[tuple(edge1)] = True
    return out


def occupancy_samples(fine: np.ndarray, count: int, rng: np.random.Generator
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Half near the surface, half uniform, at exact voxel centres of ``fine`` over [-0.5, 0.5]^3.

    Near-surface voxels are those whose 3x3x3 neighbourhood holds both inside and outside, so
    every sample's label is the fine grid's value at that very point (no jitter, exact labels).
    """
    res = fine.shape[0]
    band = _dilate3(fine) & _dilate3(~fine, outside=True)
    near = np.flatnonzero(band)
    n_near = count // 2
    pick = rng.choice(near, n_near, replace=len(near) < n_near)
    uni = rng.integers(0, res ** 3, count - n_near)
    idx = np.concatenate([pick, uni])
    ijk = np.stack(np.unravel_index(idx, fine.shape), axis=1)
    pts = (ijk + 0.5) / res - 0.5
    return pts, fine.reshape(-1)[idx].astype(np.uint8)


def subvoxel_counts(fine: np.ndarray) -> np.ndarray:
    """bool [2R]^3 -> uint8 [R]^3: inside sub-voxels per voxel (0..8)."""
    r = fine.shape[0] // 2
    return fine.reshape(r, 2, r, 2, r, 2).sum((1, 3, 5), dtype=np.uint8)


def process_shape(shape: Shape, labels: Sequence[str], resolution: int, samples: int,
                  seed: int, index: int, warn: list[str], disjoint: bool = False) -> ShapeRecord:
    """One Shape -> ShapeRecord in our frames; raises ShapeSkipped with a reason.
    ``disjoint``: cut each part out of the parts whose labels come before its own
    (``weights_tools.disjoint``), so that no two parts share a voxel, as in the paper's data."""
    if len(shape.parts) < 2:
        raise ShapeSkipped(f"shape {shape.name!r}: has {len(shape.parts)} part(s); at least 2 "
                           "are needed (the model learns part pairs)")
    label_index = {l: i for i, l in enumerate(labels)}
    for p in shape.parts:
        if p.label not in label_index:
            raise ShapeSkipped(f"shape {shape.name!r}: part label {p.label!r} is not one of "
                               f"{list(labels)}")
        if len(p.verts) == 0 or len(p.faces) == 0:
            raise ShapeSkipped(f"shape {shape.name!r}: part {p.label!r} has no geometry")
    all_v = np.concatenate([np.asarray(p.verts, np.float64) for p in shape.parts])
    if not np.isfinite(all_v).all():
        raise ShapeSkipped(f"shape {shape.name!r}: has NaN/inf vertices")
    lo, hi = all_v.min(0), all_v.max(0)
    extent = float((hi - lo).max())
    if extent <= 0:
        raise ShapeSkipped(f"shape {shape.name!r}: has zero size")
    centre = (lo + hi) / 2
    meshes = [((np.asarray(p.verts, np.float64) - centre) / extent,  # shape frame
               np.asarray(p.faces, np.int64)) for p in shape.parts]
    if disjoint:
        try:
            meshes = disjoint_parts(meshes, [label_index[p.label] for p in shape.parts],
                                    FINE_RESOLUTION)
        except PartSwallowed as e:
            raise ShapeSkipped(f"shape {shape.name!r}: {e}") from None
    parts: list[PartRecord] = []
    for j, (p, (x, faces)) in enumerate(zip(shape.parts, meshes)):
        plo, phi = x.min(0), x.max(0)
        s = float((phi - plo).max())
        t = (plo + phi) / 2
        what = f"shape {shape.name!r}: part {j} ({p.label!r})"
        if s <= 1e-9:
            raise ShapeSkipped(f"{what} has zero size")
        q = (x - t) / s
        try:
            part_grid = voxelize(q, faces, resolution, -0.5, 0.5)
            fine = voxelize(q, faces, FINE_RESOLUTION, -0.5, 0.5)
        except VoxelizeError as e:
            raise ShapeSkipped(f"{what}: its normalised grid is empty or invalid ({e})") from None
        fine2 = fine if FINE_RESOLUTION == 2 * resolution else voxelize(
            q, faces, 2 * resolution, -0.5, 0.5)
        fraction = subvoxel_counts(fine2)
        placed = voxelize(x, faces, resolution, -0.5, 0.5, allow_empty=True)
        if not placed.any():
            # Legitimate for parts thinner than a shape voxel; the part grid still holds it.
            warn.append(f"{what}: vanishes in the {resolution}^3 shape grid (thinner than a "
                        "voxel); kept, its placed grid is empty")
        pts, occ = occupancy_samples(fine, samples, _rng(seed, index, j, 1))
        parts.append(PartRecord(label_index[p.label], s, t, part_grid, placed, pts, occ, x, faces,
                                fraction))
    surf = surface_samples([(pr.verts, pr.faces) for pr in parts], SURFACE_POINTS,
                           _rng(seed, index, 0, 2))
    return ShapeRecord(shape.name, parts, surf)


def preprocess(shapes: Iterable[Shape], category: str, out_dir: str | Path, resolution: int = 64,
               samples: int = 8192, seed: int = 0, source: str = "procedural",
               progress: bool = True, labels: Sequence[str] | None = None,
               warnings: Sequence[str] = (), disjoint: bool = False) -> DatasetSummary:
    """Labelled shapes -> dataset directory (CONVENTIONS.md). Bad shapes are skipped with a
    warning naming them; the summary lists the warnings (also printed). ``disjoint``: no two
    parts share a voxel (``process_shape``); recorded as "disjoint" in meta.json."""
    from tqdm import tqdm

    t0 = time.perf_counter()
    shapes = list(shapes)
    labels = list(labels) if labels is not None else label_set(category, shapes)
    warn: list[str] = list(warnings)
    records: list[ShapeRecord] = []
    for i, shape in enumerate(tqdm(shapes, desc=f"preprocess {category}", unit="shape",
                                   disable=not progress, file=sys.stderr)):
        try:
            records.append(process_shape(shape, labels, resolution, samples, seed, i, warn,
                                         disjoint))
        except ShapeSkipped as e:
            warn.append(f"skipped {e}")
    return write_dataset(records, category, labels, out_dir, resolution, samples, seed, source,
                         warn, t0, extra_meta={"disjoint": True} if disjoint else None)


# ----------------------------------------------------------------------------- writing

def _split(n: int, seed: int) -> tuple[list[int], list[int]]:
    """Seeded 4:1 train/test split by shape index."""
    perm = _rng(seed, 7).permutation(n)
    n_test = int(round(n / 5))
    return sorted(map(int, perm[n_test:])), sorted(map(int, perm[:n_test]))


def content_hash(out_dir: str | Path) -> str:
    """sha256 of the dataset's arrays (file, array name, dtype, shape, bytes, in order), not of
    the .npz files: those are zips that store the time they were written, so regenerating the
    same data (same generator, same seed) gave another file hash."""
    h = hashlib.sha256()
    for name in _FILES:
        with np.load(Path(out_dir) / name, allow_pickle=False) as z:
            for key in sorted(z.files):
                a = np.ascontiguousarray(z[key])
                h.update(f"{name}/{key}:{a.dtype.str}:{a.shape}".encode())
                h.update(a.tobytes())
    return h.hexdigest()


def write_dataset(records: Sequence[ShapeRecord], category: str, labels: Sequence[str],
                  out_dir: str | Path, resolution: int, samples: int, seed: int, source: str,
                  warnings: list[str], t0: float | None = None,
                  extra_meta: dict | None = None) -> DatasetSummary:
    t0 = time.perf_counter() if t0 is None else t0
    if not records:
        raise DatasetError(f"no usable shapes for {out_dir}: " + "; ".join(warnings[-5:]))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    parts = [p for r in records for p in r.parts]
    ptr = np.cumsum([0] + [len(r.parts) for r in records]).astype(np.int32)
    shape_index = np.repeat(np.arange(len(records), dtype=np.int32), np.diff(ptr))
    pack = lambda g: np.packbits(g.reshape(-1))  # noqa: E731
    # Grids compress ~20x (mostly empty); zip entries carry a fixed date, so files are
    # byte-identical for identical inputs.
    np.savez_compressed(
        out / "parts.npz", shape_index=shape_index,
        label=np.array([p.label for p in parts], np.int16),
        scale=np.array([p.scale for p in parts], np.float32),
        translation=np.array([p.translation for p in parts], np.float32).reshape(-1, 3),
        part_grid=np.stack([pack(p.part_grid) for p in parts]),
        placed_grid=np.stack([pack(p.placed_grid) for p in parts]),
        sample_points=np.stack([p.sample_points for p in parts]).astype(np.float16),
        sample_occ=np.stack([p.sample_occ for p in parts]).astype(np.uint8))
    np.savez_compressed(out / "shapes.npz", name=np.array([r.name for r in records], dtype=str),
                        part_ptr=ptr,
                        surface_points=np.stack([r.surface_points for r in records])
                        .astype(np.float32))
    frac = [p.part_fraction if p.part_fraction is not None
            else p.part_grid.astype(np.uint8) * 8 for p in parts]
    np.savez_compressed(out / "fractions.npz",
                        part_fraction=np.stack([f.reshape(-1) for f in frac]).astype(np.uint8))
    vptr = np.cumsum([0] + [len(p.verts) for p in parts]).astype(np.int64)
    fptr = np.cumsum([0] + [len(p.faces) for p in parts]).astype(np.int64)
    np.savez_compressed(out / "meshes.npz",
                        verts=np.concatenate([p.verts for p in parts]).astype(np.float32),
                        faces=np.concatenate([p.faces for p in parts]).astype(np.int32),
                        vert_ptr=vptr, face_ptr=fptr)
    train, test = _split(len(records), seed)
    lc = Counter(labels[p.label] for p in parts)
    label_counts = {l: int(lc.get(l, 0)) for l in labels}
    hist = Counter(len(r.parts) for r in records)
    histogram = {str(k): int(hist[k]) for k in sorted(hist)}
    digest = content_hash(out)
    meta = {"format_version": FORMAT_VERSION, "category": category, "labels": list(labels),
            "resolution": int(resolution), "samples_per_part": int(samples),
            "surface_points": SURFACE_POINTS, "fine_resolution": FINE_RESOLUTION,
            "seed": int(seed), "source": source, "n_shapes": len(records),
            "n_parts": len(parts), "split": {"train": train, "test": test},
            "label_counts": label_counts, "part_count_histogram": histogram,
            "hash": digest, "files": list(_FILES), "warnings": list(warnings)}
    meta.update(extra_meta or {})
    (out / "meta.json").write_text(json.dumps(meta, indent=1) + "\n")
    summary = DatasetSummary(out, category, list(labels), len(records), len(parts), label_counts,
                             histogram, {"train": len(train), "test": len(test)}, digest,
                             time.perf_counter() - t0, list(warnings))
    for w in warnings:
        print(f"warning: {w}", file=sys.stderr)
    return summary


# ----------------------------------------------------------------------------- loading

def _load_npz(path: Path, keys: Sequence[str]) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise DatasetError(f"dataset file missing: {path}")
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in keys if k not in z.files]
            if missing:
                raise DatasetError(f"{path}: missing arrays {missing}")
            return {k: z[k] for k in keys}
    except DatasetError:
        raise
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as e:
        raise DatasetError(f"{path}: corrupt or unreadable ({e})") from None


class Dataset:
    """A dataset directory loaded once into memory (grids stay bit-packed until asked for)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        mpath = self.path / "meta.json"
        if not mpath.is_file():
            raise DatasetError(f"dataset file missing: {mpath}")
        try:
            self.meta: dict = json.loads(mpath.read_text())
            self.labels: list[str] = list(self.meta["labels"])
            self.resolution: int = int(self.meta["resolution"])
            self.category: str = self.meta["category"]
            self.train_shapes = np.asarray(self.meta["split"]["train"], np.int64)
            self.test_shapes = np.asarray(self.meta["split"]["test"], np.int64)
        except (ValueError, KeyError, TypeError) as e:
            raise DatasetError(f"{mpath}: corrupt meta.json ({e!r})") from None
        p = _load_npz(self.path / "parts.npz", ["shape_index", "label", "scale", "translation",
                                                 "part_grid", "placed_grid", "sample_points",
                                                 "sample_occ"])
        s = _load_npz(self.path / "shapes.npz", ["name", "part_ptr", "surface_points"])
        m = _load_npz(self.path / "meshes.npz", ["verts", "faces", "vert_ptr", "face_ptr"])
        self.shape_index, self.label = p["shape_index"], p["label"]
        self.scale, self.translation = p["scale"], p["translation"]
        self._part_packed, self._placed_packed = p["part_grid"], p["placed_grid"]
        self.sample_points, self.sample_occ = p["sample_points"], p["sample_occ"]
        self.names = [str(n) for n in s["name"]]
        self.part_ptr, self.surface_points = s["part_ptr"], s["surface_points"]
        self._mesh = m
        n_parts, n_shapes = len(self.label), len(self.names)
        nbytes = (self.resolution ** 3 + 7) // 8
        ok = (self.part_ptr.shape == (n_shapes + 1,) and int(self.part_ptr[-1]) == n_parts
              and self._part_packed.shape == (n_parts, nbytes)
              and self._placed_packed.shape == (n_parts, nbytes)
              and len(m["vert_ptr"]) == n_parts + 1 and len(m["face_ptr"]) == n_parts + 1
              and len(self.shape_index) == n_parts)
        if not ok:
            raise DatasetError(f"{self.path}: parts.npz, shapes.npz and meshes.npz disagree on "
                               "the number of parts/shapes (mixed or truncated files?)")
        self._cache: dict[str, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self.names)

    @property
    def n_parts(self) -> int:
        return len(self.label)

    def _unpack(self, key: str, packed: np.ndarray, idx) -> np.ndarray:
        r = self.resolution
        if idx is None:
            if key not in self._cache:
                self._cache[key] = np.unpackbits(packed, axis=1, count=r ** 3).astype(bool) \
                    .reshape(-1, r, r, r)
            return self._cache[key]
        if key in self._cache:
            return self._cache[key][idx]
        sel = packed[np.atleast_1d(np.asarray(idx))]
        grids = np.unpackbits(sel, axis=1, count=r ** 3).astype(bool).reshape(-1, r, r, r)
        return grids[0] if np.ndim(idx) == 0 else grids

    def part_grids(self, idx=None) -> np.ndarray:
        """Normalised part grids, bool [k, R, R, R] (or [R, R, R] for one integer index)."""
        return self._unpack("part", self._part_packed, idx)

    def part_fractions(self, idx=None) -> np.ndarray:
        """Normalised part grids as inside fractions, float32 in [0, 1] (8 sub-voxels each, the
        level 0.5 separating inside from outside); format-1 datasets (no fractions.npz) give
        their binary grids as 0/1."""
        if "fraction" not in self._cache:
            path = self.path / "fractions.npz"
            if path.is_file():
                raw = _load_npz(path, ["part_fraction"])["part_fraction"]
                r = self.resolution
                if raw.shape != (self.n_parts, r ** 3):
                    raise DatasetError(f"{path}: has {raw.shape[0]} parts, expected "
                                       f"{self.n_parts}")
                self._cache["fraction"] = raw.reshape(-1, r, r, r)
            else:
                self._cache["fraction"] = None
        raw = self._cache["fraction"]
        if raw is None:
            return self.part_grids(idx).astype(np.float32)
        sel = raw if idx is None else raw[idx]
        # Faces lying on a grid plane give exact 4/8 ties; the voxel-centre test (the binary
        # grid) breaks them, as a ninth sample of a quarter weight.
        centre = self.part_grids(idx).astype(np.float32) - 0.5
        return np.clip((sel.astype(np.float32) + 0.5 * centre) / 8.0, 0.0, 1.0)

    def placed_grids(self, idx=None) -> np.ndarray:
        """Parts placed in the shape grid, bool [k, R, R, R]."""
        return self._unpack("placed", self._placed_packed, idx)

    def parts_of_shape(self, i: int) -> range:
        return range(int(self.part_ptr[i]), int(self.part_ptr[i + 1]))

    def split_parts(self, split: str) -> np.ndarray:
        """Part indices of the 'train' or 'test' shapes."""
        shapes = {"train": self.train_shapes, "test": self.test_shapes}.get(split)
        if shapes is None:
            raise ValueError(f"split must be 'train' or 'test', got {split!r}")
        return np.flatnonzero(np.isin(self.shape_index, shapes))

    def part_mesh(self, p: int) -> tuple[np.ndarray, np.ndarray]:
        """Part ``p``'s mesh in the shape frame: verts float32 [V, 3], faces int32 [F, 3]."""
        m = self._mesh
        v = m["verts"][m["vert_ptr"][p]:m["vert_ptr"][p + 1]]
        f = m["faces"][m["face_ptr"][p]:m["face_ptr"][p + 1]]
        return v, f

    def label_name(self, p: int) -> str:
        return self.labels[int(self.label[p])]


def load_dataset(path: str | Path) -> Dataset:
    """Load a dataset directory written by `preprocess` or an importer (raises DatasetError)."""
    return Dataset(path)


def place_grid(part_grid: np.ndarray, s: float, t: Sequence[float], out_res: int | None = None
               ) -> np.ndarray:
    """Resample a normalised part grid into the shape grid (``x = s q + t``), via the engine's
    one placement implementation; returns bool at the 0.5 level."""
    import torch

    from diverse_parts.engine.frames import place_volume

    vol = torch.from_numpy(np.asarray(part_grid, np.float32))[None, None]
    out = place_volume(vol, torch.tensor([float(s)]), torch.tensor([list(map(float, t))]),
                       out_res=out_res)
    return out[0, 0].numpy() > 0.5


def round_trip_iou(ds: "Dataset", shapes_idx: Sequence[int] | None = None) -> dict:
    """Placement round trip of the parts of ``shapes_idx`` (default all shapes): normalised
    fractions -> (s, t) -> placed grid, vs the stored placed grid. Mean/min part IoU and mean
    whole-shape IoU (union of the parts)."""
    parts, shapes, binary = [], [], []
    for i in (range(len(ds)) if shapes_idx is None else shapes_idx):
        ps = list(ds.parts_of_shape(i))
        placed = [place_grid(ds.part_fractions(p), ds.scale[p], ds.translation[p]) for p in ps]
        stored = ds.placed_grids(ps)
        parts += [iou(g, h) for g, h in zip(placed, stored)]
        binary += [iou(place_grid(ds.part_grids(p), ds.scale[p], ds.translation[p]), h)
                   for p, h in zip(ps, stored)]
        shapes.append(iou(np.logical_or.reduce(placed), stored.any(0)))
    return {"part_mean": float(np.mean(parts)), "part_min": float(np.min(parts)),
            "binary_part_mean": float(np.mean(binary)),
            "part_below_0.9": float(np.mean(np.asarray(parts) < 0.9)),
            "shape_mean": float(np.mean(shapes)), "shape_min": float(np.min(shapes))}


def iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0
