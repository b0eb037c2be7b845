"""``python -m weights_tools preview``: contact sheet of dataset shapes, parts coloured by label."""
from __future__ import annotations

import argparse
import sys

import numpy as np


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="python -m weights_tools preview",
                                description="Render a dataset's shapes (Workbench, headless).")
    p.add_argument("--data", required=True, help="dataset directory")
    p.add_argument("--out", required=True, help="output .png")
    p.add_argument("--count", type=int, default=16)
    p.add_argument("--seed", type=int, default=0, help="which shapes (seeded choice)")
    p.add_argument("--cols", type=int, default=4)
    p.add_argument("--tile", type=int, default=256)
    p.add_argument("--by-part", action="store_true",
                   help="colour by part index instead of label (for unlabelled data, e.g. PQ-NET)")
    a = p.parse_args(argv)
    if a.count < 1 or a.cols < 1 or a.tile < 32:
        p.error("--count and --cols must be >= 1 and --tile >= 32")
    from .dataset import DatasetError, load_dataset
    from .render import render_contact_sheet

    try:
        d = load_dataset(a.data)
    except DatasetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    rng = np.random.default_rng(a.seed)
    pick = np.sort(rng.choice(len(d), min(a.count, len(d)), replace=False))
    shapes = []
    for i in pick:
        shapes.append([(*map(np.asarray, d.part_mesh(q)),
                        f"part {k}" if a.by_part else d.label_name(q))
                       for k, q in enumerate(d.parts_of_shape(int(i)))])
    title = f"{d.category}: {len(d)} shapes ({d.meta.get('source', '?')})"
    render_contact_sheet(shapes, a.out, cols=a.cols, tile=a.tile, title=title,
                         names=[d.names[i] for i in pick])
    print(f"wrote {a.out} ({len(pick)} shapes)")
    return 0
