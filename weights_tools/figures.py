"""Paper-style figures: the PSN comparison grid and the synthesis tree.

    python -m weights_tools figures --category chair --data data/chair --out docs/

comparison: for 4 test initial parts (each test shape's first-label part: seat / body), the
initial part alone, then 4 suggestions of every PSN, each shown placed next to the initial part.
tree: one initial part, 3 iterations, 2 branches each (8 leaves), every node drawn.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from diverse_parts.engine.assembly import Assembly, AssemblyError, Frame, PartMesh
from diverse_parts.engine.session import Session
from diverse_parts.render import render_contact_sheet

KINDS = ("mdn", "cgan", "cimle", "cddpm")
IDENTITY = Frame((0.0, 0.0, 0.0), 1.0)  # dataset meshes are already in the shape frame


def initial_parts_from_test(ds, count: int) -> list[tuple[np.ndarray, np.ndarray, str]]:
    first = ds.labels[0]
    out = []
    for s in ds.test_shapes:
        for p in ds.parts_of_shape(int(s)):
            if ds.label_name(p) == first:
                v, f = ds.part_mesh(p)
                out.append((np.asarray(v, np.float64), np.asarray(f, np.int64), first))
                break
        if len(out) == count:
            break
    return out


def comparison_figure(session: Session, ds, out_png: str | Path, rows: int = 4, n: int = 4,
                      seed: int = 0) -> str:
    kinds = [k for k in KINDS if k in session.psn_kinds]
    shapes, names = [], []
    for r, (v, f, label) in enumerate(initial_parts_from_test(ds, rows)):
        shapes.append([(v, f, label)])
        names.append(f"initial {r + 1}")
        for kind in kinds:
            try:
                sugs = session.suggest(Assembly([PartMesh(v, f, label)], IDENTITY), n=n,
                                       model=kind, seed=seed + r).suggestions
            except AssemblyError as exc:  # shown as a gap: a model that fails is a result too
                print(f"{kind}, initial part {r + 1}: {exc}")
                sugs = []
            for i in range(n):
                if i < len(sugs):
                    shapes.append([(v, f, label), (sugs[i].verts, sugs[i].faces, sugs[i].label)])
                    names.append(f"{kind} {i + 1}: {sugs[i].label}")
                else:
                    shapes.append([(v, f, label)])
                    names.append(f"{kind} {i + 1}: none")
    return render_contact_sheet(shapes, out_png, cols=1 + n * len(kinds), tile=150,
                                title=f"{session.category}: initial part, then {n} suggestions "
                                      f"each from {', '.join(kinds)}", names=names)


def tree_nodes(leaves: list, iterations: int) -> list[tuple[list, str]]:
    """Every node of a synthesis tree once, level by level: (its parts, its name). A node is a
    prefix of some leaf's path; a leaf that stopped growing (its label plan complete) is drawn
    at its own level only, not again at every later one."""
    nodes = []
    for depth in range(iterations + 1):
        seen = set()
        for leaf in leaves:
            key = leaf.path[:depth]
            if len(leaf.path) < depth or key in seen:
                continue
            seen.add(key)
            nodes.append((leaf.parts[:depth + 1],
                          "root" if depth == 0 else "-".join(str(b + 1) for b in key)))
    return nodes


def tree_figure(session: Session, out_png: str | Path, iterations: int = 3, branching: int = 2,
                seed: int = 0, model: str = "cimle") -> str:
    leaves = session.synthesize(iterations=iterations, branching=branching, seed=seed,
                                model=model)
    nodes = tree_nodes(leaves, iterations)
    shapes = [[(p.verts, p.faces, p.label) for p in parts] for parts, _ in nodes]
    names = [name for _, name in nodes]
    return render_contact_sheet(shapes, out_png, cols=branching ** iterations, tile=200,
                                title=f"{session.category}: synthesis tree ({model}, "
                                      f"{iterations} iterations x {branching} branches)",
                                names=names)


def main(argv: list[str]) -> int:
    from weights_tools.dataset import load_dataset

    ap = argparse.ArgumentParser(prog="python -m weights_tools figures")
    ap.add_argument("--category", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--out", default="docs")
    ap.add_argument("--weights", default=None, help="folder of bundles (default: shipped)")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    session = Session(a.category, weights_dir=a.weights)
    ds = load_dataset(a.data)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    print(comparison_figure(session, ds, out / f"suggestions_{a.category}.png", seed=a.seed))
    print(tree_figure(session, out / f"tree_{a.category}.png", seed=a.seed))
    return 0
