"""Candidate filtering and diverse selection (beyond the paper).

More candidates are sampled than asked for; the ones that duplicate another, overlap the
assembly heavily or float away from it are dropped, and the n most diverse of the rest are kept
by farthest-point selection in latent space. Each filter's firing count is reported.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage


@dataclass
class FilterConfig:
    max_overlap: float = 0.15      # fraction of the part's volume inside the assembly
    contact_voxels: int = 1        # at 32^3: the part must come this close to the assembly
    # (or within the snap's reach, see contact_reach)
    min_latent_distance: float = 0.05  # per-dimension RMS distance below which two are duplicates
    # The voxel decoder is soft on thin parts (legs, slats): count a cell from this probability.
    occupancy: float = 0.3
    # Contact snap (engine/contact.py): a meshed part within this many 64^3 voxels of the
    # assembly is moved onto it, if it then overlaps by at most snap_overlap. 0 disables.
    snap_voxels: float = 4.0
    snap_overlap: float = 0.10
    # The snap counts a part's pieces as its mesh's connected surfaces, each the cells it
    # passes through: a bar thinner than a voxel holds no voxel centre, so on the solid grid
    # stretchers and spokes broke legs into pieces "touching nothing", and rounds held those
    # legs back (docs/RESULTS.md, sessions 32-34); and cells 26-adjacent across a gap under a
    # voxel joined an arm's rest to a post it floats above (session 35). The gap and the move
    # stay on the solid grid, as the evaluation's positioning check judges. False: pieces on
    # the solid grid.
    contact_shell: bool = True

    def contact_reach(self) -> int:
        """How far (dilation steps at 32^3) a candidate counts as touching: ``contact_voxels``
        (1: adjacent), plus the empty voxels the mesh snap closes (``snap_voxels`` at 64^3 is
        half as many at 32^3). Why: a candidate the snap would move onto the assembly is not
        floating, and dropping it left automated rounds with no legs that pass (chairs: 11 of
        71 parts fell back)."""
        return self.contact_voxels + math.ceil(self.snap_voxels / 2)

    def fine_contact_reach(self) -> int:
        """``contact_reach`` on the 64^3 shape grid: twice the 32^3 contact, plus the snap."""
        return 2 * self.contact_voxels + math.ceil(self.snap_voxels)


@dataclass
class FilterStats:
    candidates: int = 0
    duplicate: int = 0
    overlap: int = 0
    floating: int = 0
    order: int = 0     # on the wrong side (above or below) of a present part, see misordered
    label: int = 0
    empty: int = 0
    kept: int = 0
    fallback: int = 0  # returned although filtered out, because too few candidates passed
    detached: int = 0  # passed at 32^3 but its mesh does not reach the assembly: held back
    implausible: int = 0  # passed (and kept), but unlike every real part of its label (part bank)
    undersized: int = 0   # meshed smaller than the part bank's floor for its label: held back

    def as_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class CandidateScores:
    overlap: np.ndarray          # [m] fraction of part volume inside the assembly
    contact: np.ndarray          # [m] bool: touches the assembly
    volume: np.ndarray           # [m] occupied voxels of the placed part
    reasons: list[str] = field(default_factory=list)
    # [m] each candidate's overlap limit (by its label, see overlap_limits); None: max_overlap
    limit: np.ndarray | None = None
    # [m] bool: above or below a present part against the training split's order (misordered)
    misordered: np.ndarray | None = None
    # [m] bool: farther from every real part of its label than the bank's threshold
    # (models/part_bank.py); ranked after the plausible ones that pass
    implausible: np.ndarray | None = None

    def overlaps(self, cfg: FilterConfig) -> np.ndarray:
        """[m] bool: overlapping the assembly by more than the candidate's limit."""
        return self.overlap > (cfg.max_overlap if self.limit is None else self.limit)


def overlap_limits(labels: list[str], learned: dict[str, float], cfg: FilterConfig
                   ) -> np.ndarray:
    """[m] overlap limit of candidates labelled ``labels``: the bundle's ``learned`` limit of the
    label (how far its real parts pass into the rest of their shape: wing roots through a
    fuselage), never stricter than ``cfg.max_overlap``."""
    return np.array([max(cfg.max_overlap, float(learned.get(lb, 0.0))) for lb in labels])


def misordered(labels: Sequence[str], heights: np.ndarray,
               present: Mapping[str, Sequence[float]], above: Mapping[str, Sequence[str]]
               ) -> np.ndarray:
    """[m] bool: candidate k, labelled ``labels[k]`` with its box centre at height
    ``heights[k]`` (shape frame, z up), is not above every present part of a label its label
    sits above in the training split (``above``, the manifest's "label_above"), or not below
    every present part of a label that sits above its own. ``present``: label -> box centre
    heights of the assembly's parts."""
    out = np.zeros(len(labels), dtype=bool)
    for k, (lb, h) in enumerate(zip(labels, np.asarray(heights, dtype=float))):
        below = [z for b in above.get(lb, ()) for z in present.get(b, ())]
        over = [z for a, bs in above.items() if lb in bs for z in present.get(a, ())]
        out[k] = (bool(below) and h <= max(below)) or (bool(over) and h >= min(over))
    return out


