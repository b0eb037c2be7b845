"""Algorithm 1 of the paper, top-down: one suggestion round for a partial assembly.

    1. frame      map the artist's world coordinates into the model's shape frame
    2. voxelize   the assembly (union of its parts) on the shape grid
    3. encode     the assembly volume with the part encoder: the condition y
    4. sample     candidate part latents z_1..z_m from the part suggestion network (m >= n)
    5. name       each candidate with the label classifier (optional requested label)
    6. place      decode each z to a volume; the localiser predicts (s, t) from it and y
                  (plus, where the bundle has a placement sampler, one draw of where such a
                  part may sit around that, for placements the rest of the shape leaves open)
    7. select     drop duplicates / heavy overlaps / floating parts; keep the n most diverse
    8. mesh       the refiner (where the bundle has one) corrects (s, t) from how the placed
                  part meets the 64^3 assembly; the implicit decoder's field, coarse to fine,
                  marching cubes, in the part frame
    9. return     vertices moved by (s, t) into the shape frame, then back to world coordinates

Everything here is numpy/torch; ``session.Session`` owns the models and calls these steps.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Iterator, Sequence

import numpy as np
import torch

from . import frames
from .assembly import Assembly, AssemblyError, Frame, PartMesh
from .contact import ContactField, left_off, snap
from .extract import COARSE, JOIN_FRACTION, extract_part_mesh
from .meshing import MeshingError
from .models.part_bank import mesh_extent
from .models.pcn import prepare_volume
from .models.placement_sampler import apply_residual
from .models.psn import sharpen_codes
from .selection import (CandidateScores, FilterConfig, FilterStats, misordered,
                        overlap_limits, placement_scores, select_diverse)
from .voxelize import NoVolumeError, VoxelizeError, gather_triangles, voxelize_triangles

GRID = 64          # shape/part grids handed to the encoder (pooled to the conv resolution)
MAX_N = 64
SHAPE_BOX = ((-0.5,) * 3, (0.5,) * 3)
HINT_LEVEL = 0.2  # voxel-reconstruction probability that marks a coarse cell for refinement


@dataclass
class Models:
    """The trained networks of one category (see session.load_models)."""

    autoencoder: torch.nn.Module
    localizer: torch.nn.Module            # assembly-aware or geometry-only, whichever ships
    localizer_geometry: torch.nn.Module   # geometry only: places a first part with no context
    decoder: torch.nn.Module
    classifier: torch.nn.Module
    psns: dict[str, torch.nn.Module]
    labels: tuple[str, ...]
    assembly_aware: bool
    refiner: torch.nn.Module | None = None  # corrects the assembly-aware head's placements
    # draws a residual for the head's placement where the rest of the shape leaves it open
    # (models/placement_sampler.py); None places every candidate where the head says
    placement_sampler: torch.nn.Module | None = None
    # per label: how far its real parts overlap the rest of their shape (manifest "dataset"
    # "part_overlap"); raises the selection filter's overlap limit for that label
    overlap_limit: dict[str, float] = field(default_factory=dict)
    # per label: the labels its parts sit above in the training split (manifest "dataset"
    # "label_above"); the selection filter ranks a candidate on the wrong side last
    label_above: dict[str, tuple[str, ...]] = field(default_factory=dict)
    # the training split's part codes (models/part_bank.py): selection ranks a candidate unlike
    # every real part of its label after the others; None (older bundles) ranks none so
    part_bank: torch.nn.Module | None = None


@dataclass
class Suggestion:
    verts: np.ndarray          # world coordinates
    faces: np.ndarray
    label: str
    label_prob: float
    latent: np.ndarray         # [128]
    scale: float               # s in the shape frame
    translation: np.ndarray    # t in the shape frame
    scores: dict = field(default_factory=dict)

    def as_part(self) -> PartMesh:
        return PartMesh(self.verts, self.faces, self.label)

    def caveats(self) -> list[str]:
        """Why this suggestion may look wrong, in words for the artist: it was shown only
        because too few candidates passed every check (a round fills its n slots with the least
        bad of the rest). Empty for parts that pass, and for initial parts (no scores)."""
        sc = self.scores
        out = []
        if sc.get("undersized"):
            out.append(f"smaller than any real {self.label}")
        elif not sc.get("plausible", True):
            out.append(f"unlike any real {self.label}")
        if left_off(sc.get("gap_voxels", 0.0), sc.get("detached_pieces", 0)):
            out.append("off the assembly")
        if sc.get("misordered"):
            out.append("on the wrong side of the assembly")
        if sc.get("overlap", 0.0) > sc.get("overlap_limit", 1.0):
            out.append(f"{100 * sc['overlap']:.0f} % inside the assembly")
        if not sc.get("wanted", True):
            out.append(f"the assembly already has its {self.label}")
        # Left: a near-copy of a shown part, or one that touched only once snapped (no fault).
        if not out and not sc.get("passed", True) and sc.get("contact", True):
            out.append("much like another suggestion")
        return out


@dataclass
class Round:
    """One round of suggestions, with what a reroll of it needs."""

    suggestions: list[Suggestion]
    cond: "Condition"
    model: str
    seed: int
    filter_stats: dict
    timings: dict
    label: str | tuple[str, ...] | None = None  # what the round asked for
    resolution: int = 64
    rerolls: int = 0
    excluded: list[np.ndarray] = field(default_factory=list)  # latents never to return

    @property
    def frame(self) -> Frame:
        return self.cond.frame


Progress = Callable[[float, str], None]  # (fraction done, stage) ; may raise to cancel


def _no_progress(fraction: float, stage: str) -> None:
    return None


# ---- 1. frame ------------------------------------------------------------------------------

def part_triangles(parts: list[PartMesh]) -> np.ndarray:
    chunks = []
    for i, p in enumerate(parts):
        try:
            chunks.append(gather_triangles([(p.verts, p.faces)]))
        except VoxelizeError as exc:
            msg = str(exc).replace("mesh 0: ", "")
            raise AssemblyError(f"{p.name or f'part {i}'}: {msg}") from exc
    if not chunks:
        raise AssemblyError("the assembly is empty: select at least one mesh part")
    return np.concatenate(chunks)


def normalised_part_grid(tris: np.ndarray, name: str = "a part"
                         ) -> tuple[np.ndarray, np.ndarray, float]:
    """A part's own grid (bbox centred, longest side 1) and its world centre and size."""
    lo, hi = tris.reshape(-1, 3).min(0), tris.reshape(-1, 3).max(0)
    size = float((hi - lo).max())
    if size <= 0:
        raise AssemblyError(f"{name} has no extent")
    centre = (lo + hi) / 2
    try:
        grid = voxelize_triangles((tris - centre) / size, GRID, *SHAPE_BOX)
    except NoVolumeError as exc:
        raise AssemblyError(f"{name} encloses no volume (is it flat, or open everywhere?)"
                            ) from exc
    return grid, centre, size


