"""Baselines scored by ``weights_tools.evaluate`` beside the PSNs.

(a) ``Retrieval``: part retrieval by assembly context. Every training pair (partial assembly,
    target part) is encoded with the bundle's own encoder (the PSNs' condition y); a query
    assembly is encoded the same way and the targets of the nearest training conditions
    (Euclidean in y) are returned, each placed at its ground-truth placement (its mesh is
    already in the shape frame). Synthesis retrieves iteratively.
(b) ``ShapeAE``: an IM-NET-style whole-shape baseline at 32^3: a small voxel autoencoder on
    whole shapes (union of the placed part grids, 2x2x2-pooled) with a GAUSSIAN in latent space
    (mean and full covariance of the training latents) instead of IM-NET's latent GAN, because
    the CPU budget is minutes. Samples are decoded and meshed by marching cubes.
(c) The training set itself is a reference row (no code here: evaluate samples training shapes).

Baseline weights are cached under ``runs/<category>/baselines/`` as safetensors + a JSON record
(sha256, config, training info), like ``diverse_parts.engine.weights.save_module``.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from safetensors.torch import load_file, save_file

from diverse_parts.engine.meshing import MeshingError, grid_to_mesh
from diverse_parts.engine.models.pcn import prepare_volume
from diverse_parts.engine.weights import WeightsError, sha256_file

from .pairs import assembly_volumes, make_pairs

Mesh = tuple[np.ndarray, np.ndarray]


# ---- (a) part retrieval ----------------------------------------------------------------------

@dataclass
class Retrieved:
    part: int            # global part index in the dataset (a training part)
    label: str
    distance: float      # to the query condition y


class Retrieval:
    """Nearest training assembly context -> its target part, at its ground-truth placement."""

    def __init__(self, dataset, autoencoder: nn.Module, seed: int = 0,
                 max_per_shape: int | None = None, batch: int = 64):
        self.ds = dataset
        self.ae = autoencoder
        pairs = make_pairs(dataset, "train", seed, max_per_shape=max_per_shape)
        ys = []
        with torch.no_grad():
            for i in range(0, len(pairs), batch):
                vol = assembly_volumes(dataset, pairs, np.arange(i, min(i + batch, len(pairs))))
                ys.append(self.ae.encode(prepare_volume(vol)))
        self.y = torch.cat(ys)
        self.target = pairs.target_part

    @torch.no_grad()
    def query(self, assembly_grid: np.ndarray, n: int, exclude_labels: set[str] = frozenset()
              ) -> list[Retrieved]:
        """The ``n`` nearest distinct target parts (labels in ``exclude_labels`` skipped unless
        nothing else is left)."""
        y = self.ae.encode(prepare_volume(assembly_grid))
        d = torch.cdist(y, self.y)[0].numpy()
        out, seen = [], set()
        for allow_excluded in (False, True):
            for k in np.argsort(d, kind="stable"):
                p = int(self.target[k])
                label = self.ds.label_name(p)
                if p in seen or (label in exclude_labels and not allow_excluded):
                    continue
                seen.add(p)
                out.append(Retrieved(p, label, float(d[k])))
                if len(out) == n:
                    return out
        return out

    def synthesize(self, n_parts: int, seed: int) -> list[int]:
        """A shape of ``n_parts`` training parts: a random training part of the first label,
        then the retrieved part for the growing assembly, one at a time."""
        rng = np.random.default_rng(seed)
        first = self.ds.labels[0]
        starts = [p for p in self.ds.split_parts("train") if self.ds.label_name(p) == first]
        parts = [int(rng.choice(starts))]
        grid = self.ds.placed_grids(parts[0]).copy()
        while len(parts) < n_parts:
            have = {self.ds.label_name(p) for p in parts}
            nxt = self.query(grid, 1, exclude_labels=have)[0].part
            parts.append(nxt)
            grid |= self.ds.placed_grids(nxt)
        return parts


# ---- (b) whole-shape voxel autoencoder + latent Gaussian ------------------------------------

@dataclass
class ShapeAEConfig:
    res: int = 32
    channels: tuple = (16, 32, 64, 128)
    latent_dim: int = 64

    def to_dict(self) -> dict:
        d = asdict(self)
        d["channels"] = list(self.channels)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "ShapeAEConfig":
        d = dict(d)
        d["channels"] = tuple(d.get("channels", cls.channels))
        return cls(**d)


class ShapeAE(nn.Module):
    """32^3 -> 2^3 conv encoder (k4 s2), FC latent; mirrored decoder; latent Gaussian buffers."""

    def __init__(self, cfg: ShapeAEConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or ShapeAEConfig()
        n = len(cfg.channels)
        self.bottom = cfg.res >> n
        flat = cfg.channels[-1] * self.bottom ** 3
        enc, cin = [], 1
        for c in cfg.channels:
            enc += [nn.Conv3d(cin, c, 4, 2, 1), nn.LeakyReLU(0.2)]
            cin = c
        self.encoder = nn.Sequential(*enc, nn.Flatten(), nn.Linear(flat, cfg.latent_dim))
        self.dec_fc = nn.Sequential(nn.Linear(cfg.latent_dim, flat), nn.LeakyReLU(0.2))
        chans = list(cfg.channels[::-1]) + [1]
        dec = []
        for i in range(n):
            dec.append(nn.ConvTranspose3d(chans[i], chans[i + 1], 4, 2, 1))
            if i < n - 1:
                dec.append(nn.LeakyReLU(0.2))
        self.decoder = nn.Sequential(*dec)
        self.register_buffer("latent_mean", torch.zeros(cfg.latent_dim))
        self.register_buffer("latent_chol", torch.eye(cfg.latent_dim))

    def encode(self, vol: torch.Tensor) -> torch.Tensor:
        return self.encoder(vol)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        c = self.cfg.channels[-1]
        return self.decoder(self.dec_fc(z).view(-1, c, self.bottom, self.bottom, self.bottom))

    @torch.no_grad()
    def fit_gaussian(self, z: torch.Tensor) -> None:
        self.latent_mean.copy_(z.mean(0))
        cov = torch.cov(z.T) + 1e-4 * torch.eye(z.shape[1])  # ridge: fewer shapes than dims ok
        self.latent_chol.copy_(torch.linalg.cholesky(cov))

    @torch.no_grad()
    def sample(self, n: int, generator: torch.Generator) -> torch.Tensor:
        eps = torch.randn(n, self.cfg.latent_dim, generator=generator)
        return self.latent_mean + eps @ self.latent_chol.T


def shape_volumes(dataset, shapes: np.ndarray, res: int = 32) -> torch.Tensor:
    """Whole shapes (union of their placed part grids), pooled to ``res``: [S, 1, r, r, r]."""
    out = []
    for s in shapes:
        grids = dataset.placed_grids(np.asarray(list(dataset.parts_of_shape(int(s)))))
        out.append(prepare_volume(grids.any(0), res))
    return torch.cat(out)


def train_shape_ae(dataset, seconds: float, seed: int = 0, batch: int = 32, lr: float = 1e-3,
                   cfg: ShapeAEConfig | None = None, log=print) -> tuple[ShapeAE, dict]:
    """Train for a wall-clock budget (whole epochs), then fit the latent Gaussian."""
    torch.manual_seed(seed)
    model = ShapeAE(cfg)
    vols = shape_volumes(dataset, dataset.train_shapes, model.cfg.res)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    gen = torch.Generator().manual_seed(seed)
    t0, epochs, loss = time.perf_counter(), 0, float("nan")
    while time.perf_counter() - t0 < seconds:
        perm = torch.randperm(len(vols), generator=gen)
        total = 0.0
        for i in range(0, len(vols), batch):
            x = vols[perm[i:i + batch]]
            l = F.binary_cross_entropy_with_logits(model.decode(model.encode(x)), x)
            opt.zero_grad()
            l.backward()
            opt.step()
            total += float(l.detach()) * len(x)
        epochs += 1
        loss = total / len(vols)
        if epochs % 10 == 0:
            log(f"shape AE epoch {epochs}: bce {loss:.4f} ({time.perf_counter() - t0:.0f} s)")
    model.eval()
    with torch.no_grad():
        z = torch.cat([model.encode(vols[i:i + 128]) for i in range(0, len(vols), 128)])
        recon = torch.sigmoid(model.decode(z[:128])) >= 0.5
        tgt = vols[:128] >= 0.5
        iou = ((recon & tgt).flatten(1).sum(1) / (recon | tgt).flatten(1).sum(1).clamp(min=1))
    model.fit_gaussian(z)
    info = {"epochs": epochs, "seconds": time.perf_counter() - t0, "train_bce": loss,
            "train_iou": float(iou.mean()), "shapes": int(len(vols)), "seed": seed,
            "latent_model": "gaussian (full covariance) over training latents"}
    return model, info


def save_baseline(directory: Path, name: str, model: nn.Module, cfg, info: dict) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    st = directory / f"{name}.safetensors"
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    save_file(tensors, str(st), metadata={"name": name, "format": "pt"})
    rec = {"class": type(model).__name__, "config": cfg.to_dict(), "sha256": sha256_file(st),
           "extra": info}
    tmp = directory / f"{name}.json.tmp"
    tmp.write_text(json.dumps(rec, indent=2, sort_keys=True))
    os.replace(tmp, directory / f"{name}.json")


def load_shape_ae(directory: Path, name: str = "shape_ae") -> tuple[ShapeAE, dict]:
    rec_path, st = directory / f"{name}.json", directory / f"{name}.safetensors"
    if not rec_path.is_file() or not st.is_file():
        raise WeightsError(f"{directory}: no cached {name} (train it with --train-baselines)")
    rec = json.loads(rec_path.read_text())
    if sha256_file(st) != rec.get("sha256"):
        raise WeightsError(f"{st}: sha256 mismatch")
    model = ShapeAE(ShapeAEConfig.from_dict(rec["config"]))
    model.load_state_dict(load_file(str(st)))
    return model.eval(), rec.get("extra", {})


@torch.no_grad()
def sample_shape_meshes(model: ShapeAE, n: int, seed: int, max_tries: int = 4
                        ) -> tuple[list[Mesh], int]:
    """``n`` decoded, marching-cubed shapes in [-0.5, 0.5]^3; a sample that decodes empty is
    redrawn (up to ``max_tries`` rounds). Returns (meshes, number of empty decodes)."""
    gen = torch.Generator().manual_seed(int(seed))
    meshes, empty = [], 0
    for _ in range(max_tries):
        z = model.sample(n - len(meshes), gen)
        occ = torch.sigmoid(model.decode(z))[:, 0].numpy()
        for o in occ:
            try:
                meshes.append(grid_to_mesh(o, (-0.5,) * 3, (0.5,) * 3, 0.5))
            except MeshingError:
                empty += 1
        if len(meshes) == n:
            break
    return meshes, empty
