"""What one PSN's part costs a whole shape: reroll one label on real shapes and score them.

``python -m weights_tools reroll-check --category airplane --weights diverse_parts/weights/airplane
--data data/airplane_dj --psn cddpm --json out/reroll_airplane.json``

For every training shape and every label, the shape's part of that label is replaced by one
suggestion of the PSN given the shape's other, real parts (the add-on's "reroll one part", as a
technical artist runs it over many files). Each label's set of shapes (the rerolled ones, and the
shapes without that label as they are) is scored against the test shapes the way the evaluation
scores the training set: 200 random 100-shape draws (``evaluate.reference_draws``), beside the
same draws of the real shapes. A label whose reroll costs COV or MMD is where synthesis loses
what the data has: the decoder and the placement are shared by every label, the PSN's samples
are not. It also reports how widely the chosen suggestions' codes spread about their mean,
against the real parts' codes of the same shapes (a PSN that collapses towards typical parts
spreads less).

``--psn own`` suggests each part's own PCN code in place of a PSN's sample: the round decodes,
places (head, sampler, refiner, snap) and meshes it as it would a suggestion, so the gap between
its row and ``--decoded``'s is what the round's placement costs that label, and the gap between
a PSN's row and its row what the PSN's codes cost.

``--decoded`` adds a row of the same real shapes with every part re-made from its own PCN code by
the implicit decoder, at its true placement: the best any PSN can score through this bundle's
decoder, so a gap between it and the real row is the decoder's, not a PSN's.

Shapes are meshed and sampled as the evaluation's synthesis (``shape_points``, 2048 points,
seeded by the shape's rank), and each round is seeded by the shape's rank too, so a run is
reproducible.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from diverse_parts.engine import pipeline
from diverse_parts.engine.assembly import Assembly, AssemblyError, Frame, PartMesh
from diverse_parts.engine.models.psn import PSNConfig

from .dataset import load_dataset
from .evaluate import open_session, reference_draws, shape_points, test_points

TARGET_COV = 55.0  # issue 8's COV target, for the share of draws reaching it
N_ITEMS = 100      # test shapes, and shapes per draw, as the evaluation's synthesis


OWN = "own"  # --psn own: each part's own code, suggested as a PSN would


class OwnCode(torch.nn.Module):
    """A stand-in PSN whose every sample is ``code`` (set before each round): sharpened by
    nothing and pulled nowhere, so the round sees the real part's code as its candidates."""

    def __init__(self, dim: int):
        super().__init__()
        self.config = PSNConfig(latent_dim=dim)  # sharpen 1, no pull: the code as it is
        self.code = torch.zeros(dim)

    def sample(self, y: torch.Tensor, n: int, generator: torch.Generator | None = None
               ) -> torch.Tensor:
        return self.code.expand(y.shape[0], n, -1).clone()


def code_spread(codes: np.ndarray) -> float:
    """Root mean squared distance of codes to their mean (0 for fewer than two)."""
    if len(codes) < 2:
        return 0.0
    c = codes - codes.mean(0)
    return float(np.sqrt((c ** 2).sum(1).mean()))


def reroll_label(session, ds, shapes: np.ndarray, label: str, psn: str,
                 progress: bool = True) -> tuple[list[np.ndarray], dict]:
    """Point sets of ``shapes`` with their ``label`` part rerolled (shapes without it, or with
    nothing else to condition on, as they are), and counts plus the codes' spread.

    ``psn`` ``"own"``: each part's own code is the suggestion (``OwnCode``, set up for this
    call only)."""
    if psn != OWN:
        return _reroll(session, ds, shapes, label, psn, None, progress)
    own = session.models.psns[OWN] = OwnCode(
        next(iter(session.models.psns.values())).config.latent_dim)
    try:
        return _reroll(session, ds, shapes, label, psn, own, progress)
    finally:
        del session.models.psns[OWN]


def _reroll(session, ds, shapes: np.ndarray, label: str, psn: str, own: OwnCode | None,
            progress: bool) -> tuple[list[np.ndarray], dict]:
    pts, real_z, new_z = [], [], []
    rerolled = failed = 0
    for rank, sh in enumerate(tqdm(shapes, desc=f"reroll {label}", disable=not progress)):
        parts = list(ds.parts_of_shape(int(sh)))
        names = [ds.label_name(p) for p in parts]
        meshes = [ds.part_mesh(p) for p in parts]
        if label in names and len(parts) > 1:
            i = names.index(label)
            rest = [j for j in range(len(parts)) if j != i]
            asm = Assembly([PartMesh(*meshes[j], label=names[j]) for j in rest],
                           frame=Frame((0.0, 0.0, 0.0), 1.0))
            with torch.no_grad():
                z_real = pipeline.encode(session.models, ds.part_grids(np.array([parts[i]])))[0]
            if own is not None:
                own.code = z_real.clamp(0.0, 1.0)
            try:
                sug = session.suggest(asm, n=1, model=psn, seed=rank, label=label).suggestions[0]
            except AssemblyError:
                failed += 1  # the real part stays: a failed round changes nothing
            else:
                meshes = [meshes[j] for j in rest] + [(sug.verts, sug.faces)]
                rerolled += 1
                new_z.append(sug.latent)
                real_z.append(z_real.numpy())
        pts.append(shape_points(meshes, seed=rank))
    info = {"rerolled": rerolled, "failed": failed,
            "code_spread": {"real": code_spread(np.asarray(real_z)),
                            "suggested": code_spread(np.asarray(new_z))}}
    return pts, info