@torch.no_grad()
def estimate_frame(models: Models, assembly: Assembly,
                   normalised: dict[int, tuple] | None = None) -> Frame:
    """Place the largest part where the geometry-only localiser says such a part sits.

    ``normalised`` caches ``normalised_part_grid`` results by part index (filled here), so
    conditioning voxelizes each part's own grid at most once.
    """
    normalised = {} if normalised is None else normalised
    sizes = [float(np.ptp(p.verts, axis=0).max()) if len(p.verts) else 0.0
             for p in assembly.parts]
    k = int(np.argmax(sizes))
    anchor = assembly.parts[k]
    if k not in normalised:
        normalised[k] = normalised_part_grid(part_triangles([anchor]), anchor.name or "a part")
    grid, centre, size = normalised[k]
    vol = prepare_volume(grid)
    recon = torch.sigmoid(models.autoencoder.decode(models.autoencoder.encode(vol)))
    s, t = models.localizer_geometry(recon)
    s_val, t_val = float(s[0]), t[0].double().numpy()
    scale = s_val / size  # world units -> shape units
    frame = Frame(tuple(centre - t_val / scale), scale)
    # The whole assembly must fit the shape box; shrink the frame about its centre if not.
    pts = frame.to_model(np.concatenate([p.verts for p in assembly.parts]))
    extent = float(np.abs(pts).max())
    if extent > 0.5:
        frame = Frame(frame.origin, frame.scale * 0.5 / extent)
    return frame


# ---- 2-3. voxelize and encode ----------------------------------------------------------------

def assembly_grid(assembly: Assembly, frame: Frame, tris: np.ndarray | None = None
                  ) -> np.ndarray:
    tris = part_triangles(assembly.parts) if tris is None else tris
    tris = frame.to_model(tris.reshape(-1, 3)).reshape(tris.shape)
    try:
        return voxelize_triangles(tris, GRID, *SHAPE_BOX)
    except NoVolumeError as exc:
        raise AssemblyError("the assembly encloses no volume at the model's resolution") from exc


@torch.no_grad()
def encode(models: Models, grid: np.ndarray) -> torch.Tensor:
    return models.autoencoder.encode(prepare_volume(grid))


