"""A per-label Gaussian over part latents: where initial parts are sampled from.

Fitted on the training parts' encoder codes (mean and a Cholesky factor of the covariance per
label, plus label frequencies), so ``initial_parts`` draws new parts from the learned latent
space rather than copying training parts.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from .config import ConfigBase


@dataclass
class PriorConfig(ConfigBase):
    latent_dim: int = 128
    num_labels: int = 4
    temperature: float = 0.8  # < 1 keeps samples nearer the typical part


class LatentPrior(nn.Module):
    def __init__(self, config: PriorConfig | None = None):
        super().__init__()
        self.config = c = config or PriorConfig()
        self.register_buffer("mean", torch.full((c.num_labels, c.latent_dim), 0.5))
        self.register_buffer("chol", torch.eye(c.latent_dim).repeat(c.num_labels, 1, 1) * 0.01)
        self.register_buffer("weight", torch.full((c.num_labels,), 1.0 / c.num_labels))

    @torch.no_grad()
    def fit(self, z: torch.Tensor, labels: torch.Tensor) -> "LatentPrior":
        c = self.config
        for k in range(c.num_labels):
            zk = z[labels == k].double()
            if len(zk) == 0:
                self.weight[k] = 0.0
                continue
            self.mean[k] = zk.mean(0).float()
            cov = torch.cov(zk.T) if len(zk) > 1 else torch.zeros(c.latent_dim, c.latent_dim)
            cov = cov + 1e-4 * torch.eye(c.latent_dim, dtype=cov.dtype)
            self.chol[k] = torch.linalg.cholesky(cov).float()
            self.weight[k] = float(len(zk)) / len(z)
        return self

    @torch.no_grad()
    def sample(self, n: int, generator: torch.Generator, label: int | None = None
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """``n`` latents [n, D] and their labels [n] (drawn by frequency unless given)."""
        c = self.config
        if label is None:
            labels = torch.multinomial(self.weight, n, replacement=True, generator=generator)
        else:
            labels = torch.full((n,), int(label), dtype=torch.long)
        eps = torch.randn(n, c.latent_dim, generator=generator)
        z = self.mean[labels] + c.temperature * torch.einsum("nij,nj->ni", self.chol[labels], eps)
        return z.clamp(0.0, 1.0), labels