def real_points(ds, shapes: np.ndarray) -> list[np.ndarray]:
    """The shapes' real parts, meshed and sampled as ``reroll_label`` samples them."""
    return [shape_points([ds.part_mesh(p) for p in ds.parts_of_shape(int(sh))], seed=rank)
            for rank, sh in enumerate(shapes)]


def decoded_points(session, ds, shapes: np.ndarray, progress: bool = True
                   ) -> list[np.ndarray]:
    """The shapes with every part meshed from its own PCN code by the implicit decoder at its
    true placement, sampled as ``real_points`` samples them."""
    frame = Frame((0.0, 0.0, 0.0), 1.0)
    out = []
    for rank, sh in enumerate(tqdm(shapes, desc="decoded", disable=not progress)):
        parts = np.asarray(list(ds.parts_of_shape(int(sh))))
        with torch.no_grad():
            z = pipeline.encode(session.models, ds.part_grids(parts))
        meshes = []
        for q, p in enumerate(parts):
            verts, faces = pipeline.mesh_latent(session.models, z[q], 64)
            meshes.append((pipeline.to_world(verts, float(ds.scale[p]),
                                             np.asarray(ds.translation[p], np.float64), frame),
                           faces))
        out.append(shape_points(meshes, seed=rank))
    return out


def run(args: argparse.Namespace) -> dict:
    t0 = time.perf_counter()
    torch.set_num_threads(max(1, args.threads))
    ds = load_dataset(args.data)
    session = open_session(args.category, args.weights)
    labels = args.label or list(session.models.labels)
    unknown = [lb for lb in labels if lb not in session.models.labels]
    if unknown:  # else every shape would silently keep its real part
        raise SystemExit(f"unknown label(s) {', '.join(unknown)}; {args.category} has "
                         f"{', '.join(session.models.labels)}")
    shapes = np.asarray(ds.train_shapes)[: args.shapes or None]
    ref = test_points(ds, np.asarray(ds.test_shapes)[: args.n])
    out: dict = {"category": args.category, "psn": args.psn, "shapes": int(len(shapes)),
                 "test_shapes": int(len(ref)), "draw_size": int(min(args.draw, len(shapes))),
                 "dataset_hash": ds.meta.get("hash"), "rows": {}}
    out["rows"]["real"] = {"draws": reference_draws(np.stack(real_points(ds, shapes)), ref,
                                                    args.draw, target_cov=TARGET_COV)}
    if args.decoded:
        pts = decoded_points(session, ds, shapes, progress=not args.quiet)
        out["rows"]["decoded"] = {"draws": reference_draws(np.stack(pts), ref, args.draw,
                                                           target_cov=TARGET_COV)}
    for label in labels:
        pts, info = reroll_label(session, ds, shapes, label, args.psn, progress=not args.quiet)
        info["draws"] = reference_draws(np.stack(pts), ref, args.draw, target_cov=TARGET_COV)
        out["rows"][label] = info
    out["seconds"] = time.perf_counter() - t0
    out["command"] = "python -m weights_tools reroll-check " + " ".join(args.argv)
    return out


def table(result: dict) -> str:
    """Markdown: one row per rerolled label under the real shapes' row."""
    lines = ["| shapes | rerolled | failed | COV % | MMD x10^3 | JSD x10^2 | draws at COV >= 55 "
             "| code spread, suggested / real |",
             "|---|---|---|---|---|---|---|---|"]
    for name, row in result["rows"].items():
        d = row["draws"]
        cell = " | ".join(f"{d[k]['mean']:.{p}f} +- {d[k]['sd']:.{p}f}"
                          for k, p in (("cov_pct", 1), ("mmd_e3", 3), ("jsd_e2", 3)))
        if name in ("real", "decoded"):
            what = "real" if name == "real" else "real, every part decoded"
            lines.append(f"| {what} | - | - | {cell} | {100 * d['share_cov_at_target']:.0f} % "
                         f"| - |")
        else:
            sp = row["code_spread"]
            lines.append(f"| {name} rerolled | {row['rerolled']} | {row['failed']} | {cell} | "
                         f"{100 * d['share_cov_at_target']:.0f} % | "
                         f"{sp['suggested']:.2f} / {sp['real']:.2f} |")
    return "\n".join(lines)


def parse(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m weights_tools reroll-check", description=__doc__.split("\n\n")[0])
    p.add_argument("--category", required=True)
    p.add_argument("--weights", required=True, help="bundle folder (or a folder holding it)")
    p.add_argument("--data", required=True, help="dataset directory (weights_tools.dataset)")
    p.add_argument("--psn", default="cddpm",
                   help=f"the bundle's PSN to reroll with, or {OWN!r}: each part's own code, "
                        "placed by the round (what placement costs)")
    p.add_argument("--label", action="append", help="a label to reroll (repeatable; default all)")
    p.add_argument("--shapes", type=int, default=0, help="first N training shapes (default all)")
    p.add_argument("--n", type=int, default=N_ITEMS, help="test shapes scored against")
    p.add_argument("--draw", type=int, default=N_ITEMS, help="shapes per random draw")
    p.add_argument("--decoded", action="store_true",
                   help="add a row of the real shapes with every part re-made by the implicit "
                        "decoder at its true placement (the decoder's ceiling)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", help="write the result here")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    args = p.parse_args(argv)
    args.argv = list(argv)
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse(list(sys.argv[1:] if argv is None else argv))
    result = run(args)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=2))
    print(table(result))
    return 0
