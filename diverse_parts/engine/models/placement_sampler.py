"""Placement sampler: where a part may go, not only where it goes on average.

The assembly-aware localiser regresses one placement. Where the rest of a shape leaves a part's
placement open (an airplane's wings mounted low, mid or high when no engine hangs under them, a
chair's arm height), that is the middle of what the data allows, and every synthesized shape
gets it: placing real airplane parts with the head cost 7 points of COV (RESULTS, session 11).

This small mixture density network reads the head's last hidden features and the assembly code
y, and gives a K-component diagonal Gaussian mixture over the head's residual
``(log s, tx, ty, tz)`` (the true placement minus the head's), learned on parts against full
and partial assemblies: the training split's, or better those of a dataset the head never saw
(``train --stage sampler --sampler-data``), since the head fits its own training parts more
closely than new ones and a sampler learned there draws too narrowly. Suggestion rounds add
one draw to the head's placement before the filters score it and the refiner corrects it
against the assembly; where the rest of the shape fixes the placement, the mixture is narrow
and the draw changes little.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from .config import ConfigBase

Tensor = torch.Tensor


@dataclass
class PlacementSamplerConfig(ConfigBase):
    in_dim: int = 192        # the head's last hidden layer (64) + y (128)
    hidden: int = 48
    components: int = 4
    mean_scale: float = 0.02  # residuals are a few hundredths: outputs start at that size
    sigma0: float = 0.01
    min_sigma: float = 5e-4
    max_sigma: float = 0.1
    leaky: float = 0.2


class PlacementSampler(nn.Module):
    """``forward(feats [B, in_dim]) -> (log_w [B,K], mu [B,K,4], log_sigma [B,K,4])``."""

    def __init__(self, cfg: PlacementSamplerConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or PlacementSamplerConfig()
        k = cfg.components
        self.net = nn.Sequential(nn.Linear(cfg.in_dim, cfg.hidden), nn.LeakyReLU(cfg.leaky),
                                 nn.Linear(cfg.hidden, k * 9))
        # features are standardised with the training set's statistics, stored with the weights
        self.register_buffer("feat_mean", torch.zeros(cfg.in_dim))
        self.register_buffer("feat_std", torch.ones(cfg.in_dim))

    @torch.no_grad()
    def set_normalisation(self, feats: Tensor) -> None:
        self.feat_mean.copy_(feats.mean(0))
        self.feat_std.copy_(feats.std(0) + 1e-4)

    def forward(self, feats: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        c = self.cfg
        o = self.net((feats - self.feat_mean) / self.feat_std).view(-1, c.components, 9)
        log_sigma = (o[..., 5:] + math.log(c.sigma0)).clamp(math.log(c.min_sigma),
                                                             math.log(c.max_sigma))
        return torch.log_softmax(o[..., 0], 1), o[..., 1:5] * c.mean_scale, log_sigma

    def nll(self, feats: Tensor, residual: Tensor) -> Tensor:
        """Per-sample negative log-likelihood ``[B]`` of residuals ``[B, 4]``."""
        log_w, mu, log_sigma = self(feats)
        z = (residual[:, None] - mu) / log_sigma.exp()
        lp = (-0.5 * z ** 2 - log_sigma - 0.5 * math.log(2 * math.pi)).sum(-1)
        return -torch.logsumexp(log_w + lp, 1)

    @torch.no_grad()
    def sample(self, feats: Tensor, generator: torch.Generator) -> Tensor:
        """One residual ``[B, 4]`` per row: a component by its weight, then its Gaussian."""
        log_w, mu, log_sigma = self(feats)
        k = torch.multinomial(log_w.exp(), 1, generator=generator)[:, 0]
        rows = torch.arange(len(k))
        eps = torch.randn(mu.shape[0], 4, generator=generator)
        return mu[rows, k] + eps * log_sigma[rows, k].exp()


def apply_residual(s: Tensor, t: Tensor, residual: Tensor) -> tuple[Tensor, Tensor]:
    """``(s, t)`` moved by a residual ``(log s, t)``; t stays inside the shape box."""
    return s * residual[:, 0].exp(), (t + residual[:, 1:]).clamp(-0.5, 0.5)
