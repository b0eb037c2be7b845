"""Mixture density network PSN: y -> a mixture of h diagonal Gaussians over the part latent.

Done right (the published code built the mixture over the latent axis, so its components never
mixed): one logit per component, a mean and log-std per component and latent dimension, and the
likelihood is a logsumexp over the components of (log weight + component log density).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from .psn import PSNBase, PSNConfig, mlp


@dataclass
class MDNConfig(PSNConfig):
    hidden: int = 512
    components: int = 4        # h in the paper
    min_log_std: float = -7.0  # floor: some latent dims are near-constant (saturated sigmoid)
    max_log_std: float = 1.0
    lr: float = 3e-4
    epochs: int = 150


class MDN(PSNBase):
    kind = "mdn"

    def __init__(self, config: MDNConfig):
        super().__init__(config)
        h, d = config.components, config.latent_dim
        # 3 FC layers (paper); the last one emits h logits + h*D means + h*D log-stds.
        self.net = mlp([config.cond_dim, config.hidden, config.hidden, h * (1 + 2 * d)])

    def mixture(self, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """log weights [B, h], means [B, h, D], log-stds [B, h, D]."""
        c = self.config
        h, d = c.components, c.latent_dim
        out = self.net(self.norm_y(y))
        logits = out[:, :h]
        mu = out[:, h:h + h * d].view(-1, h, d)
        # soft clamp of the log-std keeps gradients alive at the bounds' vicinity
        raw = out[:, h + h * d:].view(-1, h, d)
        lo, hi = c.min_log_std, c.max_log_std
        log_std = lo + (hi - lo) * torch.sigmoid(raw)
        return torch.log_softmax(logits, dim=-1), mu, log_std

    def log_prob(self, y: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """log p(z | y) per sample [B]."""
        log_w, mu, log_std = self.mixture(y)
        zz = z[:, None, :]
        comp = -0.5 * ((zz - mu) / log_std.exp()) ** 2 - log_std - 0.5 * math.log(2 * math.pi)
        return torch.logsumexp(log_w + comp.sum(-1), dim=-1)

    def loss(self, y: torch.Tensor, z: torch.Tensor) -> dict[str, torch.Tensor]:
        nll = -self.log_prob(y, z)
        # optimise the per-dimension NLL so the learning rate does not depend on D
        return {"loss": nll.mean() / self.config.latent_dim, "nll": nll.mean().detach()}

    @torch.no_grad()
    def sample(self, y: torch.Tensor, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        log_w, mu, log_std = self.mixture(y)
        b, _, d = mu.shape
        comp = torch.multinomial(log_w.exp(), n, replacement=True, generator=generator)  # [B, n]
        idx = comp[..., None].expand(b, n, d)
        m = mu.gather(1, idx)
        s = log_std.exp().gather(1, idx)
        eps = torch.randn(b, n, d, generator=generator, device=y.device, dtype=mu.dtype)
        return (m + s * eps).clamp(0.0, 1.0)  # latents are sigmoid outputs
