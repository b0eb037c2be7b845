"""Point-set and grid metrics of the paper's evaluation (Achlioptas et al. 2018 conventions).

All on CPU: KD-trees (scipy) for the many set-to-set Chamfer distances, torch for small dense
distance matrices, scipy for the exact EMD matching and the JSD grid lookup.

Definitions (``a``: [N, 3], ``b``: [M, 3]):

- **CD** (Chamfer, on squared distances, as the paper and Achlioptas et al.):
  ``mean_i min_j |a_i - b_j|^2 + mean_j min_i |a_i - b_j|^2``.
- **EMD**: exact optimal one-to-one matching (``scipy.optimize.linear_sum_assignment``) on
  Euclidean distances, reported as the MEAN matched distance. Both sets must have the same
  size; sets of different sizes, or larger than ``max_points``, are first subsampled (without
  replacement, seeded) to ``min(N, M, max_points)`` points each. The default ``max_points=512``
  keeps one matching at ~20 ms; above it this is an estimate of the full-set EMD.
- **ED** between binary grids: Euclidean distance of the flattened 0/1 grids,
  ``sqrt(#voxels where they differ)`` (paper, Table 1: not rescaled).
- **COV / MMD** (generated set G against reference set R, distance CD): COV = fraction of R that
  is the nearest neighbour (in R) of at least one member of G; MMD = mean over R of the distance
  to its nearest member of G. Both read only each row's and column's minimum of the G x R
  matrix, so ``set_metrics`` sums a pair's CD only until it is proven above them
  (``chamfer_matrix_for_minima``: the same figures in a quarter of the time).
- **JSD**: Jensen-Shannon divergence of the two sets' point distributions over a 28^3 grid of
  points ``i / 27 - 0.5`` clipped to the ball of radius 0.5; every point counts once in the
  cell of its nearest grid point (Achlioptas' code). ``base=2`` as in that code (disjoint
  supports -> 1); ``base=np.e`` gives nats (disjoint -> ln 2).
- **1-NNA**: leave-one-out 1-nearest-neighbour accuracy (CD) on G u R labelled by set; 50 % when
  the sets are indistinguishable, 100 % when they are separated. ``set_metrics`` computes it on
  512-point subsamples (three CD matrices instead of one; documented there).
- **Novelty**: each generated shape's distance to its nearest training shape; the fraction with
  that distance below a threshold are near-copies (the threshold is the caller's; see
  ``weights_tools.evaluate``).
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

EMD_MAX_POINTS = 512
JSD_RESOLUTION = 28


def _t(x, dtype=torch.float64) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x), dtype=dtype)


def squared_distances(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``|a_i - b_j|^2`` for ``a [..., N, 3]``, ``b [..., M, 3]`` -> ``[..., N, M]`` (>= 0)."""
    d = (a * a).sum(-1)[..., :, None] + (b * b).sum(-1)[..., None, :] - 2.0 * a @ b.transpose(-1, -2)
    return d.clamp_min_(0.0)


def chamfer(a: np.ndarray, b: np.ndarray) -> float:
    """Chamfer distance on squared distances between two point sets (float64)."""
    d = squared_distances(_t(a), _t(b))
    return float(d.min(1).values.mean() + d.min(0).values.mean())


class _Stacked:
    """A collection of point sets (any sizes) as one array, with the set of each point."""

    def __init__(self, sets):
        sets = [np.asarray(x, np.float64).reshape(-1, 3) for x in sets]
        if any(len(x) == 0 for x in sets):
            raise ValueError("Chamfer distance of an empty point set")
        self.sets = sets
        self.sizes = np.array([len(x) for x in sets], np.int64)

    @cached_property
    def _ordered(self) -> tuple[np.ndarray, np.ndarray]:
        """Every point, in Morton (Z-curve) order, and the set of each: consecutive queries walk
        the same tree branches, a quarter faster than set by set. Built on first use only
        (``chamfer_matrix_for_minima`` queries set by set and never needs it)."""
        flat = np.concatenate(self.sets) if self.sets else np.zeros((0, 3))
        order = np.argsort(morton_codes(flat), kind="stable")
        return flat[order], np.repeat(np.arange(len(self.sets)), self.sizes)[order]

    def mean_sq_to(self, tree: cKDTree, workers: int) -> np.ndarray:
        """Mean squared distance from each set's points to ``tree``'s set -> ``[n_sets]``."""
        flat, set_of = self._ordered
        d, _ = tree.query(flat, workers=workers)
        return np.bincount(set_of, weights=d * d, minlength=len(self.sets)) / self.sizes


