"""The codes of the training split's real parts, per label: how far is a candidate from any?

A PSN can draw a latent whose part is like no real one: session 27's h = 16 cIMLE decodes a
quarter of its chair legs to shapes farther from every real legs part than 95 % of the test
legs are, some of them melted tangles that still touch the assembly and pass every placement
rule. The bank holds codes of what parts decode to (``pipeline.reconstruction_code``: the
voxel reconstruction, encoded again), so it judges the shape, not the raw draw.
Selection ranks the candidates this bank calls implausible after the plausible ones
(``selection.select_diverse``), so they are shown only when too few others pass.

The codes are stored as bytes (a latent lies in (0, 1); 1/255 steps move a distance by far
less than the thresholds' 0.1), which keeps a bundle under the size limit.
Distances are per-dimension RMS (as ``FilterConfig.min_latent_distance``). A label's threshold
is a percentile of its own codes' leave-one-out distances (each training part to the nearest
other one): a real part the bank has not seen lies within it about that often. The test split
is left out of it, so the evaluation that scores a bundle on those parts is not read back by
the bundle (bundles before session 43 took the percentile of the test parts' distances).

A code near a real part's can still decode, at the size the head places it, to a part far
smaller than any real one: session 49 found 6 of 100 synthesized chairs standing on a bare pole or
a stub 0.04-0.15 of the shape frame wide, where the narrowest reconstruction of real training legs is
0.19 wide; their voxel reconstructions kept the star base's spokes, which the implicit field
dropped. So the bank also keeps, per label and axis, a floor on the box of a placed part's mesh
(``min_extent``): ``extent_share`` of the ``extent_percentile``-th percentile of its training
parts' boxes, at their real scales. A mesh under it along any axis counts as like no real part
(``undersized``); selection holds it back as it holds a part off the assembly.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from .config import ConfigBase

PERCENTILE = 95.0
# A threshold never falls below the distance under which selection calls two codes duplicates
# (FilterConfig.min_latent_distance): procedural guitar necks are all alike, and at their 95th
# percentile (0.003) every candidate neck would read as like no real one.
FLOOR = 0.05
# A placed part's box must reach this share of the EXTENT_PERCENTILE-th percentile of its
# label's real boxes along every axis: half, so that the bundle's own reconstructions of real
# parts pass with room to spare, and a bare pole in place of chair legs (a fifth as wide) fails.
EXTENT_SHARE = 0.5
EXTENT_PERCENTILE = 1.0


def mesh_extent(verts: np.ndarray, s: float) -> np.ndarray:
    """[3] box size (x, y, z, shape-frame units) of a part-frame mesh placed at scale ``s``."""
    v = np.asarray(verts, dtype=np.float64).reshape(-1, 3)
    return (v.max(0) - v.min(0)) * float(s) if len(v) else np.zeros(3)


def grid_extent(occ: np.ndarray, s: np.ndarray) -> np.ndarray:
    """[m, 3] box sizes (x, y, z, shape-frame units) of part-frame grids ``occ [m, R, R, R]``
    (bool) placed at scales ``s [m]``: the span of their occupied cells, each 1/R of the part
    frame. An empty one: 0."""
    occ = np.asarray(occ, dtype=bool)
    r = occ.shape[-1]
    out = np.zeros((len(occ), 3))
    for axis in range(3):
        other = tuple(a for a in (1, 2, 3) if a != axis + 1)
        hit = occ.any(axis=other)  # [m, R] cells along this axis that hold any of the part
        first = np.argmax(hit, axis=1)
        last = r - 1 - np.argmax(hit[:, ::-1], axis=1)
        out[:, axis] = np.where(hit.any(1), (last - first + 1) / r, 0.0)
    return out * np.asarray(s, dtype=np.float64).reshape(-1, 1)


@dataclass
class PartBankConfig(ConfigBase):
    count: int = 0                # codes in the bank
    latent_dim: int = 128
    labels: tuple = ()            # label names, index order
    threshold: tuple = ()         # per label: the largest plausible distance (per-dim RMS)
    percentile: float = PERCENTILE
    floor: float = FLOOR
    # per label: the (x, y, z) box floor of a placed part (``extent_share`` of the
    # ``extent_percentile``-th percentile of its real training parts' placed boxes); () in
    # banks before session 49: no floor
    min_extent: tuple = ()
    extent_share: float = EXTENT_SHARE
    extent_percentile: float = EXTENT_PERCENTILE


class PartCodeBank(nn.Module):
    def __init__(self, config: PartBankConfig):
        super().__init__()
        self.config = config
        self.register_buffer("codes_u8", torch.zeros(config.count, config.latent_dim,
                                                     dtype=torch.uint8))
        self.register_buffer("label", torch.zeros(config.count, dtype=torch.uint8))

    @property
    def codes(self) -> torch.Tensor:
        return self.codes_u8.float() / 255.0

    @torch.no_grad()
    def nearest(self, z: torch.Tensor | np.ndarray, labels: np.ndarray
                ) -> tuple[np.ndarray, torch.Tensor]:
        """Per code ``z[k]``: the per-dimension RMS distance to the nearest bank code of label
        ``labels[k]`` (inf for a label the bank has no code of) and that code (``z[k]`` itself
        where there is none)."""
        z = torch.as_tensor(np.asarray(z), dtype=torch.float32)
        labels = np.asarray(labels, dtype=np.int64)
        codes, bank_label = self.codes, self.label.numpy().astype(np.int64)
        out, near = np.full(len(z), np.inf), z.clone()
        for lb in np.unique(labels):
            rows, pool = labels == lb, bank_label == lb
            if pool.any():
                own = codes[torch.as_tensor(pool)]
                d = torch.cdist(z[torch.as_tensor(rows)], own).min(1)
                out[rows] = (d.values / np.sqrt(z.shape[1])).numpy()
                near[torch.as_tensor(rows)] = own[d.indices]
        return out, near

    def distance(self, z: torch.Tensor | np.ndarray, labels: np.ndarray) -> np.ndarray:
        """[m] per-dimension RMS distance of each code ``z[k]`` to the nearest bank code of
        label ``labels[k]`` (inf for a label the bank has no code of)."""
        return self.nearest(z, labels)[0]

    def plausible(self, z: torch.Tensor | np.ndarray, labels: np.ndarray) -> np.ndarray:
        """[m] bool: within the threshold of its label (a label without one: plausible)."""
        labels = np.asarray(labels, dtype=np.int64)
        limit = np.array([self.config.threshold[lb] if lb < len(self.config.threshold)
                          else np.inf for lb in labels], dtype=float)
        return self.distance(z, labels) <= limit

    def undersized(self, extent: np.ndarray, labels: np.ndarray) -> np.ndarray:
        """[m] bool: placed box ``extent [m, 3]`` (``mesh_extent``) under its label's floor
        along some axis (a label without a floor, or a bank without floors: never)."""
        floors = self.config.min_extent
        labels = np.asarray(labels, dtype=np.int64)
        limit = np.array([floors[lb] if lb < len(floors) and floors[lb] else (0.0,) * 3
                          for lb in labels], dtype=float).reshape(len(labels), 3)
        return (np.asarray(extent, dtype=float).reshape(len(labels), 3) < limit).any(1)

    @classmethod
    def fit(cls, codes: np.ndarray, labels: np.ndarray, names: tuple[str, ...],
            held_codes: np.ndarray | None = None, held_labels: np.ndarray | None = None,
            percentile: float = PERCENTILE, floor: float = FLOOR,
            extents: np.ndarray | None = None, extent_share: float = EXTENT_SHARE,
            extent_percentile: float = EXTENT_PERCENTILE) -> "PartCodeBank":
        """A bank of ``codes`` (the training split's parts); each label's threshold is the
        ``percentile`` of its bank codes' leave-one-out distances, at least ``floor``.
        ``held_codes``/``held_labels``: take the percentile of those held-out parts' distances
        to the bank instead (a label with fewer than 5 of them keeps the leave-one-out one). A
        label with fewer than 5 codes in all gets 1.0 (the latents lie in [0, 1]: everything
        passes). ``extents [len(codes), 3]``: the codes' real parts' placed boxes
        (``grid_extent``); each label of 5 or more gets ``extent_share`` of their
        ``extent_percentile``-th percentile, per axis, as its floor (``undersized``); None: no
        floors."""
        quantised = np.clip(np.rint(np.asarray(codes, np.float64) * 255), 0, 255).astype(np.uint8)
        codes = quantised.astype(np.float32) / 255.0  # as saved and loaded
        labels = np.asarray(labels, np.int64)
        if held_codes is None:
            held_codes, held_labels = np.zeros((0, codes.shape[1]), np.float32), np.zeros(0)
        held_codes = np.asarray(held_codes, np.float32)
        held_labels = np.asarray(held_labels, np.int64)
        cfg = PartBankConfig(count=len(codes), latent_dim=codes.shape[1], labels=tuple(names),
                             percentile=float(percentile), floor=float(floor))
        bank = cls(cfg)
        bank.codes_u8.copy_(torch.from_numpy(quantised))
        bank.label.copy_(torch.from_numpy(labels.astype(np.uint8)))
        threshold = []
        for lb in range(len(names)):
            held, own = held_codes[held_labels == lb], codes[labels == lb]
            if len(held) >= 5:
                d = bank.distance(held, np.full(len(held), lb))
            elif len(own) >= 5:
                full = torch.cdist(torch.from_numpy(own), torch.from_numpy(own))
                full.fill_diagonal_(np.inf)
                d = (full.min(1).values / np.sqrt(codes.shape[1])).numpy()
            else:
                d = np.ones(1)
            threshold.append(round(max(float(np.percentile(d, percentile)), floor), 6))
        cfg.threshold = tuple(threshold)
        if extents is not None:
            extents = np.asarray(extents, dtype=float).reshape(len(codes), 3)
            cfg.extent_share, cfg.extent_percentile = float(extent_share), float(extent_percentile)
            cfg.min_extent = tuple(
                tuple(round(float(extent_share * v), 4)
                      for v in np.percentile(extents[labels == lb], extent_percentile, axis=0))
                if (labels == lb).sum() >= 5 else () for lb in range(len(names)))
        return bank
