"""Keep the shapes of a batch that differ most from each other (beyond the paper).

Random syntheses repeat themselves: two draws near one mode of the model give two nearly equal
chairs, and a batch of 100 then shows fewer designs than it could. Growing more shapes than
asked (a *pool*) and keeping a farthest-first spread of them, by the Chamfer distance between
their surfaces, keeps one of each near-duplicate group and lets the rest of the batch reach
further. How much that covers of a test set depends on the data (docs/RESULTS.md, session 47:
100 kept of 200 cover about 7 points more of it than 100 random ones on our chairs and
airplanes, and 3 fewer on our guitars, whose shapes come in tight groups; real shapes alike).

Pure numpy/scipy: the evaluation and the add-on's batch generation call the same functions.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.spatial import cKDTree

# Points per shape for the spread's distances: at 512 the kept set is the 2048-point one's
# to within the seed spread (session 47), at a sixteenth of the cost.
SPREAD_POINTS = 512
MAX_POOL = 8  # shapes grown per shape kept, at most


def surface_samples(meshes: Sequence[tuple[np.ndarray, np.ndarray]], count: int,
                    rng: np.random.Generator) -> np.ndarray:
    """``count`` points area-weighted on the union of the meshes' triangles."""
    tris = np.concatenate([np.asarray(v, np.float64)[np.asarray(f)] for v, f in meshes])
    area = 0.5 * np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1)
    if not area.sum() > 0:
        raise ValueError("surface samples of meshes without area")
    which = rng.choice(len(tris), count, p=area / area.sum())
    r1, r2 = rng.random(count), rng.random(count)
    flip = r1 + r2 > 1  # fold the square onto the triangle: uniform barycentrics
    r1[flip], r2[flip] = 1 - r1[flip], 1 - r2[flip]
    t = tris[which]
    return t[:, 0] + r1[:, None] * (t[:, 1] - t[:, 0]) + r2[:, None] * (t[:, 2] - t[:, 0])


def normalise_points(p: np.ndarray) -> np.ndarray:
    """Bounding box centred at the origin, longest side 1 (the shape frame): shapes are
    compared by form, not by where or how large they were built."""
    lo, hi = p.min(0), p.max(0)
    return (p - (lo + hi) / 2) / float((hi - lo).max())


def shape_points(meshes: Sequence[tuple[np.ndarray, np.ndarray]], count: int = SPREAD_POINTS,
                 seed: int = 0) -> np.ndarray:
    """A shape's surface points (its parts' meshes together), normalised."""
    return normalise_points(surface_samples(meshes, count, np.random.default_rng(seed)))


def chamfer_matrix(sets: Sequence[np.ndarray]) -> np.ndarray:
    """Symmetric ``[n, n]`` Chamfer distances (squared, both directions' means summed, as the
    evaluation's CD) between equal-size point sets. One KD-tree per set, queried once with every
    set's points stacked."""
    sets = [np.asarray(s, np.float64) for s in sets]
    n = len(sets)
    if n == 0:
        return np.zeros((0, 0))
    size = len(sets[0])
    if size == 0 or any(len(s) != size for s in sets):
        raise ValueError("chamfer_matrix wants non-empty point sets of one size")
    flat = np.concatenate(sets)
    to = np.empty((n, n))  # to[i, j]: mean squared distance from set j's points to set i
    for i, s in enumerate(sets):
        d, _ = cKDTree(s).query(flat)
        to[i] = (d * d).reshape(n, size).mean(1)
    out = to + to.T
    np.fill_diagonal(out, 0.0)
    return out


def farthest_first(d: np.ndarray, k: int, start: Sequence[int] = ()) -> list[int]:
    """``k`` indices of a farthest-first traversal of the distance matrix ``d``, from its medoid
    (the shape nearest all others: starting from an outlier would keep one more outlier), or
    going on from the shapes ``start`` (kept first, in their order). Each next pick is the shape
    farthest from every one already kept; ties go to the lower index, so the pick is
    deterministic."""
    n = len(d)
    if not 0 <= k <= n or len(start) > k:
        raise ValueError(f"cannot keep {k} of {n} shapes")
    if k == 0:
        return []
    kept = [int(i) for i in start] or [int(d.sum(1).argmin())]
    gap = d[kept].min(0)
    gap[kept] = -np.inf
    for _ in range(k - len(kept)):
        j = int(gap.argmax())
        kept.append(j)
        gap = np.minimum(gap, d[j])
        gap[kept] = -np.inf
    return kept


def spread_pick(point_sets: Sequence[np.ndarray], k: int,
                whole: Sequence[bool] | None = None) -> list[int]:
    """Which ``k`` of the shapes (their ``shape_points``) to keep, in the pool's order.

    ``whole``: per shape, False where it has a fault (a part off the rest, or like no real
    one). The spread is then taken among the whole shapes alone, and faulty ones only fill a
    pool with fewer than ``k`` whole shapes (farthest-first from the whole ones): a broken
    shape lies far from the rest, so a spread of everything would prefer it."""
    n = len(point_sets)
    if k >= n:
        return list(range(n))
    d = chamfer_matrix(point_sets)
    ok = np.ones(n, bool) if whole is None else np.asarray(whole, bool)
    if len(ok) != n:
        raise ValueError(f"whole has {len(ok)} entries for {n} shapes")
    good = np.flatnonzero(ok)
    if len(good) >= k:
        return sorted(int(good[i]) for i in farthest_first(d[np.ix_(good, good)], k))
    return sorted(farthest_first(d, k, start=list(good)))


def spread_pick_shapes(shapes: Sequence[Sequence[tuple[np.ndarray, np.ndarray]]], k: int,
                       points: int = SPREAD_POINTS, whole: Sequence[bool] | None = None
                       ) -> list[int]:
    """``spread_pick`` for shapes given as their parts' meshes ((verts, faces) each); shape i's
    points are drawn with seed i, so the pick depends on the shapes alone."""
    if k >= len(shapes):
        return list(range(len(shapes)))
    return spread_pick([shape_points(m, points, seed=i) for i, m in enumerate(shapes)], k,
                       whole)