def morton_codes(points: np.ndarray, bits: int = 10) -> np.ndarray:
    """Z-curve index of each point of ``points [N, 3]`` on a 2^bits grid over their box."""
    if len(points) == 0:
        return np.zeros(0, np.int64)
    lo, hi = points.min(0), points.max(0)
    q = ((points - lo) / np.maximum(hi - lo, 1e-12) * ((1 << bits) - 1)).astype(np.int64)
    code = np.zeros(len(points), np.int64)
    for bit in range(bits):
        for axis in range(3):
            code |= ((q[:, axis] >> bit) & 1) << (3 * bit + axis)
    return code


def chamfer_matrix(A, B, same: bool = False, workers: int = 1) -> np.ndarray:
    """CD between every set of ``A`` (n sets, any sizes) and every set of ``B`` (m) -> ``[n, m]``.

    Exact nearest neighbours by KD-trees built once per set. Each tree is queried once with
    every point of the other collection stacked (n + m large queries instead of 2 n m small
    ones), so ``workers`` threads split real work rather than many 2048-point calls.
    ``same=True`` (B is A): one direction per tree gives the whole matrix (CD = D + D^T)."""
    a = _Stacked(A)
    if same:
        if len(a.sets) == 0:
            return np.zeros((0, 0))
        d = np.stack([a.mean_sq_to(cKDTree(x), workers) for x in a.sets], 1)
        out = d + d.T
        np.fill_diagonal(out, 0.0)
        return out
    b = _Stacked(B)
    if len(a.sets) == 0 or len(b.sets) == 0:
        return np.zeros((len(a.sets), len(b.sets)))
    a_to_b = np.stack([a.mean_sq_to(cKDTree(x), workers) for x in b.sets], 1)
    b_to_a = np.stack([b.mean_sq_to(cKDTree(x), workers) for x in a.sets], 0)
    return a_to_b + b_to_a


