"""``python -m weights_tools dataset``: build a dataset (procedural or imported) and summarise it."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .shapes import LABELS


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m weights_tools dataset",
                                description="Build a part dataset (docs/CONVENTIONS.md).")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--from-pqnet", metavar="DIR", help="directory of PQ-NET HDF5 files (*.h5)")
    src.add_argument("--from-obj", metavar="DIR", help="directory of .obj files with part groups")
    src.add_argument("--from-blend", metavar="FILE", help=".blend file: one collection per shape")
    p.add_argument("--collection", help="with --from-blend: parent collection (default: scene)")
    p.add_argument("--category", required=True,
                   help=f"label set: {', '.join(LABELS)}, or 'custom' (labels as found)")
    p.add_argument("--count", type=int, default=500, help="procedural: number of shapes")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="output directory, e.g. data/chair")
    p.add_argument("--resolution", type=int, default=64)
    p.add_argument("--samples", type=int, default=8192, help="occupancy samples per part")
    p.add_argument("--disjoint", action="store_true",
                   help="cut each part out of the parts whose labels come before its own, so "
                        "no two parts share a voxel, as in the paper's (PQ-NET) data")
    p.add_argument("--no-progress", action="store_true")
    return p


def main(argv: list[str]) -> int:
    p = _parser()
    a = p.parse_args(argv)
    if a.resolution < 8 or a.resolution > 256 or a.resolution % 8:
        p.error("--resolution must be a multiple of 8 in 8..256")
    if a.samples < 2:
        p.error("--samples must be >= 2")
    imported = a.from_pqnet or a.from_obj or a.from_blend
    if a.category not in LABELS and a.category != "custom":
        p.error(f"--category must be one of {', '.join(LABELS)} or 'custom', got {a.category!r}")
    if not imported and a.category == "custom":
        p.error("procedural generation needs a known --category")
    if not imported and a.count < 1:
        p.error("--count must be >= 1")
    if imported and not Path(imported).exists():
        p.error(f"input not found: {imported}")
    if a.collection and not a.from_blend:
        p.error("--collection only applies with --from-blend")
    if a.disjoint and a.from_pqnet:
        p.error("--disjoint: PQ-NET parts are cut from one labelled grid, so disjoint already")
    from .dataset import DatasetError, load_dataset, preprocess, round_trip_iou

    kw = dict(resolution=a.resolution, samples=a.samples, seed=a.seed,
              progress=not a.no_progress)
    try:
        if a.from_pqnet:
            from .importers.pqnet import import_pqnet
            summary = import_pqnet(a.from_pqnet, a.out, category=a.category, **kw)
        elif a.from_obj:
            from .importers.obj_groups import import_obj_dir
            summary = import_obj_dir(a.from_obj, a.out, category=a.category,
                                     disjoint=a.disjoint, **kw)
        elif a.from_blend:
            from .importers.blend_collections import import_blend
            summary = import_blend(a.from_blend, a.out, category=a.category,
                                   collection=a.collection, disjoint=a.disjoint, **kw)
        else:
            from .procedural import generate_many
            shapes = generate_many(a.category, a.count, a.seed)
            summary = preprocess(shapes, a.category, a.out, source="procedural",
                                 disjoint=a.disjoint, **kw)
    except (DatasetError, OSError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(summary.report())
    ds = load_dataset(summary.out_dir)
    rt = round_trip_iou(ds, ds.test_shapes)
    print("placement round trip on the test split (fractions -> (s, t) -> placed grid): "
          "part IoU mean "
          f"{rt['part_mean']:.3f} (min {rt['part_min']:.3f}, {100 * rt['part_below_0.9']:.0f} % "
          f"below 0.9), shape IoU mean {rt['shape_mean']:.3f} (min {rt['shape_min']:.3f})")
    return 0