# ---- 4-7. sample, name, place, select --------------------------------------------------------

@torch.no_grad()
def sample_candidates(models: Models, model: str, y: torch.Tensor, m: int,
                      generator: torch.Generator) -> torch.Tensor:
    if model not in models.psns:
        raise AssemblyError(f"unknown suggestion model {model!r}; available: "
                            f"{', '.join(sorted(models.psns))}")
    psn = models.psns[model]
    z = psn.sample(y, m, generator)[0].clamp(0.0, 1.0)
    z = sharpen_codes(z, getattr(psn.config, "sharpen", 1.0))
    pull = float(getattr(psn.config, "bank_pull", 0.0))
    by_label = getattr(psn.config, "bank_pull_by_label", None) or {}
    if models.part_bank is not None and (pull > 0 or any(v > 0 for v in by_label.values())):
        labels = models.classifier(z).argmax(1).numpy()
        share = torch.tensor([float(by_label.get(models.labels[lb], pull)) for lb in labels],
                             dtype=z.dtype)[:, None]
        z = z + share * (models.part_bank.nearest(z, labels)[1] - z)
    return z


@torch.no_grad()
def name_and_place(models: Models, z: torch.Tensor, y: torch.Tensor,
                   assembly_vol: torch.Tensor | None = None,
                   generator: torch.Generator | None = None
                   ) -> tuple[np.ndarray, np.ndarray, torch.Tensor, torch.Tensor, torch.Tensor,
                              torch.Tensor]:
    """Labels, label probabilities, (s, t), placed volumes and the voxel reconstructions
    ``[m,1,32,32,32]`` of candidate latents.

    ``assembly_vol [1,1,32,32,32]``: the volume y encodes, for localisers that also see it.
    With a ``generator`` and a bundle that has a placement sampler, each candidate's placement
    is one draw around the head's (else the head's own)."""
    probs = torch.softmax(models.classifier(z), dim=1)
    vol = torch.sigmoid(models.autoencoder.decode(z))
    yy = y.expand(len(z), -1)
    asm = None if assembly_vol is None else assembly_vol.expand(len(z), -1, -1, -1, -1)
    if not models.assembly_aware:
        s, t = models.localizer(vol)
    else:
        hidden, s, t = models.localizer.features(vol, yy, asm)
        if models.placement_sampler is not None and generator is not None:
            r = models.placement_sampler.sample(torch.cat([hidden, yy], 1), generator)
            s, t = apply_residual(s, t, r)
    placed = frames.place_volume_boxed(vol, s, t, vol.shape[-1])
    return probs.argmax(1).numpy(), probs.max(1).values.numpy(), s, t, placed, vol


class RefinedPlacements:
    """(s, t) of candidates as the refiner corrects them, computed for the candidates that get
    meshed only (a few of a round's m), ``batch`` at a time down the ranking: on 2 cores it
    costs ~15 ms a candidate, too much to spend on all m. The overlap and contact filters
    therefore rank candidates by the head's placement, and a correction is kept only if it
    breaks none of their rules that the head's placement kept (touching the assembly, overlap,
    staying in the shape box, the label order): the refiner learned real parts' placements,
    and a generated part it enlarges or moves can otherwise leave the box or its contact."""

    def __init__(self, models: Models, vox: torch.Tensor, s: torch.Tensor, t: torch.Tensor,
                 grid: np.ndarray, asm32: np.ndarray, filters: FilterConfig, ranking: list[int],
                 batch: int, limits: np.ndarray | None = None,
                 order: Callable[[list[int], np.ndarray], np.ndarray] | None = None):
        self.refiner = models.refiner if models.assembly_aware else None
        self.vox, self.s, self.t = vox, s, t
        self.fine = torch.from_numpy(grid)[None, None].float() if self.refiner else None
        self.asm32, self.filters, self.limits, self.order = asm32, filters, limits, order
        self.ranking, self.batch = ranking, max(1, batch)
        self.done: dict[int, tuple[float, np.ndarray]] = {}
        self.kept = self.rejected = 0

    def _rules(self, cand: list[int], vox: torch.Tensor, s: torch.Tensor, t: torch.Tensor
               ) -> np.ndarray:
        """[k, 4] bool for candidates ``cand``: touches, overlap within its limit, inside the
        box (+1 voxel), on the right side of the assembly's parts (``order``: (candidates,
        heights) -> misordered)."""
        placed = frames.place_volume_boxed(vox, s, t, vox.shape[-1])[:, 0].numpy()
        sc = placement_scores(placed, self.asm32, self.filters)
        occ = vox[:, 0].numpy() >= self.filters.occupancy
        res = occ.shape[-1]
        inside = np.ones(len(occ), dtype=bool)
        for k, o in enumerate(occ):
            if not o.any():
                continue
            idx = np.argwhere(o)
            lo = (idx.min(0) / res - 0.5) * float(s[k]) + t[k].numpy()
            hi = ((idx.max(0) + 1) / res - 0.5) * float(s[k]) + t[k].numpy()
            inside[k] = bool((lo >= -0.5 - 1 / GRID).all() and (hi <= 0.5 + 1 / GRID).all())
        sc.limit = None if self.limits is None else self.limits[cand]
        ordered = (np.ones(len(cand), dtype=bool) if self.order is None
                   else ~self.order(cand, t[:, 2].numpy()))
        return np.stack([sc.contact, ~sc.overlaps(self.filters), inside, ordered], 1)

    @torch.no_grad()
    def __call__(self, i: int) -> tuple[float, np.ndarray]:
        if self.refiner is None:
            return float(self.s[i]), self.t[i].double().numpy()
        if i not in self.done:
            todo = [j for j in self.ranking if j not in self.done]
            k = todo.index(i) if i in todo else 0
            idx = [i] + [j for j in todo[k + 1:k + self.batch]]
            vox, s0, t0 = self.vox[idx], self.s[idx], self.t[idx]
            s1, t1 = self.refiner.refine(vox, self.fine, s0, t0)
            before, after = self._rules(idx, vox, s0, t0), self._rules(idx, vox, s1, t1)
            keep = ~(before & ~after).any(1)
            for j, ok, a, b, c, d in zip(idx, keep, s1, t1, s0, t0):
                self.done[j] = (float(a), b.double().numpy()) if ok else \
                    (float(c), d.double().numpy())
            self.kept += int(keep.sum())
            self.rejected += int((~keep).sum())
        return self.done[i]