def chamfer_matrix_for_minima(A, B, proxy: np.ndarray, candidates: int = 3, chunks: int = 16,
                              workers: int = 1) -> np.ndarray:
    """``chamfer_matrix(A, B)`` where only every row's and every column's minimum matter (COV,
    MMD, novelty): those entries are exact, and an entry is ``inf`` only where its CD is
    proven larger than both its row's and its column's minimum.

    ``proxy [n, m]``: any cheap estimate of the matrix (CD of subsamples), used only to choose
    ``candidates`` per row and per column, computed exactly first: their minima U_i (row) and
    V_j (column) bound the true minima from above. Every other pair's CD is summed a point
    chunk at a time (``chunks`` per direction); the partial sum is a lower bound of the CD, so
    the pair is dropped as soon as it exceeds max(U_i, V_j). On 100 x 100 chairs of 2048
    points, 4 % of the pairs are summed in full, in a quarter of the full matrix's time. A bad
    proxy costs time, never exactness."""
    a, b = _Stacked(A), _Stacked(B)
    n, m = len(a.sets), len(b.sets)
    proxy = np.asarray(proxy, np.float64)
    if proxy.shape != (n, m):
        raise ValueError(f"proxy must be {n} x {m}, got {proxy.shape}")
    d = np.full((n, m), np.inf)
    if n == 0 or m == 0:
        return d
    k = min(candidates, n, m)
    first = np.zeros((n, m), bool)
    first[np.repeat(np.arange(n), k), np.argsort(proxy, 1)[:, :k].ravel()] = True
    first[np.argsort(proxy, 0)[:k].ravel(), np.tile(np.arange(m), k)] = True
    trees_b = [cKDTree(x) for x in b.sets]
    trees_a = [cKDTree(x) for x in a.sets]

    def sum_sq(points: list[np.ndarray], tree: cKDTree, threads: int = workers) -> np.ndarray:
        """Sum of squared nearest distances of each of ``points`` to the tree's set."""
        sizes = np.array([len(p) for p in points])
        dd, _ = tree.query(np.concatenate(points), workers=threads)
        return np.add.reduceat(dd * dd, np.r_[0, np.cumsum(sizes)[:-1]])

    for j in range(m):  # the candidates, exactly
        rows = np.flatnonzero(first[:, j])  # never empty: k >= 1 per column
        d[rows, j] = sum_sq([a.sets[i] for i in rows], trees_b[j]) / a.sizes[rows]
    for i in range(n):
        cols = np.flatnonzero(first[i])
        d[i, cols] += sum_sq([b.sets[j] for j in cols], trees_a[i]) / b.sizes[cols]
    bound = np.maximum(d.min(1)[:, None], d.min(0)[None, :])  # U_i, V_j: above the minima
    partial = np.where(first, np.inf, 0.0)  # a lower bound of each open pair's CD
    open_ = ~first

    def chunk(p: np.ndarray, c: int) -> np.ndarray:
        return p[c * len(p) // chunks:(c + 1) * len(p) // chunks]

    def close_in(direction: int, o: int) -> None:
        """Sum chunks into the open pairs of column o (direction 0) or row o (1)."""
        inner, tree = (a, trees_b[o]) if direction == 0 else (b, trees_a[o])
        sel = (slice(None), o) if direction == 0 else (o, slice(None))
        part, live_of = partial[sel], open_[sel]  # views: rows or columns never overlap
        for c in range(chunks):
            live = np.flatnonzero(live_of)
            if not len(live):
                break
            part[live] += sum_sq([chunk(inner.sets[q], c) for q in live], tree, 1) / \
                inner.sizes[live]
            live_of[live] = part[live] <= bound[sel][live]

    # The trees' queries release the GIL: ``workers`` threads take a column (row) each, which
    # splits the work better than threads within each of the many small queries.
    with ThreadPoolExecutor(max(1, workers)) as pool:
        for direction, outer in ((0, m), (1, n)):  # a -> tree(b_j), then b -> tree(a_i)
            list(pool.map(lambda o: close_in(direction, o), range(outer)))
    d[open_] = partial[open_]
    return d


def subsample_sets(sets, k: int, seed: int = 0) -> np.ndarray:
    """``k`` points of each set (without replacement, seeded), for the cheaper metrics."""
    rng = np.random.default_rng(seed)
    return np.stack([s if len(s) <= k else s[rng.choice(len(s), k, replace=False)]
                     for s in map(np.asarray, sets)])


def emd(a: np.ndarray, b: np.ndarray, max_points: int = EMD_MAX_POINTS,
        rng: np.random.Generator | None = None) -> float:
    """Exact EMD (mean matched Euclidean distance) after equal-size subsampling (module doc)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    k = min(len(a), len(b), max_points)
    if k == 0:
        raise ValueError("EMD of an empty point set")
    rng = rng if rng is not None else np.random.default_rng(0)
    if len(a) > k:
        a = a[rng.choice(len(a), k, replace=False)]
    if len(b) > k:
        b = b[rng.choice(len(b), k, replace=False)]
    cost = np.sqrt(squared_distances(_t(a), _t(b)).numpy())
    rows, cols = linear_sum_assignment(cost)
    return float(cost[rows, cols].mean())


def grid_ed(a: np.ndarray, b: np.ndarray) -> float:
    """Euclidean distance between two flattened binary grids: sqrt of the differing voxels."""
    return float(np.sqrt(np.count_nonzero(np.asarray(a, bool) ^ np.asarray(b, bool))))


def pairwise_grid_ed(grids: np.ndarray) -> np.ndarray:
    """ED between every two of ``grids [k, R, R, R]`` (bool) -> ``[k, k]``."""
    g = _t(np.asarray(grids, bool).reshape(len(grids), -1), torch.float32)
    inter = g @ g.T
    vol = g.sum(1)
    diff = vol[:, None] + vol[None] - 2 * inter  # |a xor b| for 0/1 vectors
    return np.sqrt(diff.clamp_min(0).double().numpy())


def grid_to_points(grid: np.ndarray, lo: float = -0.5, hi: float = 0.5) -> np.ndarray:
    """Occupied voxel centres of ``grid[x, y, z]``, centred at their bounding-box centre and
    divided by the largest norm, so they fill the unit sphere (paper, Table 1)."""
    g = np.asarray(grid, bool)
    idx = np.argwhere(g)
    if len(idx) == 0:
        raise ValueError("grid_to_points of an empty grid")
    pts = lo + (idx + 0.5) * (hi - lo) / g.shape[0]
    pts = pts - (pts.min(0) + pts.max(0)) / 2
    r = float(np.linalg.norm(pts, axis=1).max())
    return pts / r if r > 0 else pts  # a single voxel stays at the origin


def mean_pairwise(d: np.ndarray) -> float:
    """Mean of the off-diagonal entries of a symmetric distance matrix."""
    k = len(d)
    if k < 2:
        raise ValueError("pairwise mean needs at least two items")
    return float((d.sum() - np.trace(d)) / (k * (k - 1)))


# ---- set-to-set metrics ----------------------------------------------------------------------

def coverage(d_gen_ref: np.ndarray) -> float:
    """COV in [0, 1]: fraction of reference items nearest to some generated item."""
    nearest = d_gen_ref.argmin(1)
    return float(len(np.unique(nearest)) / d_gen_ref.shape[1])


def mmd(d_gen_ref: np.ndarray) -> float:
    """MMD: mean over reference items of the distance to the closest generated item."""
    return float(d_gen_ref.min(0).mean())


def one_nna(d_gg: np.ndarray, d_gr: np.ndarray, d_rr: np.ndarray) -> float:
    """Leave-one-out 1-NN accuracy in [0, 1] of classifying G u R by set membership."""
    n_g, n_r = d_gr.shape
    full = np.block([[d_gg, d_gr], [d_gr.T, d_rr]]).astype(np.float64).copy()
    np.fill_diagonal(full, np.inf)
    label = np.r_[np.zeros(n_g, bool), np.ones(n_r, bool)]
    return float((label[full.argmin(1)] == label).mean())


def jsd_grid(resolution: int = JSD_RESOLUTION) -> np.ndarray:
    """Achlioptas' grid: points ``i / (res - 1) - 0.5`` inside the ball of radius 0.5."""
    c = np.arange(resolution) / (resolution - 1) - 0.5
    g = np.stack(np.meshgrid(c, c, c, indexing="ij"), -1).reshape(-1, 3)
    return g[np.linalg.norm(g, axis=1) <= 0.5]


def occupancy_counts(point_sets: np.ndarray | list[np.ndarray],
                     resolution: int = JSD_RESOLUTION) -> np.ndarray:
    """Points per cell of the JSD grid (every point of every set, nearest grid point)."""
    tree = cKDTree(jsd_grid(resolution))
    pts = np.concatenate([np.asarray(p, np.float64).reshape(-1, 3) for p in point_sets])
    _, idx = tree.query(pts)
    return np.bincount(idx, minlength=tree.n).astype(np.float64)


def _entropy(p: np.ndarray, base: float) -> float:
    p = p[p > 0]
    return float(-(p * np.log(p)).sum() / np.log(base))


def jsd_from_counts(p: np.ndarray, q: np.ndarray, base: float = 2.0) -> float:
    p, q = p / p.sum(), q / q.sum()
    return _entropy((p + q) / 2, base) - (_entropy(p, base) + _entropy(q, base)) / 2


def jsd(gen_sets, ref_sets, resolution: int = JSD_RESOLUTION, base: float = 2.0) -> float:
    """JSD between the pooled point distributions of two collections of point sets."""
    return jsd_from_counts(occupancy_counts(gen_sets, resolution),
                           occupancy_counts(ref_sets, resolution), base)


@dataclass
class Novelty:
    nearest: np.ndarray   # [n_gen] distance to the nearest training shape
    nearest_index: np.ndarray
    threshold: float
    copy_fraction: float  # fraction of generated shapes with nearest < threshold


def novelty(d_gen_train: np.ndarray, threshold: float) -> Novelty:
    nearest = d_gen_train.min(1)
    return Novelty(nearest, d_gen_train.argmin(1), float(threshold),
                   float((nearest < threshold).mean()))


@dataclass
class SetMetrics:
    cov: float      # fraction
    mmd: float      # CD units
    jsd: float
    nna: float      # fraction

    def scaled(self) -> dict:
        """The paper's units: COV %, MMD x 10^3, JSD x 10^2, 1-NNA %. The percentages are
        rounded to 9 decimals, so that 57 of 100 reads 57.0 and not 56.99999999999999 (a mean
        of such figures is compared with a target)."""
        return {"cov_pct": round(100 * self.cov, 9), "mmd_e3": 1e3 * self.mmd,
                "jsd_e2": 1e2 * self.jsd, "nna_pct": round(100 * self.nna, 9)}


def set_metrics(gen, ref, d_rr_nna: np.ndarray | None = None, nna_points: int = 512,
                jsd_base: float = 2.0, seed: int = 0, workers: int = 1
                ) -> tuple[SetMetrics, dict]:
    """COV, MMD, JSD, 1-NNA of generated point sets ``gen [n, N, 3]`` against ``ref [m, N, 3]``.

    COV, MMD and JSD use all points (the paper's 2048); 1-NNA, which needs the two extra
    within-set matrices, uses ``nna_points`` per set (seeded subsample; ``d_rr_nna`` may be
    passed in to reuse the reference's matrix across methods). Returns the matrices too."""
    g_s, r_s = subsample_sets(gen, nna_points, seed), subsample_sets(ref, nna_points, seed)
    d_rr = chamfer_matrix(r_s, r_s, same=True, workers=workers) if d_rr_nna is None \
        else d_rr_nna
    d_gg = chamfer_matrix(g_s, g_s, same=True, workers=workers)
    d_gr_s = chamfer_matrix(g_s, r_s, workers=workers)
    # COV and MMD read only each row's and column's minimum of the full-point matrix
    d_gr = chamfer_matrix_for_minima(gen, ref, d_gr_s, workers=workers)
    m = SetMetrics(coverage(d_gr), mmd(d_gr), jsd(gen, ref, base=jsd_base),
                   one_nna(d_gg, d_gr_s, d_rr))
    return m, {"gen_ref": d_gr, "nna_ref_ref": d_rr}
