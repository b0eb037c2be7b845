"""The paper's evaluation, reproducible from one command per category::

    python -m weights_tools evaluate --category chair --weights diverse_parts/weights/chair \\
        --data data/chair --json out.json [--report] [--quick] [--train-baselines]

Sections (``--quick``: 10 instead of 100 items everywhere):

1. **Suggestion diversity** (paper Table 1): for each of N test shapes its initial part (the
   part with the first label of the category's label order present: seat / body), given in the
   TRUE shape frame (``Frame((0,0,0), 1)``); 4 suggestions per PSN (seed = shape rank). Every
   suggestion mesh is voxelized at 64^3 in the shape frame; mean pairwise ED of the grids, and
   CD / EMD (x 10^2) of their occupied-voxel points rescaled into the unit sphere.
2. **Automatic stand-ins for the human counts** (paper Table 2), each a count out of 4 per
   initial part, averaged (see ``round_counts``).
3. **Shape synthesis** (paper Table 3): N shapes per PSN by ``Session.synthesize`` (the k-th
   shape has as many parts as the k-th test shape), 2048 area-weighted surface points on the
   union of part meshes; every shape (generated and test) normalised alike: bounding box
   centred, longest side 1 (the shape frame). COV %, MMD x 10^3, JSD x 10^2, 1-NNA %, novelty.
4. **Placement check** on N test shapes: every part placed by the localiser from the
   reconstruction of its own normalised grid, geometry-only head vs assembly-aware head (whose
   context is the union of the shape's other ground-truth parts).

The PSNs' rounds (sections 1-3) are played by ``--workers`` processes, shapes interleaved; a
round's seed is its shape's rank, so the figures do not depend on the split. Every PSN job is
queued at the start (syntheses first), and this process plays the baselines and scores the
syntheses beside the workers, so no core waits for another.

Baselines (``weights_tools.baselines``): part retrieval, a whole-shape voxel AE + latent GAN
(IM-NET style, ``imnet_baseline``), and the training set itself; ``test_parts`` (the other parts
of each test shape at their true placement) calibrates the suggestion counts.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing
import multiprocessing.connection
import os
import sys
import threading
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, NamedTuple, Sequence

import numpy as np
import torch
from scipy import ndimage

from diverse_parts.engine import pipeline
from diverse_parts.engine import weights as engine_weights
from diverse_parts.engine.assembly import Assembly, AssemblyError, Frame, PartMesh
from diverse_parts.engine.contact import box_grid
from diverse_parts.engine.models.pcn import prepare_volume
from diverse_parts.engine.selection import FilterConfig
from diverse_parts.engine import spread
from diverse_parts.engine.spread import MAX_POOL, SPREAD_POINTS, normalise_points, spread_pick

from . import baselines as B
from . import metrics as M
from . import part_types as PT
from .eval_report import TARGET_COV, seeds_commands, update_results
from .dataset import load_dataset

GRID = 64
N_SUGGESTIONS = 4
N_FULL, N_QUICK = 100, 10
SURFACE_POINTS = 2048
PART_POINTS = 1024          # subsample of voxel points for part-bank CDs (VQ, VD threshold)
PREFILTER_K = 8             # bank candidates kept by the cheap grid prefilter before exact CD
NOVELTY_POINTS = 512
NOVELTY_CANDIDATES = 20
# Thresholds, each from the real data itself (see the functions that use them):
VD_PERCENTILE = 5           # near-duplicate: closer than 95 % of pairs of real same-label parts
VQ_PERCENTILE = 95          # good quality: as close to a real part as 95 % of real parts are
COPY_PERCENTILE = 5         # near-copy: closer to train than 95 % of test shapes are
MAX_OVERLAP = 0.10          # positioning: at most 10 % of the part's volume inside the assembly
BOX_TOLERANCE = 1.0 / GRID  # positioning: one shape voxel outside [-0.5, 0.5]^3 is tolerated
MISPLACED_T = 0.05          # placement check: translation error > 5 % of the shape extent (1)
MISPLACED_S = 0.15          # placement check: scale error > 15 %
BASELINE_BUDGET = B.ShapeAEBudget()  # the whole-shape baseline's training: fixed work
DEFAULT_SECTIONS = "diversity,synthesis,placement"
PQ_FAILS = ("pq_detached", "pq_overlap", "pq_outside")
KD_WORKERS = 2              # threads per KD-tree query for the 2048-point COV/MMD matrix


def log(msg: str) -> None:
    print(f"[evaluate] {msg}", file=sys.stderr, flush=True)


# ---- shared helpers ---------------------------------------------------------------------------

def filter_config(settings: Sequence[str] = ()) -> FilterConfig:
    """The rounds' FilterConfig with ``FIELD=VALUE`` settings (``--filter``) applied; the
    value is read as the field's type (booleans as true/false)."""
    cfg = FilterConfig()
    for item in settings:
        key, sep, value = item.partition("=")
        field_ = next((f for f in dataclasses.fields(cfg) if f.name == key), None)
        if not sep or field_ is None:
            names = ", ".join(f.name for f in dataclasses.fields(cfg))
            raise ValueError(f"--filter wants FIELD=VALUE with FIELD one of {names}; got {item!r}")
        kind = type(getattr(cfg, key))
        if kind is bool:
            if value.lower() not in ("true", "false"):
                raise ValueError(f"--filter {key} wants true or false, got {value!r}")
            setattr(cfg, key, value.lower() == "true")
        else:
            setattr(cfg, key, kind(value))
    return cfg


def open_session(category: str, weights: str | Path, filters: Sequence[str] = ()):
    """A Session on the bundle at ``weights`` (the category folder, or a folder holding it),
    its rounds filtered by ``filter_config(filters)``."""
    from diverse_parts.engine.session import Session

    w, cfg = Path(weights), filter_config(filters)
    if (w / "manifest.json").is_file() and w.name == category:
        return Session(category, weights_dir=w.parent, filters=cfg)
    if (w / category / "manifest.json").is_file():
        return Session(category, weights_dir=w, filters=cfg)
    raise engine_weights.WeightsError(f"{w}: no manifest.json for category {category!r}")


def shape_points(meshes: list[tuple[np.ndarray, np.ndarray]], seed: int) -> np.ndarray:
    return spread.shape_points(meshes, SURFACE_POINTS, seed)