# ---- 8-9. mesh and return --------------------------------------------------------------------

def label_spread_order(ranking: list[int], passing: int, names: Sequence[str],
                       shown: list[Suggestion], n: int) -> Iterator[tuple[int, int]]:
    """(rank, candidate) in the order to mesh them: down the ranking, except that a passing
    candidate (rank < ``passing``) whose label (``names``, per candidate) is not among
    ``shown`` (the round's suggestions so far, read at each step) goes first while one
    remains. A meshed part can be held back (detached) or come out empty, so the ranking's own
    label spread is not enough. At most ``n`` candidates are taken out of order, bounding the
    extra decodes. Nothing moves before the first suggestion is in, so a round with n = 1
    meshes as before."""
    left = list(range(len(ranking)))
    jumps = 0
    while left:
        seen = {s.label for s in shown}
        q = left[0]
        if shown and jumps < n:
            q = next((r for r in left if r < passing and names[ranking[r]] not in seen), q)
            jumps += q != left[0]
        left.remove(q)
        yield q, ranking[q]


def meshing_order(ranking: list[int], plausible: int, passing: int, wrong_side: np.ndarray,
                  names: Sequence[str], shown: list[Suggestion], n: int
                  ) -> Iterator[tuple[int, int] | None]:
    """(rank, candidate) in the order to mesh them, with None where the parts held back for a
    piece off the assembly get their turn: the plausible passing candidates (ranks below
    ``plausible``, label-spread as ``label_spread_order``), the held parts, the passing ones
    like no real part and those that fail a rule (down the ranking), and last the failing ones
    on the wrong side of the assembly (``wrong_side[candidate]``: arms under a seat), the
    worst fault of all."""
    last: list[tuple[int, int]] = []
    held_turn = False
    for rank, i in label_spread_order(ranking, plausible, names, shown, n):
        if rank >= plausible and not held_turn:
            held_turn = True
            yield None
        if rank >= passing and wrong_side[i]:
            last.append((rank, i))
            continue
        yield rank, i
    if not held_turn:
        yield None
    yield from last


def reconstruction_hint(vox: torch.Tensor, coarse: int = COARSE) -> np.ndarray:
    """Bool ``[coarse]^3``: the coarse cells the voxel reconstruction ``vox [1, 1, r, r, r]``
    puts anything in, refined even where the implicit field's coarse samples miss a thin part
    (``extract.evaluate_coarse_to_fine``'s hint)."""
    k = vox.shape[-1] // coarse
    return (torch.nn.functional.max_pool3d(vox.float(), k)[0, 0] >= HINT_LEVEL).cpu().numpy()


