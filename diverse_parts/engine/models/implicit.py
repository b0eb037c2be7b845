"""Implicit part decoder (IM-NET style), narrow enough for CPU inference.

Each hidden layer sees ``[h, xyz, z]``. Its weight is split into the blocks acting on h, xyz and
z; the z block (plus bias) is evaluated once per part (``latent_terms``), so decoding M points of
one part costs only the h/xyz matmuls — the engine's coarse-to-fine meshing relies on this.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import ImplicitConfig

Tensor = torch.Tensor


class ImplicitDecoder(nn.Module):
    """``forward(points [B, M, 3] (part frame, [-0.5,0.5]^3), z [B, latent]) -> logits [B, M]``."""

    def __init__(self, cfg: ImplicitConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or ImplicitConfig()
        self.layers = nn.ModuleList()
        prev = 0
        if cfg.prior_stencil and not cfg.voxel_prior:
            raise ValueError("prior_stencil needs voxel_prior")
        k = 2 * cfg.prior_stencil + 1
        self.n_prior = k ** 3 if cfg.voxel_prior else 0
        self.n_point = 3 + self.n_prior  # xyz (+ the voxel prior at the stencil's offsets)
        # one-hot k^3 kernels; channel c shifts by the c-th offset of the k x k x k block, in
        # C order (x slowest), each offset in -prior_stencil..prior_stencil voxels
        self.register_buffer("_shift_kernels", torch.eye(k ** 3).reshape(-1, 1, k, k, k),
                             persistent=False)
        for w in cfg.hidden:
            self.layers.append(nn.Linear(prev + self.n_point + cfg.latent_dim, w))
            prev = w
        self.out = nn.Linear(prev, 1)

    def latent_terms(self, z: Tensor) -> list[Tensor]:
        """Per layer ``z @ W_z^T + b``: ``[B, width]`` each, computed once per part."""
        d = self.cfg.latent_dim
        return [F.linear(z, lin.weight[:, -d:], lin.bias) for lin in self.layers]

    def forward_terms(self, points: Tensor, terms: list[Tensor], vox: Tensor | None = None,
                      prior: Tensor | None = None) -> Tensor:
        """Decode ``points [B, M, 3]`` given ``latent_terms(z)``; returns logits ``[B, M]``.

        ``vox [B, 1, 32, 32, 32]``: the PCN's reconstruction of z, sampled here at the points
        (configs with ``voxel_prior``; ignored otherwise). ``prior``: ``prior_volume(vox)``
        instead, for callers that decode one part in several passes (meshing)."""
        d, k = self.cfg.latent_dim, self.n_point
        if self.cfg.voxel_prior:
            if prior is None:
                if vox is None:
                    raise ValueError("this decoder needs the voxel prior volume")
                prior = self.prior_volume(vox)
            points = torch.cat([points, self._sample(prior, points).to(points.dtype)], -1)
        if points.shape[0] == 1 and not torch.is_grad_enabled():
            return self._forward_one(points[0], [zt[0] for zt in terms])[None]
        h = None
        for lin, zt in zip(self.layers, terms):
            w = lin.weight
            nh = w.shape[1] - k - d
            pre = F.linear(points, w[:, nh:nh + k]) + zt[:, None, :]
            if h is not None:
                pre = pre + F.linear(h, w[:, :nh])
            h = F.leaky_relu(pre, self.cfg.leaky)
        return self.out(h)[..., 0]

    def prior_volume(self, vox: Tensor) -> Tensor:
        """What the points sample: ``vox`` itself, or with a stencil one channel per offset,
        the prior shifted by it, on a grid ``prior_stencil`` voxels wider on every side (so that
        clamping at its border equals clamping at the prior's). One grid_sample of this volume
        gives all the stencil's samples (half the time of one sample per offset)."""
        if self.n_prior == 1:
            return vox
        k, r = self.cfg.prior_stencil, vox.shape[-1]
        e = torch.arange(-2 * k, r + 2 * k, device=vox.device).clamp(0, r - 1)
        pad = vox.index_select(2, e).index_select(3, e).index_select(4, e)  # replicate padding
        # one-hot kernels: output channel c is the padded prior shifted by offsets[c]
        return F.conv3d(pad, self._shift_kernels.to(vox.dtype))

    def _sample(self, prior: Tensor, points: Tensor) -> Tensor:
        n = prior.shape[-1]
        r = n - 2 * self.cfg.prior_stencil  # the prior's own resolution
        b, m = points.shape[:2]
        g = (2.0 * r / n * points[..., [2, 1, 0]]).reshape(b, 1, 1, m, 3).to(prior.dtype)
        out = F.grid_sample(prior, g, mode="bilinear", padding_mode="border",
                            align_corners=False)
        return out.reshape(b, self.n_prior, m).transpose(1, 2)

    def sample_prior(self, vox: Tensor, points: Tensor) -> Tensor:
        """The prior ``vox [B, 1, R, R, R]`` at ``points [B, M, 3]`` and at the stencil's
        neighbours (one prior voxel apart): ``[B, M, n_prior]``, the values
        ``frames.sample_volume`` gives (border-clamped) at ``point + offset``."""
        return self._sample(self.prior_volume(vox), points)

    def _forward_one(self, points: Tensor, terms: list[Tensor]) -> Tensor:
        """Inference for one part, ``points [M, k]``: the same sums as ``forward_terms`` with the
        latent term as the bias of the xyz product, the h product accumulated into it (addmm)
        and the activation in place; meshing decodes ~10^5 points per part, and these memory
        passes cost about as much as the matrix products."""
        d, k = self.cfg.latent_dim, self.n_point
        h = None
        for lin, zt in zip(self.layers, terms):
            w = lin.weight
            nh = w.shape[1] - k - d
            pre = F.linear(points, w[:, nh:nh + k], zt)
            if h is not None:
                pre = torch.addmm(pre, h, w[:, :nh].t())
            h = F.leaky_relu_(pre, self.cfg.leaky)
        return self.out(h)[..., 0]

    def forward(self, points: Tensor, z: Tensor, vox: Tensor | None = None) -> Tensor:
        return self.forward_terms(points, self.latent_terms(z), vox)