def voxel_grid(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """64^3 solid grid over [-0.5, 0.5]^3 (empty when the mesh encloses no voxel centre)."""
    return box_grid(verts, faces, GRID)


def part_frame_points(grid: np.ndarray, rng: np.random.Generator) -> np.ndarray | None:
    """Voxel centres of a part-frame grid (no rescaling), at most PART_POINTS of them."""
    idx = np.argwhere(grid)
    if len(idx) == 0:
        return None
    pts = (idx + 0.5) / grid.shape[0] - 0.5
    return pts[rng.choice(len(pts), PART_POINTS, replace=False)] if len(pts) > PART_POINTS else pts


def coarse(grid: np.ndarray) -> np.ndarray:
    """16^3 occupancy fractions, flattened: the cheap prefilter descriptor."""
    return prepare_volume(grid, 16)[0, 0].numpy().reshape(-1)


INITIAL_PARTS = ("first", "any")


def initial_part(ds, shape: int, mode: str = "first", rank: int = 0) -> int:
    """The suggestion round's initial part of ``shape``: with ``mode`` "first" (the tables'),
    the part whose label comes first in the label order (seat, body); with "any", one of its
    parts drawn with seed ``rank``, so rounds start from every label (the paper's figure starts
    from arms, legs, wings and a neck; its text does not say how its 100 were chosen)."""
    parts = sorted(ds.parts_of_shape(shape), key=lambda p: (int(ds.label[p]), p))
    if mode == "first":
        return int(parts[0])
    if mode != "any":
        raise ValueError(f"unknown initial part mode {mode!r}; expected one of {INITIAL_PARTS}")
    return int(parts[int(np.random.default_rng([int(rank), 17]).integers(len(parts)))])


# ---- real-part bank: thresholds for the human-count stand-ins -------------------------------

@dataclass
class PartBank:
    """Normalised test parts per label: part-frame points and coarse descriptors."""
    points: dict[str, list[np.ndarray]]
    coarse: dict[str, np.ndarray]
    vq_threshold: dict[str, float]   # per label, CD in the part frame
    vd_threshold: float              # CD on unit-sphere voxel points

    def nearest(self, label: str, pts: np.ndarray, desc: np.ndarray, skip: int = -1) -> float:
        """CD to the nearest bank part of ``label`` (exact CD on the PREFILTER_K candidates
        nearest by the coarse descriptor)."""
        bank = self.coarse.get(label)
        if bank is None or len(bank) == 0:
            return float("inf")
        d = ((bank - desc) ** 2).sum(1)
        if 0 <= skip < len(d):
            d[skip] = np.inf
        cand = [int(k) for k in np.argsort(d)[:PREFILTER_K] if np.isfinite(d[k])]
        if not cand:
            return float("inf")
        return float(M.chamfer_matrix([pts], [self.points[label][k] for k in cand]).min())


def build_bank(ds, n_pairs: int = 300, seed: int = 0) -> PartBank:
    rng = np.random.default_rng(seed)
    points: dict[str, list] = {}
    descs: dict[str, list] = {}
    sphere: dict[str, list] = {}
    for p in ds.split_parts("test"):
        g = ds.part_grids(int(p))
        pts = part_frame_points(g, rng)
        if pts is None:
            continue
        lb = ds.label_name(int(p))
        points.setdefault(lb, []).append(pts)
        descs.setdefault(lb, []).append(coarse(g))
        sp = M.grid_to_points(g)
        sphere.setdefault(lb, []).append(sp[rng.choice(len(sp), min(len(sp), PART_POINTS),
                                                       replace=False)])
    coarse_arr = {lb: np.stack(v) for lb, v in descs.items()}
    bank = PartBank(points, coarse_arr, {}, 0.0)
    # VQ: leave-one-out nearest real same-label part, per label, its 95th percentile.
    for lb in points:
        nn = [bank.nearest(lb, points[lb][i], coarse_arr[lb][i], skip=i)
              for i in range(len(points[lb]))]
        nn = [v for v in nn if np.isfinite(v)]
        bank.vq_threshold[lb] = float(np.percentile(nn, VQ_PERCENTILE)) if nn else float("inf")
    # VD: CD (unit-sphere voxel points) of random pairs of distinct same-label real parts.
    cds = []
    labels = [lb for lb in sphere if len(sphere[lb]) > 1]
    for _ in range(n_pairs if labels else 0):
        lb = labels[rng.integers(len(labels))]
        i, j = rng.choice(len(sphere[lb]), 2, replace=False)
        cds.append(float(M.chamfer_matrix([sphere[lb][i]], [sphere[lb][j]])[0, 0]))
    bank.vd_threshold = float(np.percentile(cds, VD_PERCENTILE)) if cds else 0.0
    return bank


# ---- 1-2. suggestion diversity and the human-count stand-ins --------------------------------

@dataclass
class Placed:
    """One suggested part in the shape frame, with its placement (x = s q + t)."""
    verts: np.ndarray
    faces: np.ndarray
    label: str
    s: float
    t: np.ndarray


def round_counts(sugg: list[Placed], grids: list[np.ndarray], sphere_cd: np.ndarray,
                 asm: np.ndarray, bank: PartBank, rng: np.random.Generator) -> dict:
    """Counts out of len(sugg) for one round:

    - VD (visual diversity): suggestions whose smallest CD (unit-sphere voxel points) to any
      other suggestion of the round exceeds ``bank.vd_threshold`` (the 5th percentile of the CD
      between two distinct real test parts of the same label): not a near-duplicate.
    - SD (semantic diversity): number of distinct labels (the engine's classifier) among them.
    - VQ (visual quality): suggestions whose part-frame voxel points are within the label's
      ``bank.vq_threshold`` CD of some real test part of the same label (the 95th percentile of
      the real parts' own leave-one-out nearest-neighbour CD).
    - PQ (positioning quality): the placed part touches the assembly (within one voxel at
      64^3), at most MAX_OVERLAP of its voxels lie inside the assembly, and its mesh stays in
      [-0.5, 0.5]^3 up to BOX_TOLERANCE.
    """
    k = len(sugg)
    off = sphere_cd + np.diag(np.full(k, np.inf))
    vd = int((off.min(1) > bank.vd_threshold).sum()) if k > 1 else k
    sd = len({s.label for s in sugg})
    vq = 0
    near = ndimage.binary_dilation(asm, iterations=1)
    pq = 0
    # why a suggestion missed PQ (one can fail several rules)
    fails = {"pq_detached": 0, "pq_overlap": 0, "pq_outside": 0}
    for s, g in zip(sugg, grids):
        pg = voxel_grid((s.verts - s.t) / s.s, s.faces)
        pts = part_frame_points(pg, rng)
        if pts is not None and bank.nearest(s.label, pts, coarse(pg)) <= bank.vq_threshold.get(
                s.label, -1.0):
            vq += 1
        vol = int(g.sum())
        inside = bool(np.abs(s.verts).max() <= 0.5 + BOX_TOLERANCE) if len(s.verts) else False
        touch = bool(vol) and bool((g & near).any())
        light = bool(vol) and (g & asm).sum() <= MAX_OVERLAP * vol
        fails["pq_detached"] += not touch
        fails["pq_overlap"] += not light
        fails["pq_outside"] += not inside
        if touch and light and inside:
            pq += 1
    return {"vd": vd, "sd": sd, "vq": vq, "pq": pq, **fails}


def score_round(sugg: list[Placed], asm: np.ndarray, bank: PartBank, seed: int) -> dict:
    """Pairwise ED / CD / EMD of one round and its counts."""
    rng = np.random.default_rng(seed)
    grids = [voxel_grid(s.verts, s.faces) for s in sugg]
    keep = [i for i, g in enumerate(grids) if g.any()]
    out = {"empty": len(sugg) - len(keep)}
    if len(keep) < 2:
        return out
    g = np.stack([grids[i] for i in keep])
    pts = [M.grid_to_points(x) for x in g]
    cd = M.chamfer_matrix(pts, pts, same=True)
    em = np.zeros_like(cd)
    for i in range(len(pts)):
        for j in range(i + 1, len(pts)):
            em[i, j] = em[j, i] = M.emd(pts[i], pts[j], rng=rng)
    out.update(ed=M.mean_pairwise(M.pairwise_grid_ed(g)), cd=M.mean_pairwise(cd),
               emd=M.mean_pairwise(em))
    out.update(round_counts([sugg[i] for i in keep], list(g), cd, asm, bank, rng))
    return out


def summarise_rounds(rounds: list[dict], n_sugg: int) -> dict:
    ok = [r for r in rounds if "ed" in r]
    res = {"rounds": len(rounds), "scored_rounds": len(ok),
           "empty_suggestions": int(sum(r["empty"] for r in rounds)),
           "failed_rounds": int(sum(1 for r in rounds if r.get("error")))}
    if ok:
        res.update(ed=float(np.mean([r["ed"] for r in ok])),
                   cd_e2=100 * float(np.mean([r["cd"] for r in ok])),
                   emd_e2=100 * float(np.mean([r["emd"] for r in ok])))
        for key in ("vd", "sd", "vq", "pq", *PQ_FAILS):
            # An unscored (failed/empty) suggestion counts 0: the averages stay out of n_sugg.
            res[key] = float(np.mean([r.get(key, 0) for r in rounds]))
    return res


def psn_rounds(session, ds, shapes: np.ndarray, psn: str, bank: PartBank,
               ranks: Sequence[int] | None = None, initial: str = "first") -> list[dict]:
    """One scored round per shape; the round's seed is the shape's rank in the test list
    (``ranks``, default 0..), so a round does not depend on which worker plays it.
    ``initial``: which part a round starts from (``initial_part``)."""
    rounds = []
    for rank, sh in zip(range(len(shapes)) if ranks is None else ranks, shapes):
        rank = int(rank)
        p = initial_part(ds, int(sh), initial, rank)
        v, f = ds.part_mesh(p)
        asm = Assembly([PartMesh(v, f, label=ds.label_name(p))], frame=Frame((0.0, 0.0, 0.0), 1.0))
        try:
            rnd = session.suggest(asm, n=N_SUGGESTIONS, model=psn, seed=rank)
        except AssemblyError as exc:
            rounds.append({"empty": N_SUGGESTIONS, "error": str(exc)})
            continue
        sugg = [Placed(s.verts, s.faces, s.label, s.scale, np.asarray(s.translation))
                for s in rnd.suggestions]
        rounds.append(score_round(sugg, ds.placed_grids(p), bank, rank))
    return rounds


def retrieval_rounds(retr: B.Retrieval, ds, shapes: np.ndarray, bank: PartBank,
                     initial: str = "first") -> list[dict]:
    rounds = []
    for rank, sh in enumerate(shapes):
        p = initial_part(ds, int(sh), initial, rank)
        asm = ds.placed_grids(p)
        got = retr.query(asm, N_SUGGESTIONS, exclude_labels={ds.label_name(p)})
        sugg = []
        for r in got:
            v, f = ds.part_mesh(r.part)
            sugg.append(Placed(np.asarray(v, np.float64), f, r.label, float(ds.scale[r.part]),
                               np.asarray(ds.translation[r.part], np.float64)))
        rounds.append(score_round(sugg, asm, bank, rank))
    return rounds


def ground_truth_rounds(ds, shapes: np.ndarray, bank: PartBank, initial: str = "first"
                        ) -> list[dict]:
    """Reference row: the other parts of each test shape at their true placement, scored like
    suggestions, counts rescaled to "out of 4" (a shape has 2-3 other parts). It calibrates the
    per-part stand-ins: real parts do not always touch the initial part (a guitar head attaches
    to the neck) nor stay under the overlap limit (wings pass through the fuselage)."""
    rounds = []
    for rank, sh in enumerate(shapes):
        p = initial_part(ds, int(sh), initial, rank)
        others = [int(q) for q in ds.parts_of_shape(int(sh)) if int(q) != p][:N_SUGGESTIONS]
        sugg = []
        for q in others:
            v, f = ds.part_mesh(q)
            sugg.append(Placed(np.asarray(v, np.float64), f, ds.label_name(q),
                               float(ds.scale[q]), np.asarray(ds.translation[q], np.float64)))
        r = score_round(sugg, ds.placed_grids(p), bank, rank)
        for key in ("vd", "vq", "pq", *PQ_FAILS):  # per-part counts; SD (labels) stays as is
            if key in r:
                r[key] = r[key] * N_SUGGESTIONS / len(sugg)
        rounds.append(r)
    return rounds


# ---- 3. shape synthesis -----------------------------------------------------------------------

class Synthesized(NamedTuple):
    points: np.ndarray      # [SURFACE_POINTS, 3], normalised
    off: list[str]          # labels of the added parts left off the rest
    attempt: int = 0        # > 0: grown again after a growth with a part off
    unlike: tuple[str, ...] = ()  # labels of the added parts like no real part (part bank)
    codes: tuple = ()       # (label, PCN code) of every part, initial part first (part types)
    boxes: tuple = ()       # (label, lower, upper corner) of every part, in the same order


SYNTH_STARTS = ("prior", "train", "decoded")


@torch.no_grad()
def synthesis_start(session, ds, k: int, start: str):
    """The k-th synthesis's initial part: None (``synthesize`` draws it from the latent prior,
    the paper's loop) or, with ``start`` "train", the first-label part (seat, body) of a
    training shape drawn with seed k, at its true placement. Growing from real parts takes the
    prior out of the figures, so the gap between the two runs is the prior's share.
    "decoded": that same part as the bundle decodes its own code, at the same true placement,
    so the gap to "train" is what decoding the initial part costs and the rest of the prior's
    share lies in the codes and placements it draws."""
    if start == "prior":
        return None
    if start not in SYNTH_STARTS:
        raise ValueError(f"unknown synthesis start {start!r}; expected one of {SYNTH_STARTS}")
    sh = int(np.random.default_rng([k, 11]).choice(ds.train_shapes))
    p = initial_part(ds, sh)
    v, f = ds.part_mesh(p)
    s, t = float(ds.scale[p]), np.asarray(ds.translation[p], np.float64)
    real = session.as_start(PartMesh(v, f, label=ds.label_name(p)), s, t)
    if start == "train":
        return real
    verts, faces = pipeline.mesh_latent(session.models, torch.as_tensor(real.latent), 64)
    return dataclasses.replace(real, verts=pipeline.to_world(verts, s, t, Frame((0, 0, 0), 1.0)),
                               faces=faces)


def synth_shapes(session, ds, shapes: np.ndarray, psn: str,
                 ranks: Sequence[int] | None = None, offset: int = 0, retries: int = 0,
                 start: str = "prior", choose: int = 1) -> list[Synthesized | None]:
    """Synthesized shapes (None where synthesis failed); the k-th has the k-th test shape's
    part count and seed k + ``offset`` (``ranks``, default 0..). ``retries``: the add-on's
    regrowth of a shape left with a part off (``Session.synthesize``); 0, the default, is the
    paper's loop, each shape grown once. ``start``: where initial parts come from
    (``synthesis_start``). ``choose``: each round shows that many suggestions and keeps one at
    random (``Session.synthesize``'s ``choose_from``; 1 keeps the round's first pick)."""
    out: list[Synthesized | None] = []
    for k, sh in zip(range(len(shapes)) if ranks is None else ranks, shapes):
        k = int(k) + int(offset)
        n_parts = len(ds.parts_of_shape(int(sh)))
        try:
            leaf = session.synthesize(iterations=n_parts - 1, branching=1, seed=k, model=psn,
                                      retries=retries, choose_from=choose,
                                      start=synthesis_start(session, ds, k, start))[0]
        except AssemblyError:
            out.append(None)
            continue
        out.append(Synthesized(shape_points([(s.verts, s.faces) for s in leaf.parts], seed=k),
                               leaf.parts_off(), leaf.attempt, tuple(leaf.parts_unlike()),
                               tuple((s.label, np.asarray(s.latent, np.float32))
                                     for s in leaf.parts),
                               PT.mesh_boxes((s.label, s.verts) for s in leaf.parts)))
    return out


def stack_synthesized(sets: list[Synthesized | None]) -> tuple[np.ndarray, int]:
    """(stacked point sets of the shapes that synthesized, number that failed)."""
    ok = [x.points for x in sets if x is not None]
    return (np.stack(ok) if ok else np.zeros((0, SURFACE_POINTS, 3))), len(sets) - len(ok)


def keep_spread(sets: list[Synthesized | None], n: int) -> list[Synthesized | None]:
    """The ``n`` of a pool's shapes that differ most (``spread_pick`` on SPREAD_POINTS of each
    one's scored points), in pool order; a pool of ``n`` comes back as it is. Shapes that failed
    are left out, and only a pool with fewer than ``n`` grown keeps Nones, one per shape short.
    As the add-on's ``api.pool_shapes``, the spread is of the whole shapes (no part off or
    unlike any real one), and faulty ones fill in only where fewer than ``n`` are whole."""
    if len(sets) <= n:
        return sets
    ok = [x for x in sets if x is not None]
    if len(ok) <= n:
        return ok + [None] * (n - len(ok))
    return [ok[i] for i in spread_pick([x.points[:SPREAD_POINTS] for x in ok], n,
                                       whole=[not (x.off or x.unlike) for x in ok])]


def pool_failures(grown: list[Synthesized | None], n: int) -> dict:
    """What ``--synthesis-pool`` adds to a row's ``failed`` (the shapes short of the ``n``
    scored): ``pool_failed``, how many of the ``grown`` failed, others standing in for them,
    of ``pool_grown``. Empty for a pool of ``n`` (no pool)."""
    if len(grown) <= n:
        return {}
    return {"pool_failed": sum(1 for x in grown if x is None), "pool_grown": len(grown)}


def keep_spread_points(points: np.ndarray, n: int) -> np.ndarray:
    """``keep_spread`` for a baseline's stacked point sets."""
    if len(points) <= n:
        return points
    return points[spread_pick([p[:SPREAD_POINTS] for p in points], n)]


def parts_off(sets: list[Synthesized | None]) -> dict:
    """How many synthesized shapes have a part off the rest, those parts by label, how many
    were grown again (``Session.synthesize``'s retries), and how many have a part like no real
    one (the part bank's test; ``unlike_by_label``)."""
    ok = [x for x in sets if x is not None]
    return {"shapes": sum(1 for x in ok if x.off), "of": len(ok),
            "by_label": dict(sorted(Counter(l for x in ok for l in x.off).items())),
            "regrown": sum(1 for x in ok if x.attempt),
            "unlike_shapes": sum(1 for x in ok if x.unlike),
            "unlike_by_label": dict(sorted(Counter(l for x in ok for l in x.unlike).items()))}


def synth_retrieval(retr: B.Retrieval, ds, shapes: np.ndarray) -> np.ndarray:
    out = []
    for k, sh in enumerate(shapes):
        parts = retr.synthesize(len(ds.parts_of_shape(int(sh))), seed=k)
        out.append(shape_points([ds.part_mesh(p) for p in parts], seed=k))
    return np.stack(out)


def test_points(ds, shapes: np.ndarray) -> np.ndarray:
    return np.stack([normalise_points(ds.surface_points[int(s)].astype(np.float64))
                     for s in shapes])


def novelty_matrix(gen: np.ndarray, train: np.ndarray, gen_desc: np.ndarray,
                   train_desc: np.ndarray) -> np.ndarray:
    """CD (NOVELTY_POINTS-point subsets) from each generated shape to its NOVELTY_CANDIDATES
    nearest training shapes by a 16^3 point-density descriptor; inf elsewhere."""
    d = np.full((len(gen), len(train)), np.inf)
    for i in range(len(gen)):
        cand = np.argsort(((train_desc - gen_desc[i]) ** 2).sum(1))[:NOVELTY_CANDIDATES]
        d[i, cand] = M.chamfer_matrix(gen[i:i + 1], train[cand])[0]
    return d


def density(points: np.ndarray, res: int = 16) -> np.ndarray:
    """Per-shape point histogram over a res^3 grid of [-0.5, 0.5]^3, flattened, normalised."""
    idx = np.clip(((points + 0.5) * res).astype(int), 0, res - 1)
    flat = (idx[..., 0] * res + idx[..., 1]) * res + idx[..., 2]
    out = np.zeros((len(points), res ** 3))
    for i, f in enumerate(flat):
        out[i] = np.bincount(f, minlength=res ** 3) / len(f)
    return out


@dataclass
class SynthContext:
    test: np.ndarray
    train: np.ndarray          # NOVELTY_POINTS-point subsets of training shapes
    train_desc: np.ndarray
    copy_threshold: float
    test_nn: np.ndarray
    nna_ref: np.ndarray | None = None
    train_full: np.ndarray | None = None  # every training shape's SURFACE_POINTS points


SEED_STRIDE = 1000  # round seeds of the j-th extra synthesis run: k + 1000 j (k: the shape's rank)
SPREAD_KEYS = ("cov_pct", "mmd_e3", "jsd_e2", "nna_pct")


def seed_spread(runs: list[dict]) -> dict:
    """Synthesis figures of the same method over several round-seed sets (the first is the
    main run): the values, their mean and sample standard deviation, per figure. COV over 100
    shapes moves by several points from one seed set to the next, so a one-point difference
    from a single run is not a measured one."""
    out: dict = {"offsets": [SEED_STRIDE * j for j in range(len(runs))]}
    for key in SPREAD_KEYS:
        v = np.array([float(r[key]) for r in runs])
        out[key] = {"values": v.tolist(), "mean": float(v.mean()),
                    "sd": float(v.std(ddof=1)) if len(v) > 1 else 0.0}
    return out


REFERENCE_DRAWS = 200  # random subsets of the training shapes scored as a "perfect sampler"


def reference_draws(pool: np.ndarray, ref: np.ndarray, n: int, draws: int = REFERENCE_DRAWS,
                    seed: int = 0, target_cov: float | None = None,
                    d: np.ndarray | None = None) -> dict:
    """COV, MMD and JSD of ``draws`` random ``n``-subsets (without replacement) of ``pool``
    (point sets from one distribution) against ``ref``.

    Drawn from the training shapes, the training-set row of the table is one such draw, and the
    spread is what a sampler as good as the data scores from one set of 100 shapes to the next,
    so it calibrates COV targets (COV counts distinct nearest references, so it sits well under
    100 % even for real shapes). Drawn from a method's syntheses over several seed sets, it is
    that method's figure read the same way. ``d``: the pool-by-reference CD matrix, if
    already computed."""
    d = M.chamfer_matrix(pool, ref, workers=KD_WORKERS) if d is None else d
    cell = [M.occupancy_counts([x]) for x in pool]
    ref_counts = M.occupancy_counts(ref)
    rng = np.random.default_rng(seed)
    cov, mmd_, jsd_ = [], [], []
    for _ in range(draws):
        pick = rng.choice(len(pool), min(n, len(pool)), replace=False)
        cov.append(100 * M.coverage(d[pick]))
        mmd_.append(1e3 * M.mmd(d[pick]))
        jsd_.append(1e2 * M.jsd_from_counts(np.sum([cell[i] for i in pick], 0), ref_counts))
    out: dict = {"draws": int(draws), "n": int(min(n, len(pool))), "pool": int(len(pool))}
    for key, v in (("cov_pct", cov), ("mmd_e3", mmd_), ("jsd_e2", jsd_)):
        v = np.asarray(v)
        out[key] = {"mean": float(v.mean()), "sd": float(v.std(ddof=1)) if len(v) > 1 else 0.0,
                    "p5": float(np.percentile(v, 5)), "p95": float(np.percentile(v, 95))}
    if target_cov is not None:
        out["share_cov_at_target"] = float(np.mean(np.asarray(cov) >= target_cov - 1e-9))
        out["target_cov"] = float(target_cov)
    return out


def synth_context(ds, test_shapes: np.ndarray, seed: int = 0) -> SynthContext:
    test = test_points(ds, test_shapes)
    train_full = test_points(ds, ds.train_shapes)
    train = M.subsample_sets(train_full, NOVELTY_POINTS, seed)
    train_desc = density(train_full)
    test_s = M.subsample_sets(test, NOVELTY_POINTS, seed)
    nn = novelty_matrix(test_s, train, density(test), train_desc).min(1)
    return SynthContext(test, train, train_desc, float(np.percentile(nn, COPY_PERCENTILE)), nn,
                        train_full=train_full)


def synthesis_typing(st: RunState, ctx: SynthContext, d_train: np.ndarray | None = None):
    """Part types for the synthesis section (``part_types``), or None where the data has none
    (the reason goes into the result's ``part_types_note``). ``d_train``: the training shapes'
    CD matrix to the test shapes, if already computed."""
    t0 = time.perf_counter()
    shape_types, note = PT.dataset_types(st.ds)
    st.result["part_types_note"] = note
    if shape_types is None:
        log(f"part types: none ({note})")
        return None
    if d_train is None:  # each training shape's nearest test shape: full-point row minima
        proxy = M.chamfer_matrix(M.subsample_sets(ctx.train_full, NOVELTY_POINTS),
                                 M.subsample_sets(ctx.test, NOVELTY_POINTS), workers=KD_WORKERS)
        d_train = M.chamfer_matrix_for_minima(ctx.train_full, ctx.test, proxy,
                                              workers=KD_WORKERS)
    typing = PT.synthesis_typing(st.session.models, st.ds, st.shapes, d_train.argmin(1),
                                 shape_types)
    st.result["part_types_accuracy"] = typing.accuracy
    st.lap("synthesis_part_types", t0)
    return typing


def score_synthesis(gen: np.ndarray, ctx: SynthContext, seed: int = 0,
                    nearest: list | None = None) -> dict:
    """The table's figures of ``gen``; ``nearest``, if given, is extended by each shape's
    nearest test shape (its index in ``ctx.test``)."""
    if len(gen) < 2:
        return {"shapes": int(len(gen))}
    m, mats = M.set_metrics(gen, ctx.test, d_rr_nna=ctx.nna_ref, seed=seed,
                            workers=KD_WORKERS)
    ctx.nna_ref = mats["nna_ref_ref"]
    if nearest is not None:
        nearest.extend(int(i) for i in mats["gen_ref"].argmin(1))
    gen_s = M.subsample_sets(gen, NOVELTY_POINTS, seed)
    nov = M.novelty(novelty_matrix(gen_s, ctx.train, density(gen), ctx.train_desc),
                    ctx.copy_threshold)
    return {"shapes": int(len(gen)), **m.scaled(),
            "novelty_mean_nn_e3": 1e3 * float(nov.nearest.mean()),
            "copy_pct": 100 * nov.copy_fraction}


# ---- 4. placement check -----------------------------------------------------------------------

@torch.no_grad()
def placement_check(session, ds, shapes: np.ndarray) -> dict:
    """Shapes with a misplaced part (translation error > MISPLACED_T, or |s / s_gt - 1| >
    MISPLACED_S), per head; a part's input is the AE reconstruction of its normalised grid."""
    models = session.models
    heads = {"geometry_only": (models.localizer_geometry, False)}
    aware = load_aware_localizer(session)
    refiner = models.refiner
    if aware is not None:
        heads["assembly_aware"] = (aware, True)
        if refiner is not None:  # as suggestions are placed; the head alone for comparison
            heads["assembly_aware_unrefined"] = (aware, True)
    res = {name: {"shapes_misplaced": 0, "parts_misplaced": 0, "t_err_mean": 0.0,
                  "s_err_mean": 0.0} for name in heads}
    n_parts = 0
    for sh in shapes:
        parts = np.asarray(list(ds.parts_of_shape(int(sh))))
        vol = prepare_volume(ds.part_grids(parts))
        recon = torch.sigmoid(models.autoencoder.decode(models.autoencoder.encode(vol)))
        placed = ds.placed_grids(parts)
        ctx = np.stack([placed[np.arange(len(parts)) != j].any(0) for j in range(len(parts))])
        ctx_vol = prepare_volume(ctx)
        ctx_fine = torch.from_numpy(ctx)[:, None].float()
        y = models.autoencoder.encode(ctx_vol)
        s_gt = torch.as_tensor(ds.scale[parts], dtype=torch.float32)
        t_gt = torch.as_tensor(ds.translation[parts], dtype=torch.float32)
        n_parts += len(parts)
        for name, (head, uses_y) in heads.items():
            s, t = head(recon, y, ctx_vol) if uses_y else head(recon)
            if name == "assembly_aware" and refiner is not None:
                s, t = refiner.refine(recon, ctx_fine, s, t)
            te = (t - t_gt).norm(dim=1)
            se = (s / s_gt - 1).abs()
            bad = (te > MISPLACED_T) | (se > MISPLACED_S)
            r = res[name]
            r["shapes_misplaced"] += int(bad.any())
            r["parts_misplaced"] += int(bad.sum())
            r["t_err_mean"] += float(te.sum())
            r["s_err_mean"] += float(se.sum())
    for r in res.values():
        r["t_err_mean"] /= max(n_parts, 1)
        r["s_err_mean"] /= max(n_parts, 1)
    return {"shapes": int(len(shapes)), "parts": n_parts, "heads": res}


def model_metrics(session, ds) -> dict:
    """Issue 4's test-split figures re-measured on a bundle (what training records in the
    manifest): PCN IoU and both heads' placement at 64^3 and 32^3, with the ceilings, and the
    implicit decoder's 64^3 IoU on every test part (training measures it on a sample of 32).
    Placed IoU is of the implicit decoder's part, as a suggestion's mesh is placed (training,
    before there is a decoder, measures the PCN reconstruction: ``*placed_iou_voxel`` here)."""
    from .train_pcn import (_part_latents, _voxel_priors, evaluate_decoder, evaluate_placement,
                            prepare_data)

    data = prepare_data(ds)
    aware = load_aware_localizer(session)
    if aware is None:
        raise engine_weights.WeightsError(f"{session.bundle}: no assembly-aware localiser")
    ae, dec = session.models.autoencoder, session.models.decoder
    labels = [ds.label_name(p) for p in range(len(ds.label))]
    out = evaluate_placement(ae, aware, session.models.localizer_geometry, data, data.test, "cpu",
                             refiner=session.models.refiner, decoder=dec, labels=labels)
    z = _part_latents(ae, data, "cpu")
    priors = _voxel_priors(ae, z, "cpu") if dec.cfg.voxel_prior else None
    out["decoder_iou"] = evaluate_decoder(dec, z, data, data.test, "cpu", priors=priors)
    out["decoder_iou_parts"] = int(len(data.test))
    out["manifest"] = manifest_numbers(session.manifest)
    return out


def manifest_numbers(manifest: dict) -> dict:
    """The numeric model figures a bundle's manifest claims (the report's "bundle manifest"
    column)."""
    return {k: v for k, v in manifest.get("metrics", {}).items() if isinstance(v, (int, float))}


MODEL_KEYS = ("pcn_iou", "decoder_iou", "decoder_iou_parts", "placement_translation_error",
              "placement_scale_error", "placed_iou", "placed_iou_voxel", "placed_iou_32",
              "placed_iou_ceiling", "placed_iou_gt_placement", "placed_iou_gt_placement_voxel",
              "geometry_only_placement_translation_error", "geometry_only_placement_scale_error",
              "geometry_only_placed_iou", "geometry_only_placed_iou_32")
# with a placement refiner: the assembly-aware head's own figures, before its corrections
UNREFINED_KEYS = tuple(f"unrefined_{k}" for k in ("placement_translation_error",
                                                  "placement_scale_error", "placed_iou",
                                                  "placed_iou_32"))


def dataset_summary_stale(session, figures: dict) -> bool:
    """Whether the bundle's manifest lacks, or differs from, the dataset ``figures``
    (``train.dataset_figures``) that suggestion rounds read."""
    have = session.manifest.get("dataset") or {}
    return any(have.get(k) != v for k, v in figures.items())


def update_manifest(session, mm: dict | None, command: str, ds, figures: dict | None = None
                    ) -> None:
    """Write re-measured model figures (``mm``, the models section; None when it did not run)
    into the bundle's manifest "metrics" (and into ``mm["manifest"]``), and the training split's
    label frequencies into its "dataset" (what automated synthesis plans label sets from).
    Weights untouched; the file table is rebuilt and verified by load_bundle. Only from the
    dataset the bundle was trained on: its test split is what the manifest's figures mean.
    ``figures``: the dataset's ``train.dataset_figures``, when the caller has them already."""
    from .train import dataset_figures

    want, dataset_hash = session.manifest.get("dataset_hash"), ds.meta.get("hash")
    if not want or dataset_hash != want:
        raise engine_weights.WeightsError(
            f"--update-manifest: the data (hash {str(dataset_hash)[:12]}) is not the dataset "
            f"{session.bundle} was trained on (hash {str(want)[:12]}); manifest left unchanged")
    man = dict(session.manifest)
    man.pop("models", None)
    man.pop("files", None)
    man["dataset"] = {**man.get("dataset", {}), **(figures or dataset_figures(ds))}
    if mm is not None:
        keys = tuple(k for k in MODEL_KEYS if k in mm) + tuple(k for k in UNREFINED_KEYS
                                                               if k in mm)
        metrics = {k: v for k, v in man.get("metrics", {}).items() if k not in UNREFINED_KEYS}
        man["metrics"] = {**metrics, **{k: mm[k] for k in keys}}
        man["metrics_remeasured"] = {"keys": list(keys), "command": command}
    session.manifest = engine_weights.write_manifest(session.bundle, man)
    engine_weights.load_bundle(session.bundle)
    if mm is not None:  # the report's manifest column shows what the bundle now claims
        mm["manifest"] = manifest_numbers(session.manifest)


def load_aware_localizer(session):
    if session.models.assembly_aware:
        return session.models.localizer
    if (session.bundle / "localizer.json").is_file():
        return engine_weights.load_module(session.bundle, "localizer")
    return None


# ---- baselines --------------------------------------------------------------------------------

def baseline_dir(category: str, root: Path = Path("runs")) -> Path:
    return root / category / "baselines"


def baseline_budget(args) -> B.ShapeAEBudget:
    return B.ShapeAEBudget(args.baseline_epochs, args.baseline_gan_steps)


def get_shape_ae(ds, category: str, retrain: bool, budget: B.ShapeAEBudget = BASELINE_BUDGET,
                 directory: Path | None = None) -> tuple[B.ShapeAE, dict, bool]:
    """The whole-shape baseline: ``(model, training info, trained_now)``.

    Training is a training step, not evaluation (our own models are not trained by this
    command either): a cached baseline trained on this dataset (same hash) with the same
    budget is reused; otherwise (caches from before the budget counted work included), or
    with ``retrain``, it is trained and cached."""
    d = directory or baseline_dir(category)
    want = ds.meta.get("hash")
    if not retrain:
        try:
            model, info = B.load_shape_ae(d)
        except engine_weights.WeightsError as exc:
            log(f"no usable cached whole-shape baseline ({exc})")
        else:
            if (info.get("dataset_hash") == want
                    and info.get("budget") == dataclasses.asdict(budget)):
                return model, info, False
            log("the cached whole-shape baseline was trained on other data or budget")
    log(f"training the whole-shape AE baseline: {budget.describe()}")
    model, info = B.train_shape_ae(ds, budget, log=log)
    info = {**info, "dataset_hash": want}
    B.save_baseline(d, "shape_ae", model, model.cfg, info)
    return model, info, True


# ---- worker processes -------------------------------------------------------------------------
# A suggestion round is half single-threaded numpy/scipy (voxelizing, marching cubes, snapping,
# scoring): two processes with one torch thread each keep both cores busy where one process with
# two threads idles one. Every round's seed is its shape's rank, and every round runs on one torch
# thread, in a worker or in this process (torch's CPU kernels round differently by thread
# count, and a last-bit change in a placement moves a mesh), so the split changes nothing.

_WORKER: dict = {}
ROUND_THREADS = 1


def default_workers() -> int:
    return max(1, min(4, os.cpu_count() or 1))


def exit_with_parent() -> None:
    """In a spawned worker: end this process as soon as the one that started it ends. A job is
    half the test shapes' rounds (minutes); a worker whose parent was killed otherwise plays it
    to the end before it finds no one to give it to (session 40: four ran on for up to 50 min)."""
    parent = multiprocessing.parent_process()
    if parent is None:  # not a child of multiprocessing: nothing to watch
        return

    def watch() -> None:
        multiprocessing.connection.wait([parent.sentinel])
        os._exit(1)  # no cleanup to run: the worker's results have no one to go to

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _worker_init(category: str, weights: str, data: str, threads: int,
                 filters: Sequence[str] = ()) -> None:
    exit_with_parent()
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    _WORKER.update(ds=load_dataset(data), session=open_session(category, weights, filters))


def _worker_rounds(psn: str, ranks: list[int], shapes: list[int], bank: PartBank,
                   initial: str = "first") -> tuple[list[dict], float]:
    w, t0 = _WORKER, time.perf_counter()
    out = psn_rounds(w["session"], w["ds"], np.asarray(shapes), psn, bank, ranks, initial)
    return out, time.perf_counter() - t0


def _worker_synth(psn: str, ranks: list[int], shapes: list[int], offset: int = 0,
                  retries: int = 0, start: str = "prior", choose: int = 1
                  ) -> tuple[list[Synthesized | None], float]:
    w, t0 = _WORKER, time.perf_counter()
    out = synth_shapes(w["session"], w["ds"], np.asarray(shapes), psn, ranks, offset, retries,
                       start, choose)
    return out, time.perf_counter() - t0


class Pending:
    """A PSN's rounds over the test shapes, queued: ``result()`` waits for them and gives them
    back in test order; ``seconds`` is then the time the workers spent on them (they run in
    parallel with each other and with this process's own stages). The rounds are played and
    timed once: a second ``result()`` gives the same list back."""

    def __init__(self, chunks: list[list[int]], futures: list, n: int,
                 local: Callable[[], tuple[list, float]] | None = None):
        self.chunks, self.futures, self.n, self.local = chunks, futures, n, local
        self.seconds = 0.0
        self._out: list | None = None

    def result(self) -> list:
        if self._out is not None:
            return self._out
        if self.local is not None:
            self._out, self.seconds = self.local()
            return self._out
        out: list = [None] * self.n
        for c, f in zip(self.chunks, self.futures):
            values, sec = f.result()
            self.seconds += sec
            for r, v in zip(c, values):
                out[r] = v
        self._out = out
        return out


class Workers:
    """Plays PSN rounds over the test shapes in ``n`` processes (or in this one for n = 1),
    shapes interleaved between them. Jobs are queued as soon as they are known, so the workers
    never wait for this process: its own stages (baselines, scoring) run beside them."""

    def __init__(self, n: int, args, session, ds):
        self.n, self.session, self.ds = n, session, ds
        self.pool = None
        if n > 1:
            self.pool = ProcessPoolExecutor(
                n, mp_context=multiprocessing.get_context("spawn"), initializer=_worker_init,
                initargs=(args.category, str(args.weights), str(args.data), ROUND_THREADS,
                          tuple(args.filter)))

    def _submit(self, fn: Callable, local: Callable, psn: str, shapes: np.ndarray,
                *extra) -> Pending:
        if self.pool is None:
            def run_here() -> tuple[list, float]:
                t0 = time.perf_counter()
                with B.torch_threads(ROUND_THREADS):
                    out = local(self.session, self.ds, shapes, psn, *extra)
                return out, time.perf_counter() - t0
            return Pending([], [], len(shapes), run_here)
        ranks = list(range(len(shapes)))
        chunks = [c for c in (ranks[w::self.n] for w in range(self.n)) if c]
        futs = [self.pool.submit(fn, psn, c, [int(shapes[r]) for r in c], *extra)
                for c in chunks]
        return Pending(chunks, futs, len(shapes))

    def rounds(self, psn: str, shapes: np.ndarray, bank: PartBank, initial: str = "first"
               ) -> Pending:
        return self._submit(_worker_rounds,
                            lambda se, ds, sh, p, b, ini: psn_rounds(se, ds, sh, p, b,
                                                                     initial=ini),
                            psn, shapes, bank, initial)

    def synth(self, psn: str, shapes: np.ndarray, offset: int = 0, retries: int = 0,
              start: str = "prior", choose: int = 1) -> Pending:
        return self._submit(_worker_synth,
                            lambda se, ds, sh, p, off, rt, sr, ch: synth_shapes(
                                se, ds, sh, p, offset=off, retries=rt, start=sr, choose=ch),
                            psn, shapes, offset, retries, start, choose)

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(cancel_futures=True)
            self.pool = None


# ---- the run ----------------------------------------------------------------------------------

@dataclass
class RunState:
    """What every section of one evaluation run shares."""
    args: argparse.Namespace
    ds: object
    session: object
    psns: list[str]
    shapes: np.ndarray          # the test shapes evaluated
    result: dict
    timings: dict
    retr: B.Retrieval | None = None
    bank: PartBank | None = None
    workers: Workers | None = None
    baseline: tuple | None = None  # the whole-shape baseline: (autoencoder, info, trained)

    def lap(self, name: str, t0: float) -> None:
        self.timings[name] = time.perf_counter() - t0
        log(f"{name}: {self.timings[name]:.1f} s")

    def worker_time(self, name: str, pending: Pending) -> None:
        self.timings[f"workers_{name}"] = pending.seconds
        log(f"{name}: {pending.seconds:.1f} s of worker time")


def run(args) -> dict:
    t_start = time.perf_counter()
    n = args.n or (N_QUICK if args.quick else N_FULL)
    torch.manual_seed(0)
    ds = load_dataset(args.data)
    session = open_session(args.category, args.weights, args.filter)
    figures = None
    if args.update_manifest:
        from .train import dataset_figures

        figures = dataset_figures(ds)
    if figures is not None and dataset_summary_stale(session, figures):
        # The rounds read the manifest's dataset summary (label frequencies, overlap limits):
        # write it before they run, so that this run scores the bundle as it will ship.
        update_manifest(session, None, command_line(args), ds, figures)
        log(f"dataset summary of {session.bundle / 'manifest.json'} brought up to date first")
        session = open_session(args.category, args.weights, args.filter)
    psns = [p for p in (args.psn or session.psn_kinds) if p in session.psn_kinds]
    result: dict = {"category": args.category, "n": int(n), "psns": psns,
                    "weights": str(args.weights), "data": str(args.data),
                    "dataset_hash": ds.meta.get("hash"), "bundle": session.manifest.get("name"),
                    "trained_on_hash": session.manifest.get("dataset_hash"),
                    "command": command_line(args)}
    result["rules"] = {"max_overlap": MAX_OVERLAP, "box_tolerance": BOX_TOLERANCE,
                       "misplaced_translation": MISPLACED_T, "misplaced_scale": MISPLACED_S,
                       "synthesis_retries": int(getattr(args, "synthesis_retries", 0)),
                       "synthesis_start": getattr(args, "synthesis_start", "prior"),
                       "synthesis_choose": int(getattr(args, "synthesis_choose", 1)),
                       "synthesis_pool": int(getattr(args, "synthesis_pool", 1)),
                       "initial_part": getattr(args, "initial_part", "first")}
    st = RunState(args, ds, session, psns, ds.test_shapes[:n], result, {})
    sections = set(args.sections.split(","))
    if "synthesis" in sections:
        # Before any round starts: a training run (no cached baseline) has the cores to itself,
        # and its time is reported apart from the evaluation's.
        t0 = time.perf_counter()
        st.baseline = get_shape_ae(ds, args.category, args.train_baselines,
                                   baseline_budget(args),
                                   Path(args.baseline_dir) if args.baseline_dir else None)
        if st.baseline[2]:
            st.lap("baseline_training", t0)
    if {"diversity", "synthesis"} & sections:
        st.workers = Workers(args.workers, args, session, ds)
        result["workers"] = args.workers
        try:
            # Every PSN job is queued first, syntheses before rounds: this process scores the
            # syntheses (and plays the baselines) while the workers go on with the rounds.
            grown = np.tile(st.shapes, args.synthesis_pool)  # the pool: rank k + n r
            syn_jobs = {psn: [st.workers.synth(psn, grown, SEED_STRIDE * j,
                                               args.synthesis_retries, args.synthesis_start,
                                               args.synthesis_choose)
                              for j in range(args.synthesis_seeds)]
                        for psn in psns} if "synthesis" in sections else {}
            div_jobs = {}
            if "diversity" in sections:
                t0 = time.perf_counter()
                st.bank = build_bank(ds)
                result["thresholds"] = {"vd_cd": st.bank.vd_threshold,
                                        "vq_cd": st.bank.vq_threshold}
                st.lap("part_bank", t0)
                div_jobs = {psn: st.workers.rounds(psn, st.shapes, st.bank, args.initial_part)
                            for psn in psns}
            t0 = time.perf_counter()
            st.retr = B.Retrieval(ds, session.models.autoencoder,
                                  max_per_shape=args.retrieval_pairs_per_shape)
            st.lap("retrieval_index", t0)
            # Beside the workers this process keeps to one torch thread (two cores, two workers).
            with B.torch_threads(1 if st.workers.pool is not None else torch.get_num_threads()):
                div = diversity_baselines(st) if "diversity" in sections else None
                syn = synthesis_section(st, syn_jobs) if "synthesis" in sections else None
                if div is not None:
                    result["diversity"] = diversity_section(st, div_jobs, div)
                if syn is not None:
                    result["synthesis"] = syn
        finally:
            st.workers.close()
    if "placement" in sections:
        t0 = time.perf_counter()
        result["placement"] = placement_check(session, ds, st.shapes)
        st.lap("placement", t0)
    if "models" in sections:
        t0 = time.perf_counter()
        result["models"] = model_metrics(session, ds)
        st.lap("models", t0)
    if args.update_manifest:
        update_manifest(session, result.get("models"), result["command"], ds, figures)
        log(f"updated {session.bundle / 'manifest.json'}")
    st.timings["total"] = time.perf_counter() - t_start
    result["timings_s"] = st.timings
    return result


def diversity_baselines(st: RunState) -> dict:
    """The diversity rows this process plays itself: part retrieval and the test parts."""
    div = {}
    t0 = time.perf_counter()
    ini = st.args.initial_part
    div["retrieval"] = summarise_rounds(
        retrieval_rounds(st.retr, st.ds, st.shapes, st.bank, ini), N_SUGGESTIONS)
    st.lap("diversity_retrieval", t0)
    t0 = time.perf_counter()
    div["test_parts"] = summarise_rounds(ground_truth_rounds(st.ds, st.shapes, st.bank, ini),
                                         N_SUGGESTIONS)
    st.lap("diversity_test_parts", t0)
    return div


def diversity_section(st: RunState, jobs: dict[str, Pending], baselines: dict) -> dict:
    div = {}
    for psn in st.psns:
        div[psn] = summarise_rounds(jobs[psn].result(), N_SUGGESTIONS)
        st.worker_time(f"diversity_{psn}", jobs[psn])
    return {**div, **baselines}


def synthesis_section(st: RunState, jobs: dict[str, list[Pending]]) -> dict:
    args, ds, n = st.args, st.ds, len(st.shapes)
    t0 = time.perf_counter()
    ctx = synth_context(ds, st.shapes)
    st.result["copy_threshold_cd"] = ctx.copy_threshold
    st.lap("synthesis_context", t0)
    syn = {}
    t0 = time.perf_counter()
    factor = int(getattr(args, "synthesis_pool", 1))  # shapes grown per shape scored
    grown = np.tile(st.shapes, factor)
    syn["retrieval"] = score_synthesis(keep_spread_points(synth_retrieval(st.retr, ds, grown), n),
                                       ctx)
    st.lap("synthesis_retrieval", t0)
    t0 = time.perf_counter()
    rng = np.random.default_rng(1)
    train_pick = rng.choice(ds.train_shapes, min(n, len(ds.train_shapes)), replace=False)
    syn["training_set"] = score_synthesis(test_points(ds, train_pick), ctx)
    st.lap("synthesis_training_set", t0)
    d_train = None  # every training shape against the test shapes, computed once for both uses
    if args.synthesis_seeds > 1:  # the seed spread's yardstick: the data's own spread
        t0 = time.perf_counter()
        d_train = M.chamfer_matrix(ctx.train_full, ctx.test, workers=KD_WORKERS)
        syn["training_set"]["draws"] = reference_draws(
            ctx.train_full, ctx.test, n, target_cov=TARGET_COV, d=d_train)
        st.lap("synthesis_training_set_draws", t0)
    t0 = time.perf_counter()
    ae, info, trained = st.baseline
    meshes, empty = B.sample_shape_meshes(ae, n * factor, seed=0)
    gen = keep_spread_points(np.stack([shape_points([m], seed=k) for k, m in enumerate(meshes)]),
                             n)
    syn["imnet_baseline"] = {**score_synthesis(gen, ctx), "empty_decodes": empty,
                             "training": info, "trained_in_this_run": trained}
    st.lap("synthesis_imnet_baseline", t0)
    typing = synthesis_typing(st, ctx, d_train)
    psn_rows = {}
    # --save-shapes: every point set scored, for looking at shapes one by one afterwards
    saved = {"test": ctx.test, "test_shapes": np.asarray(st.shapes),
             "training_set_shapes": np.asarray(train_pick)}

    def save(name: str, sets: list[Synthesized | None], points: np.ndarray) -> None:
        saved[name], saved[f"{name}_ok"] = points, np.array([x is not None for x in sets])

    for psn in st.psns:
        first, *more = jobs[psn]
        grown_sets = first.result()
        sets = keep_spread(grown_sets, n)
        gen, failed = stack_synthesized(sets)
        failed_in_pool = pool_failures(grown_sets, n)
        save(f"{psn}_0", sets, gen)
        st.worker_time(f"synthesis_{psn}", first)
        t0 = time.perf_counter()
        nearest: list[int] = []  # every seed set's shapes' nearest test shapes, for the types
        kept = [x for x in sets if x is not None]
        psn_rows[psn] = {**score_synthesis(gen, ctx, nearest=nearest), "failed": failed,
                         **failed_in_pool, "parts_off": parts_off(sets)}
        st.lap(f"synthesis_{psn}_scoring", t0)
        if more:
            runs, pool = [psn_rows[psn]], [gen]
            for j, job in enumerate(more, 1):
                got = keep_spread(job.result(), n)
                pool.append(stack_synthesized(got)[0])
                save(f"{psn}_{j}", got, pool[-1])
                runs.append(score_synthesis(pool[-1], ctx, nearest=nearest))
                kept += [x for x in got if x is not None]
            st.timings[f"workers_synthesis_{psn}_seeds"] = sum(j.seconds for j in more)
            psn_rows[psn]["seeds"] = seed_spread(runs)
            t0 = time.perf_counter()
            # Random n-subsets of all the seed sets' shapes, drawn as the training set's are:
            # the method's expected figure, with a spread that compares like for like.
            psn_rows[psn]["seeds"]["pool_draws"] = reference_draws(
                np.concatenate(pool), ctx.test, n, target_cov=TARGET_COV)
            st.lap(f"synthesis_{psn}_pool_draws", t0)
        if typing is not None and len(nearest) == len(kept):  # (a set under 2 shapes: unscored)
            psn_rows[psn]["part_types"] = typing.figures([x.codes for x in kept],
                                                         [x.boxes for x in kept], nearest)
    if getattr(args, "save_shapes", None):
        Path(args.save_shapes).parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(args.save_shapes, **{k: np.asarray(v, np.float32)
                                                 if v.dtype.kind == "f" else v
                                                 for k, v in saved.items()})
        log(f"wrote the scored point sets to {args.save_shapes}")
    # the PSNs first, as the tables list them
    return {**psn_rows, **syn}


def spec_view(r: dict) -> dict:
    """The issue's JSON shape (paper scalings: ED/CD/EMD x 10^2, MMD x 10^3, JSD x 10^2, COV and
    1-NNA in percent, novelty as mean nearest-training CD x 10^3); everything measured, with
    thresholds and timings, stays under "details"."""
    div, syn, pl = r.get("diversity", {}), r.get("synthesis", {}), r.get("placement")
    out = {"category": r["category"],
           "diversity": {k: {"ed": v.get("ed"), "cd": v.get("cd_e2"), "emd": v.get("emd_e2")}
                         for k, v in div.items()},
           "counts": {k: {c: v.get(c) for c in ("vd", "sd", "vq", "pq")} for k, v in div.items()},
           "synthesis": {k: {"cov": v.get("cov_pct"), "mmd": v.get("mmd_e3"),
                             "jsd": v.get("jsd_e2"), "nna": v.get("nna_pct"),
                             "novelty": v.get("novelty_mean_nn_e3"),
                             "copies_pct": v.get("copy_pct")} for k, v in syn.items()}}
    if pl:
        # the two heads; the refiner's "head alone" row stays in the details
        out["placement_failures"] = {k: v["shapes_misplaced"] for k, v in pl["heads"].items()
                                     if k in ("assembly_aware", "geometry_only")}
    out["details"] = r
    return out


def merge_seeds(full: dict, seeds: dict, seeds_command: str) -> dict:
    """A full evaluation's result (its JSON's "details") with a seeds run's spreads merged into
    its synthesis section: each PSN's "seeds" and the training set's "draws". The seeds run must
    be of the same category, bundle and dataset, and its first seed set must reproduce the full
    run's table (same engine), or the merged block would mix two measurements."""
    for key in ("category", "weights", "dataset_hash"):
        if full.get(key) != seeds.get(key):
            raise ValueError(f"seeds run and full run differ in {key}: "
                             f"{seeds.get(key)!r} vs {full.get(key)!r}")
    f_syn, s_syn = full.get("synthesis", {}), seeds.get("synthesis", {})
    merged = [k for k, v in s_syn.items() if "seeds" in v]
    if not merged:
        raise ValueError("the seeds run has no seed spread (run it with --synthesis-seeds K > 1)")
    for k in merged:
        if k not in f_syn:
            raise ValueError(f"the full run has no synthesis row for {k}")
        for key in SPREAD_KEYS:
            if not np.isclose(f_syn[k][key], s_syn[k][key]):
                raise ValueError(f"{k}: the seeds run's first set gives {key} "
                                 f"{s_syn[k][key]:g}, the full run {f_syn[k][key]:g}; "
                                 "re-run the full evaluation on this engine first")
    out = json.loads(json.dumps(full))
    for k in merged:
        out["synthesis"][k]["seeds"] = s_syn[k]["seeds"]
    if "draws" in s_syn.get("training_set", {}):
        out["synthesis"].setdefault("training_set", {})["draws"] = s_syn["training_set"]["draws"]
    # seeds runs of one PSN each add up: every PSN keeps the command that measured its spread
    out["seeds_commands"] = {**seeds_commands(full), **{k: seeds_command for k in merged}}
    out.pop("seeds_command", None)
    return out


def command_line(args) -> str:
    parts = ["python -m weights_tools evaluate", f"--category {args.category}",
             f"--weights {args.weights}", f"--data {args.data}"]
    if args.json:
        parts.append(f"--json {args.json}")
    if args.quick:
        parts.append("--quick")
    if args.n:
        parts.append(f"--n {args.n}")
    for p in args.psn or []:
        parts.append(f"--psn {p}")
    if args.sections != DEFAULT_SECTIONS:
        parts.append(f"--sections {args.sections}")
    if getattr(args, "synthesis_seeds", 1) > 1:
        parts.append(f"--synthesis-seeds {args.synthesis_seeds}")
    if getattr(args, "synthesis_retries", 0):
        parts.append(f"--synthesis-retries {args.synthesis_retries}")
    if getattr(args, "synthesis_choose", 1) != 1:
        parts.append(f"--synthesis-choose {args.synthesis_choose}")
    if getattr(args, "synthesis_pool", 1) != 1:
        parts.append(f"--synthesis-pool {args.synthesis_pool}")
    if getattr(args, "initial_part", "first") != "first":
        parts.append(f"--initial-part {args.initial_part}")
    if getattr(args, "synthesis_start", "prior") != "prior":
        parts.append(f"--synthesis-start {args.synthesis_start}")
    for item in getattr(args, "filter", ()):
        parts.append(f"--filter {item}")
    if getattr(args, "merge_into", None):
        parts.append(f"--merge-into {args.merge_into}")
    if args.train_baselines:
        parts.append("--train-baselines")
    if args.baseline_epochs != BASELINE_BUDGET.epochs:
        parts.append(f"--baseline-epochs {args.baseline_epochs}")
    if args.baseline_gan_steps != BASELINE_BUDGET.gan_steps:
        parts.append(f"--baseline-gan-steps {args.baseline_gan_steps}")
    if getattr(args, "update_manifest", False):
        parts.append("--update-manifest")
    if args.report:
        parts.append("--report")
    return " ".join(parts)


def parse(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m weights_tools evaluate",
                                description="The paper's evaluation for one category.")
    p.add_argument("--category", required=True)
    p.add_argument("--weights", required=True, help="bundle folder (diverse_parts/weights/chair)")
    p.add_argument("--data", required=True, help="dataset folder (data/chair)")
    p.add_argument("--json", help="write the results here")
    p.add_argument("--report", action="store_true", help="update docs/RESULTS.md's section")
    p.add_argument("--results", default="docs/RESULTS.md")
    p.add_argument("--quick", action="store_true", help=f"{N_QUICK} items instead of {N_FULL}")
    p.add_argument("--n", type=int, help="items per section (overrides --quick)")
    p.add_argument("--psn", action="append", help="only these PSNs (repeatable)")
    p.add_argument("--sections", default=DEFAULT_SECTIONS,
                   help="comma-separated: diversity, synthesis, placement, models")
    p.add_argument("--train-baselines", action="store_true",
                   help="retrain the whole-shape baseline even when one trained on this dataset "
                   "with this budget is cached")
    p.add_argument("--baseline-epochs", type=int, default=BASELINE_BUDGET.epochs,
                   help="the whole-shape baseline's training budget: its autoencoder's epochs")
    p.add_argument("--baseline-gan-steps", type=int, default=BASELINE_BUDGET.gan_steps,
                   help="... and its latent GAN's generator steps")
    p.add_argument("--update-manifest", action="store_true",
                   help="write the models section's figures (when it runs) and the training "
                   "split's label frequencies into the bundle's manifest")
    p.add_argument("--baseline-dir", help="where the trained whole-shape baseline is cached "
                   "(default runs/<category>/baselines)")
    p.add_argument("--retrieval-pairs-per-shape", type=int, default=None)
    p.add_argument("--synthesis-seeds", type=int, default=1, metavar="K",
                   help="play each PSN's synthesis K times, round seeds offset by "
                   f"{SEED_STRIDE} each time, and report each figure's mean and spread (the "
                   "main table stays the first run's)")
    p.add_argument("--synthesis-retries", type=int, default=0, metavar="R",
                   help="grow a synthesized shape again, up to R times, while a part is left "
                   "off the rest, as the add-on's generate does (default 0: the paper's loop, "
                   "every shape grown once, which the tables report)")
    p.add_argument("--synthesis-choose", type=int, default=1, metavar="N",
                   help="each synthesis round shows N suggestions and keeps one at random, as "
                   "an artist choosing among the sidebar's would (default 1: the round's "
                   "first pick, an ordinary sample of the PSN)")
    p.add_argument("--synthesis-pool", type=int, default=1, metavar="F",
                   help="grow F times as many shapes as are scored and keep the farthest-first "
                   "spread of them (engine/spread.py, as generate --pool does), for the PSNs "
                   "and both baselines alike (default 1: every shape grown is scored, the "
                   "paper's random batch)")
    p.add_argument("--save-shapes", metavar="FILE.npz",
                   help="write the synthesis section's point sets (test shapes, each PSN's "
                   "seed sets as <psn>_<j>, with <psn>_<j>_ok marking the ranks that grew) "
                   "to this file")
    p.add_argument("--initial-part", choices=INITIAL_PARTS, default="first",
                   help="which part of each test shape a suggestion round starts from: the "
                   "first label's (default: seat, body) or any of its parts, drawn per round")
    p.add_argument("--synthesis-start", choices=SYNTH_STARTS, default="prior",
                   help="where synthesized shapes' initial parts come from: drawn from the "
                   "latent prior (default, the paper's loop), a training shape's first part "
                   "at its true placement (train: takes the prior out of the figures), or "
                   "that part decoded from its own code at that placement (decoded: the "
                   "decoder's share of the prior's)")
    p.add_argument("--merge-into", metavar="FULL.json",
                   help="with --synthesis-seeds: merge this run's seed spreads (and the training "
                   "set's draws) into a full evaluation's JSON, rewrite it, and with --report "
                   "render its block from the merged result")
    p.add_argument("--filter", action="append", default=[], metavar="FIELD=VALUE",
                   help="set a field of the rounds' FilterConfig (repeatable), e.g. "
                   "contact_shell=true; default: the add-on's own")
    p.add_argument("--workers", type=int, default=default_workers(),
                   help="processes playing the suggestion rounds (default: the CPU count, at "
                   "most 4; 1 plays them in this process)")
    return p.parse_args(argv)


def main(argv: list[str]) -> int:
    args = parse(argv)
    if args.synthesis_retries < 0:
        print(f"evaluate: --synthesis-retries must be >= 0, got {args.synthesis_retries}",
              file=sys.stderr)
        return 2
    if not 1 <= args.synthesis_choose <= pipeline.MAX_N:
        print(f"evaluate: --synthesis-choose must be 1..{pipeline.MAX_N}, got "
              f"{args.synthesis_choose}",
              file=sys.stderr)
        return 2
    if not 1 <= args.synthesis_pool <= MAX_POOL:
        print(f"evaluate: --synthesis-pool must be 1..{MAX_POOL}, got {args.synthesis_pool}",
              file=sys.stderr)
        return 2
    if args.merge_into and (args.synthesis_seeds < 2 or not Path(args.merge_into).is_file()):
        print("evaluate: --merge-into needs --synthesis-seeds K > 1 and an existing full "
              f"evaluation JSON ({args.merge_into})", file=sys.stderr)
        return 2
    try:
        filter_config(args.filter)
        baseline_budget(args)
    except ValueError as exc:
        print(f"evaluate: {exc}", file=sys.stderr)
        return 2
    try:
        result = run(args)
    except (engine_weights.WeightsError, FileNotFoundError) as exc:
        print(f"evaluate: {exc}", file=sys.stderr)
        return 2
    text = json.dumps(spec_view(result), indent=1, default=float)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(text + "\n")
    else:
        print(text)
    if args.merge_into:
        try:
            result = merge_seeds(json.loads(Path(args.merge_into).read_text())["details"],
                                 result, result["command"])
        except (ValueError, KeyError) as exc:
            print(f"evaluate: cannot merge into {args.merge_into}: {exc}", file=sys.stderr)
            return 2
        Path(args.merge_into).write_text(json.dumps(spec_view(result), indent=1,
                                                    default=float) + "\n")
        log(f"merged the seed spreads into {args.merge_into}")
    if args.report:
        only_models = not any(k in result for k in ("diversity", "synthesis", "placement"))
        update_results(Path(args.results), args.category + (" models" if only_models else ""),
                       result)
        log(f"updated {args.results} (section {args.category})")
    return 0