@torch.no_grad()
def mesh_latent(models: Models, z: torch.Tensor, resolution: int,
                vox: torch.Tensor | None = None, join_fraction: float | None = JOIN_FRACTION
                ) -> tuple[np.ndarray, np.ndarray]:
    """Mesh of one latent in the part frame; ``vox [1,1,32,32,32]``: its voxel reconstruction
    when the caller already has it; ``join_fraction``: ``extract_part_mesh``'s (None: pieces
    not joined, as before session 51)."""
    terms = models.decoder.latent_terms(z[None])
    if vox is None:
        vox = torch.sigmoid(models.autoencoder.decode(z[None]))  # the PCN's 32^3 reconstruction
    hint = reconstruction_hint(vox)

    prior = models.decoder.prior_volume(vox) if models.decoder.cfg.voxel_prior else None

    def field(points: np.ndarray) -> np.ndarray:
        pts = torch.from_numpy(np.ascontiguousarray(points, dtype=np.float32))[None]
        return torch.sigmoid(models.decoder.forward_terms(pts, terms, prior=prior))[0].numpy()

    verts, faces, _ = extract_part_mesh(field, resolution=resolution, hint=hint,
                                        join_fraction=join_fraction)
    return verts, faces


def to_world(verts_part: np.ndarray, s: float, t: np.ndarray, frame: Frame) -> np.ndarray:
    return frame.to_world(verts_part * s + t)


def into_shape_box(verts_part: np.ndarray, s: float, t: np.ndarray) -> np.ndarray:
    """The translation nearest ``t`` that puts a part (vertices in its own frame) placed at
    (s, t) inside the shape box [-0.5, 0.5]^3, as every training part is; on an axis where
    the part is wider than the box, it is centred."""
    t = np.asarray(t, dtype=np.float64)
    if len(verts_part) == 0:
        return t
    lo = -0.5 - s * verts_part.min(0)
    hi = 0.5 - s * verts_part.max(0)
    return np.where(lo <= hi, np.clip(t, lo, hi), 0.5 * (lo + hi))


# ---- the round ------------------------------------------------------------------------------

def validate_n(n: int) -> None:
    if not isinstance(n, (int, np.integer)) or not 1 <= n <= MAX_N:
        raise AssemblyError(f"the number of suggestions must be between 1 and {MAX_N}, got {n!r}")


@dataclass
class Condition:
    """Steps 1-3: what every suggestion for one assembly is conditioned on."""

    frame: Frame
    grid: np.ndarray            # bool [64,64,64] assembly in the shape frame
    y: torch.Tensor             # [1, 128]
    present_labels: set[str]    # labels the classifier gives the assembly's own parts
    timings: dict = field(default_factory=dict)
    # label -> box centre heights (shape frame) of the assembly's parts of that label
    present_heights: dict[str, list[float]] = field(default_factory=dict)


MAX_SIZE_RATIO = 100.0  # a part this much larger than another is almost surely a mistake


def check_parts(assembly: Assembly) -> list[np.ndarray]:
    """Clear errors for assemblies no model can use, before any work is done.

    Returns each part's validated world triangles."""
    if not assembly.parts:
        raise AssemblyError("the assembly is empty: select at least one mesh part")
    tris = [part_triangles([p]) for p in assembly.parts]  # NaN, empty, degenerate -> errors
    sizes = np.array([float(np.ptp(t.reshape(-1, 3), axis=0).max()) for t in tris])
    if sizes.min() <= 0:
        raise AssemblyError("a part has no extent (all its vertices coincide)")
    if sizes.max() / sizes.min() > MAX_SIZE_RATIO:
        big, small = int(sizes.argmax()), int(sizes.argmin())
        name = assembly.parts[big].name or f"part {big}"
        other = assembly.parts[small].name or f"part {small}"
        raise AssemblyError(f"{name} is {sizes.max() / sizes.min():.0f} times larger than "
                            f"{other}; parts of one shape should be of comparable size")
    return tris


def condition_on(models: Models, assembly: Assembly) -> Condition:
    tris = check_parts(assembly)
    normalised: dict[int, tuple] = {}
    t0 = time.perf_counter()
    frame = assembly.frame or estimate_frame(models, assembly, normalised)           # 1
    t1 = time.perf_counter()
    grid = assembly_grid(assembly, frame, np.concatenate(tris))                       # 2
    t2 = time.perf_counter()
    y = encode(models, grid)                                                          # 3
    heights = classify_parts(models, assembly, tris, normalised, frame)
    t3 = time.perf_counter()
    return Condition(frame, grid, y, set(heights),
                     {"frame": t1 - t0, "voxelize": t2 - t1, "encode": t3 - t2}, heights)