def placement_scores(placed: np.ndarray, assembly: np.ndarray, cfg: FilterConfig,
                     reach: int | None = None) -> CandidateScores:
    """Scores of placed candidates ``[m, R, R, R]`` (probabilities) against the assembly grid;
    ``reach``: dilation steps that count as touching (default ``cfg.contact_reach()``, 32^3)."""
    occ = placed >= cfg.occupancy
    vol = occ.reshape(len(occ), -1).sum(1)
    inside = (occ & assembly[None]).reshape(len(occ), -1).sum(1)
    overlap = np.where(vol > 0, inside / np.maximum(vol, 1), 0.0)
    if assembly.any():
        near = ndimage.binary_dilation(
            assembly, iterations=cfg.contact_reach() if reach is None else reach)
        contact = (occ & near[None]).reshape(len(occ), -1).any(1)
    else:
        contact = np.ones(len(occ), dtype=bool)  # nothing to touch yet
    return CandidateScores(overlap=overlap, contact=contact, volume=vol)


def select_diverse(latents: np.ndarray, n: int, scores: CandidateScores, cfg: FilterConfig,
                   allowed: np.ndarray | None = None, existing: np.ndarray | None = None,
                   ) -> tuple[list[int], FilterStats]:
    """Indices of the ``n`` candidates to show, and how often each filter fired.

    ``allowed`` masks candidates out (a requested label); ``existing`` are latents already shown
    (a reroll must differ from them). Candidates failing a filter are used, best first, only when
    too few pass; ``FilterStats.fallback`` counts those.
    """
    m = len(latents)
    stats = FilterStats(candidates=m)
    ok = np.ones(m, dtype=bool)
    empty = scores.volume == 0
    stats.empty = int(empty.sum())
    ok &= ~empty
    if allowed is not None:
        stats.label = int((ok & ~allowed).sum())
        ok &= allowed
    too_deep = scores.overlaps(cfg)
    over = ok & too_deep
    stats.overlap = int(over.sum())
    ok &= ~over
    floating = ok & ~np.asarray(scores.contact, dtype=bool)
    stats.floating = int(floating.sum())
    ok &= ~floating
    wrong_side = (np.zeros(m, dtype=bool) if scores.misordered is None
                  else np.asarray(scores.misordered, dtype=bool))
    stats.order = int((ok & wrong_side).sum())
    ok &= ~wrong_side

    dim = latents.shape[1]
    chosen: list[int] = []
    ref = [] if existing is None else [e for e in np.asarray(existing)]

    def min_dist(i: int) -> float:
        others = ref + [latents[j] for j in chosen]
        if not others:
            return np.inf
        d = np.linalg.norm(np.asarray(others) - latents[i], axis=1) / np.sqrt(dim)
        return float(d.min())

    implausible = (np.zeros(m, dtype=bool) if scores.implausible is None
                   else np.asarray(scores.implausible, dtype=bool))
    dup = set()

    def farthest(pool: list[int]) -> None:
        while pool and len(chosen) < n:
            # Farthest-point selection; the first pick (nothing to compare with) is the first
            # candidate, i.e. an ordinary sample of the PSN.
            dists = [min_dist(i) for i in pool]
            best = int(np.argmax(dists))
            if dists[best] < cfg.min_latent_distance:
                dup.update(pool)  # everything left duplicates something shown
                break
            chosen.append(pool.pop(best))
            for i in list(pool):
                if min_dist(i) < cfg.min_latent_distance:
                    dup.add(i)
                    pool.remove(i)

    # Passing parts like some real part first; farthest-point picks extremes, and without the
    # tier it reached the melted ones as soon as the first pick was held back.
    farthest([i for i in range(m) if ok[i] and not implausible[i]])
    like_real = len(chosen)
    farthest([i for i in range(m) if ok[i] and implausible[i]])
    stats.implausible = len(chosen) - like_real
    stats.duplicate = len(dup)
    stats.kept = len(chosen)
    if len(chosen) < n:
        # Too few passed: fill with the least bad of the rest, farthest first, never empty;
        # a wanted label (requested, or one the assembly lacks) before any placement concern,
        # and a part on the wrong side of the assembly last of those; a part like no real one
        # after the placement concerns.
        rest = [i for i in range(m) if i not in chosen and not empty[i]]
        rest.sort(key=lambda i: (allowed is not None and not allowed[i], bool(wrong_side[i]),
                                 bool(too_deep[i]), not scores.contact[i],
                                 bool(implausible[i]), -min_dist(i)))
        for i in rest[: n - len(chosen)]:
            chosen.append(i)
            stats.fallback += 1
    return chosen, stats
