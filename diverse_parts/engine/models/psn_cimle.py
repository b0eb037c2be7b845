"""Conditional IMLE PSN: G([y, noise]) -> z; each target is pulled towards the nearest of h
generated samples only, so every mode of the data keeps a sample near it.

Unlike the published code (one MLP with exactly 4 outputs), G maps one noise vector to one
latent, so any number of suggestions can be drawn at test time.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from .psn import PSNBase, PSNConfig, mlp


@dataclass
class CIMLEConfig(PSNConfig):
    hidden: int = 384  # h samples per pair make each step h x a plain MLP step: keep it narrower
    noise_dim: int = 32
    # h: samples per training pair. The paper's 4 collapses the codes (airplane wings' variance
    # ratio 0.22 against the real codes); 16 measured better in all three categories
    # (docs/RESULTS.md, sessions 26-27), at 4x the training steps' cost
    samples: int = 16
    lr: float = 3e-4
    epochs: int = 200


class CIMLE(PSNBase):
    kind = "cimle"

    def __init__(self, config: CIMLEConfig):
        super().__init__(config)
        c = config
        # 5 FC layers (paper), sigmoid output like the encoder's latents
        self.generator = mlp([c.cond_dim + c.noise_dim] + [c.hidden] * 4 + [c.latent_dim], final_act=nn.Sigmoid())

    def generate(self, yn: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """yn [B, C], noise [B, k, E] -> [B, k, D]."""
        b, k, _ = noise.shape
        return self.generator(torch.cat([yn[:, None, :].expand(b, k, -1), noise], -1))

    def nearest(self, y: torch.Tensor, z: torch.Tensor, noise: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Generated samples [B, h, D] for the given noise and the index [B] of the one nearest
        (Euclidean) to each target."""
        fake = self.generate(self.norm_y(y), noise)
        with torch.no_grad():
            d2 = ((fake - z[:, None, :]) ** 2).sum(-1)
            idx = d2.argmin(1)
        return fake, idx

    def loss(self, y: torch.Tensor, z: torch.Tensor, generator: torch.Generator | None = None,
             noise: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        c = self.config
        if noise is None:
            noise = torch.randn(y.shape[0], c.samples, c.noise_dim, generator=generator, device=y.device)
        fake, idx = self.nearest(y, z, noise)
        best = fake[torch.arange(fake.shape[0], device=y.device), idx]
        mse = ((best - z) ** 2).mean()
        return {"loss": mse, "min_dist": (best - z).norm(dim=-1).mean().detach()}

    @torch.no_grad()
    def sample(self, y: torch.Tensor, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        noise = torch.randn(y.shape[0], n, self.config.noise_dim, generator=generator, device=y.device)
        return self.generate(self.norm_y(y), noise)