@torch.no_grad()
def code_and_label(models: Models, grid: np.ndarray) -> tuple[torch.Tensor, str]:
    """A normalised part grid's latent [1, 128] and the classifier's label for it."""
    z = models.autoencoder.encode(prepare_volume(grid))
    return z, models.labels[int(models.classifier(z).argmax(1))]


def classify_parts(models: Models, assembly: Assembly, tris: list[np.ndarray],
                   normalised: dict[int, tuple], frame: Frame) -> dict[str, list[float]]:
    """Labels of the assembly's parts (their own, else the classifier's), to avoid repeats,
    each with the box centre heights in ``frame`` of its parts (the label order rule)."""
    heights: dict[str, list[float]] = {}
    for i, part in enumerate(assembly.parts):
        z = frame.to_model(tris[i].reshape(-1, 3))[:, 2]
        label = part.label
        if label not in models.labels:
            try:
                if i not in normalised:
                    normalised[i] = normalised_part_grid(tris[i], part.name or f"part {i}")
                label = code_and_label(models, normalised[i][0])[1]
            except AssemblyError:
                continue
        heights.setdefault(label, []).append(float(z.min() + z.max()) / 2)
    return heights


# How many more candidate batches a round draws when too few candidates carry the label asked,
# decode to something at 32^3 and sit on the right side of the assembly.
EXTRA_LABEL_BATCHES = 3


class NoPartError(AssemblyError):
    """No candidate of a round carries the label asked for."""


def candidate_scores(models: Models, cond: Condition, filters: FilterConfig, labels: np.ndarray,
                     t: torch.Tensor, placed: torch.Tensor, asm32: np.ndarray,
                     fine: np.ndarray | None = None, vox: torch.Tensor | None = None
                     ) -> CandidateScores:
    """Step 7's scores of candidates (label ids ``labels``, translations ``t``, placed volumes
    ``placed [m,1,32,32,32]``) against the assembly at 32^3: overlap within their label's limit,
    contact, the label order. ``fine [m,64,64,64]``: the same volumes placed on the 64^3 shape
    grid, where contact and emptiness are judged instead: at 32^3 a leg or a neck's top,
    a voxel thin, resamples below the occupancy level and reads as empty or floating.
    ``vox [m,1,32,32,32]``: the candidates' voxel reconstructions, for the bundle's part bank
    (like no real part of their label)."""
    names = [models.labels[int(lb)] for lb in labels]
    scores = placement_scores(placed[:, 0].numpy(), asm32, filters)
    if fine is not None:
        f = placement_scores(fine, cond.grid, filters, reach=filters.fine_contact_reach())
        scores.contact, scores.volume = f.contact, f.volume
    scores.limit = overlap_limits(names, models.overlap_limit, filters)
    scores.misordered = misordered(names, t[:, 2].numpy(), cond.present_heights,
                                   models.label_above)
    if models.part_bank is not None and vox is not None:
        codes = reconstruction_code(models.autoencoder, vox)
        scores.implausible = ~models.part_bank.plausible(codes, labels)
    return scores


@torch.no_grad()
def reconstruction_code(autoencoder: torch.nn.Module, vox: torch.Tensor) -> torch.Tensor:
    """The code of what a candidate decodes to (its voxel reconstruction ``vox``, encoded
    again): the part bank judges the shape the artist would see, not the raw draw. A draw from a
    Gaussian prior lies far from every real code even when it decodes to a clean seat; a melted
    draw's reconstruction encodes far from every real part. The bank stage
    (weights_tools.train_bank) takes the real parts' codes through this same function."""
    return autoencoder.encode(vox).clamp(0.0, 1.0)


def placed_fine(vox: torch.Tensor, s: torch.Tensor, t: torch.Tensor) -> np.ndarray:
    """Voxel reconstructions ``[m,1,32,32,32]`` placed at (s, t) on the 64^3 shape grid."""
    return frames.place_volume_boxed(vox, s, t, GRID)[:, 0].numpy()


