"""Part composition network: a volumetric part autoencoder and the localisation networks.

Convolutions run at 32^3 (CPU budget). Dataset grids are 64^3 and are brought down by
``prepare_volume``: 2x2x2 average pooling, giving the fraction of occupied fine voxels per coarse
voxel (a soft target for the reconstruction loss). Binary targets/IoU use ``>= 0.5``
(``binarize``): a coarse voxel is occupied when at least half of its 8 fine voxels are.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from .. import frames
from .config import AutoencoderConfig, LocalizerConfig

Tensor = torch.Tensor


def prepare_volume(grid: np.ndarray | Tensor, res: int = 32) -> Tensor:
    """Bool/0-1 grids ``[B, R, R, R]`` (or ``[R, R, R]``) -> float ``[B, 1, res, res, res]``.

    Average pooling by ``R // res`` per axis (R=64, res=32: 2x2x2). ``grid[x, y, z]`` order is
    kept, so the result is directly a ``(N, C, X, Y, Z)`` volume for frames.place_volume.
    """
    g = torch.as_tensor(np.asarray(grid) if not isinstance(grid, Tensor) else grid)
    if g.dim() == 3:
        g = g[None]
    g = g.to(torch.float32)[:, None]
    k = g.shape[-1] // res
    if k * res != g.shape[-1]:
        raise ValueError(f"grid resolution {g.shape[-1]} is not a multiple of {res}")
    return F.avg_pool3d(g, k) if k > 1 else g


def binarize(vol: Tensor) -> Tensor:
    """Soft occupancy (or probability) -> bool occupancy, threshold 0.5 (inclusive)."""
    return vol >= 0.5


def iou(pred: Tensor, target: Tensor) -> Tensor:
    """Per-sample IoU of bool volumes ``[B, ...]``; empty-vs-empty counts as 1."""
    p = pred.reshape(pred.shape[0], -1)
    g = target.reshape(target.shape[0], -1)
    inter = (p & g).sum(1).float()
    union = (p | g).sum(1).float()
    return torch.where(union > 0, inter / union.clamp(min=1), torch.ones_like(union))


def _conv_stack(channels: tuple, leaky: float, cin: int = 1) -> nn.Sequential:
    layers = []
    for c in channels:
        layers += [nn.Conv3d(cin, c, 4, stride=2, padding=1, bias=False), nn.BatchNorm3d(c),
                   nn.LeakyReLU(leaky)]
        cin = c
    return nn.Sequential(*layers)


def zero_start_mlp(dims: list[int], out: int, leaky: float) -> nn.Sequential:
    """Linear + leaky ReLU through ``dims``, then a linear layer to ``out`` that starts at zero
    (the network's first outputs are its output activation at 0, whatever the input)."""
    fcs = []
    for a, b in zip(dims[:-1], dims[1:]):
        fcs += [nn.Linear(a, b), nn.LeakyReLU(leaky)]
    fcs.append(nn.Linear(dims[-1], out))
    nn.init.zeros_(fcs[-1].weight)
    nn.init.zeros_(fcs[-1].bias)
    return nn.Sequential(*fcs)


class PartAutoencoder(nn.Module):
    """Encoder 32->16->8->4->2 (k4 s2 p1, BN, leaky ReLU) + FC -> sigmoid latent; mirrored decoder.

    The same encoder encodes assemblies (union of placed parts in the shape grid) into the
    condition y used by the PSNs and the assembly-aware localiser.
    """

    def __init__(self, cfg: AutoencoderConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or AutoencoderConfig()
        n = len(cfg.channels)
        self.bottom = cfg.res >> n
        if self.bottom < 1 or (self.bottom << n) != cfg.res:
            raise ValueError("res must be divisible by 2**len(channels)")
        flat = cfg.channels[-1] * self.bottom ** 3
        self.encoder = _conv_stack(cfg.channels, cfg.leaky)
        self.enc_fc = nn.Linear(flat, cfg.latent_dim)
        self.dec_fc = nn.Sequential(nn.Linear(cfg.latent_dim, flat), nn.LeakyReLU(cfg.leaky))
        layers = []
        chans = list(cfg.channels[::-1]) + [1]
        for i in range(n):
            last = i == n - 1
            layers.append(nn.ConvTranspose3d(chans[i], chans[i + 1], 4, stride=2, padding=1,
                                             bias=last))
            if not last:
                layers += [nn.BatchNorm3d(chans[i + 1]), nn.LeakyReLU(cfg.leaky)]
        self.decoder = nn.Sequential(*layers)

    def encode(self, vol: Tensor) -> Tensor:
        """``vol [B, 1, res, res, res]`` in [0, 1] -> latent ``z [B, latent_dim]`` in (0, 1)."""
        h = self.encoder(vol).flatten(1)
        return torch.sigmoid(self.enc_fc(h))

    def decode(self, z: Tensor) -> Tensor:
        """``z [B, latent_dim]`` -> occupancy logits ``[B, 1, res, res, res]``."""
        c = self.cfg.channels[-1]
        h = self.dec_fc(z).view(-1, c, self.bottom, self.bottom, self.bottom)
        return self.decoder(h)

    def forward(self, vol: Tensor) -> tuple[Tensor, Tensor]:
        z = self.encode(vol)
        return self.decode(z), z


class Localizer(nn.Module):
    """Predicts the placement (s, t) of a normalised part volume; optionally from the assembly too.

    ``forward(vol [B,1,res,res,res], y [B,latent] | None) -> (s [B], t [B,3])`` with
    ``s = sigmoid(.)`` in (0, 1) and ``t = 0.5 tanh(.)`` in [-0.5, 0.5]^3 (the shape box).
    """

    def __init__(self, cfg: LocalizerConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or LocalizerConfig()
        n = len(cfg.channels)
        bottom = cfg.res >> n
        self.convs = _conv_stack(cfg.channels, cfg.leaky)
        feat = cfg.channels[-1] * bottom ** 3
        self.assembly_convs = (_conv_stack(cfg.channels, cfg.leaky)
                               if cfg.assembly_aware and cfg.assembly_convs else None)
        dims = [feat * (2 if self.assembly_convs is not None else 1)
                + (cfg.latent_dim if cfg.assembly_aware else 0)]
        # Start near the data's typical placement (s ~ 0.5, t ~ 0) rather than at random.
        self.fc = zero_start_mlp([*dims, *cfg.hidden], 4, cfg.leaky)

    def forward(self, vol: Tensor, y: Tensor | None = None, assembly: Tensor | None = None
                ) -> tuple[Tensor, Tensor]:
        """``assembly [B,1,res,res,res]``: the assembly volume y encodes (needed only when the
        config has ``assembly_convs``)."""
        return self.features(vol, y, assembly)[1:]

    def features(self, vol: Tensor, y: Tensor | None = None, assembly: Tensor | None = None
                 ) -> tuple[Tensor, Tensor, Tensor]:
        """``(hidden [B, hidden[-1]], s, t)``: the last hidden layer's activations (what the
        placement sampler reads) and the placement."""
        h = self.convs(vol).flatten(1)
        if self.cfg.assembly_aware:
            if y is None:
                raise ValueError("assembly-aware localiser needs the assembly code y")
            parts = [h, y]
            if self.assembly_convs is not None:
                if assembly is None:
                    raise ValueError("this localiser also needs the assembly volume")
                parts.insert(1, self.assembly_convs(assembly).flatten(1))
            h = torch.cat(parts, dim=1)
        hidden = self.fc[:-1](h)
        out = self.fc[-1](hidden)
        return hidden, torch.sigmoid(out[:, 0]), 0.5 * torch.tanh(out[:, 1:])

    def place(self, vol: Tensor, y: Tensor | None = None, out_res: int | None = None,
              assembly: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """Predict (s, t) and resample ``vol`` into the shape grid: ``(placed, s, t)``."""
        s, t = self(vol, y, assembly)
        return frames.place_volume(vol, s, t, out_res), s, t


def recon_loss(logits: Tensor, part: Tensor, recon: str = "bce", iou_weight: float = 0.5
               ) -> Tensor:
    """Per-sample reconstruction loss ``[B]``: BCE (or MSE), plus with "bce+iou" a soft-IoU
    term, the metric itself, weighted so that thin parts count."""
    if recon in ("bce", "bce+iou"):
        l_rec = F.binary_cross_entropy_with_logits(logits, part, reduction="none")
    else:
        l_rec = (torch.sigmoid(logits) - part) ** 2
    l_rec = l_rec.flatten(1).mean(1)
    if recon == "bce+iou":
        p, g = torch.sigmoid(logits).flatten(1), part.flatten(1)
        inter = (p * g).sum(1)
        l_rec = l_rec + iou_weight * (1 - inter / (p + g - p * g).sum(1).clamp(min=1e-6))
    return l_rec


def pcn_losses(ae_logits: Tensor, part: Tensor, placed_gt: Tensor, s_hat: Tensor, t_hat: Tensor,
               s: Tensor, t: Tensor, recon: str = "bce", iou_weight: float = 0.5
               ) -> dict[str, Tensor]:
    """The paper's per-sample loss, averaged over the batch.

    recon(part, reconstruction) + MSE(placed part, placed reconstruction) + |s - s_hat|
    + ||t - t_hat||_2 (a per-sample Euclidean norm, not one norm over the batch).
    """
    l_rec = recon_loss(ae_logits, part, recon, iou_weight)
    placed = frames.place_volume(torch.sigmoid(ae_logits), s_hat, t_hat, placed_gt.shape[-1])
    l_placed = ((placed - placed_gt) ** 2).flatten(1).mean(1)
    l_s = (s - s_hat).abs()
    l_t = torch.linalg.vector_norm(t - t_hat, dim=1)
    return {"recon": l_rec.mean(), "placed": l_placed.mean(), "scale": l_s.mean(),
            "translation": l_t.mean()}