def propose(models: Models, cond: Condition, n: int, model: str, seed: int,
            label: str | Sequence[str] | None = None, resolution: int = 64,
            filters: FilterConfig | None = None, oversample: int = 4,
            existing: list[np.ndarray] | None = None, exclude: list[np.ndarray] | None = None,
            progress: Progress = _no_progress) -> tuple[list[Suggestion], dict, dict]:
    """Steps 4-9: n suggestions for a condition; returns (suggestions, filter stats, timings).

    ``label``: only parts the classifier names so (or any of a sequence of labels)."""
    validate_n(n)
    wanted = None if label is None else (label,) if isinstance(label, str) else tuple(label)
    for lb in wanted or ():
        if lb not in models.labels:
            raise AssemblyError(f"unknown part label {lb!r}; this category has "
                                f"{', '.join(models.labels)}")
    if resolution not in (64, 128):
        raise AssemblyError(f"mesh resolution must be 64 or 128, got {resolution!r}")
    filters = filters or FilterConfig()
    timings: dict[str, float] = {}
    clock = time.perf_counter()

    def lap(stage: str, fraction: float) -> None:
        nonlocal clock
        now = time.perf_counter()
        timings[stage] = timings.get(stage, 0.0) + now - clock
        clock = now
        progress(fraction, stage)

    gen = torch.Generator().manual_seed(int(seed))
    # Candidates are cheap until meshed (one batched 32^3 decode): a small n still gets enough
    # to find parts that touch the assembly.
    m = max(n * oversample, n + 24)
    asm_vol = prepare_volume(cond.grid)  # the assembly at 32^3, for placing and scoring
    asm32 = asm_vol[0, 0].numpy() >= 0.5
    wanted_ids = None if wanted is None else [models.labels.index(lb) for lb in wanted]
    batches, fines, usable = [], [], 0  # fines: each batch placed at 64^3, placed once
    for _ in range(1 + (EXTRA_LABEL_BATCHES if wanted is not None else 0)):
        z = sample_candidates(models, model, cond.y, m, gen)                          # 4
        lap("sample", 0.2)
        batches.append((z, *name_and_place(models, z, cond.y, asm_vol, gen)))         # 5-6
        lap("place", 0.25)
        if wanted is None:
            break
        _, lb, _, sb, tb, _, vb = batches[-1]
        fines.append(placed_fine(vb, sb, tb))
        decoded = (fines[-1] >= filters.occupancy).reshape(len(lb), -1).any(1)
        usable += int((np.isin(lb, wanted_ids) & decoded & ~misordered(
            [models.labels[int(i)] for i in lb], tb[:, 2].numpy(), cond.present_heights,
            models.label_above)).sum())
        if usable >= n:
            break
    # A requested label is a promise: candidates of other labels are never handed back, so a
    # rare label, or one drawn on the wrong side of the assembly (arms of a chair under its
    # seat), draws more batches. Contact and overlap are left to the fallback: a neck's thin top
    # pools away in the 32^3 assembly that contact is tested on, and drawing until a head
    # "touches" it traded a head right on the neck for one beside it (guitar_0000 in the demo).
    z, labels, label_prob, s, t, placed, vox = (
        batches[0] if len(batches) == 1 else
        [np.concatenate(c) if isinstance(c[0], np.ndarray) else torch.cat(c)
         for c in zip(*batches)])
    m = len(z)
    if wanted is not None:
        allowed = np.isin(labels, wanted_ids)
        if not allowed.any():
            raise NoPartError(f"the {model} model offered no {' or '.join(wanted)} part "
                              f"for this assembly in {m} candidates; try another seed or "
                              f"model")
    else:
        # A second seat or body is rarely wanted: prefer labels the assembly lacks.
        missing = [models.labels.index(lb) for lb in models.labels
                   if lb not in cond.present_labels]
        allowed = np.isin(labels, missing) if missing else None
    label_ok = allowed  # before excluded near-copies are masked too
    if exclude:
        # Never hand back an excluded latent (the part being replaced): mask near-copies.
        ex = np.asarray(exclude)
        d = np.linalg.norm(z.numpy()[:, None] - ex[None], axis=2).min(1) / np.sqrt(z.shape[1])
        near = d < filters.min_latent_distance
        allowed = ~near if allowed is None else (allowed & ~near)
    fine = np.concatenate(fines) if fines else placed_fine(vox, s, t)
    scores = candidate_scores(models, cond, filters, labels, t, placed, asm32, fine=fine, vox=vox)
    names = [models.labels[int(lb)] for lb in labels]
    # Rank every candidate (filter-passing ones first, most diverse first); mesh down the
    # ranking until n meshes exist: the implicit decoder can find a part empty that the
    # voxel decoder did not.
    ranking, stats = select_diverse(z.numpy(), m, scores, filters, allowed=allowed,
                                    existing=existing)                                # 7
    if wanted is not None:
        ranking = [i for i in ranking if allowed[i]]
    passing = stats.kept
    # ranks below ``plausible`` pass every rule and are like some real part of their label
    plausible = passing - stats.implausible
    stats.kept = stats.fallback = 0
    lap("place", 0.3)
    contact = ContactField.of(cond.grid) if filters.snap_voxels > 0 else None
    placement = RefinedPlacements(models, vox, s, t, cond.grid, asm32, filters, ranking, batch=n,
                                  limits=scores.limit,
                                  order=lambda cand, tt: misordered(
                                      [names[j] for j in cand], tt, cond.present_heights,
                                      models.label_above))
    suggestions: list[Suggestion] = []
    # Meshes of plausible candidates that touched at 32^3 but whose decoded part stays detached
    # after the snap, or has a piece that touches nothing: handed back only if too few others
    # mesh (at most max(n, 4) of them, bounding the extra decodes; automated synthesis asks for
    # n = 1), but before any candidate that fails a rule or is like no real part: a set of
    # bar-stool legs with one leg short of the seat beat the melted tangle that touched it
    # (chair_0000 of the demo).
    held: list[Suggestion] = []
    for item in meshing_order(ranking, plausible, passing, scores.misordered, names,
                              suggestions, n):
        if len(suggestions) == n:
            break
        if item is None:
            stats.fallback += len(held[:n - len(suggestions)])
            suggestions += held[:n - len(suggestions)]
            held = []
            continue
        rank, i = item
        try:
            verts, faces = mesh_latent(models, z[i], resolution, vox[i:i + 1])        # 8
        except MeshingError:
            stats.empty += 1
            continue
        si, ti = placement(i)                                                         # 8
        shift, gap, pieces = np.zeros(3), 0.0, 0
        if contact is not None:
            got = snap(contact, verts * si + ti, faces, filters.snap_voxels, filters.snap_overlap,
                       filters.contact_shell)
            shift, gap, pieces = got.shift, got.gap, got.detached
            ti = ti + shift
        # The mesh, not the voxel reconstruction: a star base's spokes the voxel decoder keeps
        # can vanish in the implicit field, leaving a bare pole (docs/RESULTS.md, session 49).
        small = models.part_bank is not None and bool(models.part_bank.undersized(
            mesh_extent(verts, si)[None], labels[i:i + 1])[0])
        sug = Suggestion(
            verts=to_world(verts, si, ti, cond.frame), faces=faces,                   # 9
            label=models.labels[int(labels[i])], label_prob=float(label_prob[i]),
            latent=z[i].numpy().copy(), scale=si, translation=ti,
            scores={"overlap": float(scores.overlap[i]), "contact": bool(scores.contact[i]),
                    "overlap_limit": float(filters.max_overlap if scores.limit is None
                                           else scores.limit[i]),
                    "misordered": bool(scores.misordered[i]),
                    "snap": float(np.linalg.norm(shift)), "gap_voxels": float(gap),
                    "detached_pieces": int(pieces), "passed": rank < passing,
                    "wanted": label_ok is None or bool(label_ok[i]),
                    "plausible": not small and (scores.implausible is None
                                                or not bool(scores.implausible[i])),
                    "undersized": small})
        if rank < plausible and (left_off(gap, pieces) or small) and len(held) < max(n, 4):
            held.append(sug)  # shown only if too few others mesh, as a detached part is
            stats.detached += not small
            stats.undersized += small
            continue
        if rank < passing:
            stats.kept += 1
        else:
            stats.fallback += 1
        suggestions.append(sug)
        lap("decode_mesh", 0.3 + 0.7 * len(suggestions) / n)
    if not suggestions:
        raise AssemblyError(f"the {model} model produced no usable part for this assembly "
                            f"(all {m} candidates decoded empty); try another seed or model")
    out = stats.as_dict()
    if placement.refiner is not None:  # corrections kept, and undone for breaking a rule
        out.update(refined=placement.kept, refine_undone=placement.rejected)
    return suggestions, out, timings


def suggest_round(models: Models, assembly: Assembly, n: int, model: str, seed: int,
                  label: str | Sequence[str] | None = None, resolution: int = 64,
                  filters: FilterConfig | None = None,
                  exclude: list[np.ndarray] | None = None,
                  progress: Progress = _no_progress) -> Round:
    """Algorithm 1, steps 1-9, for one assembly."""
    validate_n(n)
    cond = condition_on(models, assembly)
    suggestions, stats, timings = propose(models, cond, n, model, seed, label, resolution,
                                          filters, exclude=exclude, progress=progress)
    timings = {**cond.timings, **timings}
    label = label if label is None or isinstance(label, str) else tuple(label)
    return Round(suggestions, cond, model, int(seed), stats, timings, label, resolution,
                 excluded=list(exclude or []))
