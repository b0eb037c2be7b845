"""Conditional GAN PSN: G([y, noise]) -> z, D([y, z]) -> logit, non-saturating loss.

Plus a pix2pix-style L1 term ``l1_weight * |G(y, noise) - z|``: with the adversarial loss alone
our first CPU-trained generators left the latent manifold (every candidate decoded empty). The L1
term keeps samples on it; like the paper's cGAN it still collapses in diversity (the noise is
largely ignored), which is the behaviour this baseline of the study is meant to show.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from .psn import PSNBase, PSNConfig, mlp


@dataclass
class CGANConfig(PSNConfig):
    hidden: int = 512
    noise_dim: int = 32
    lr: float = 1e-4       # paper 1e-5 for 2000 epochs; we train fewer epochs
    lr_d: float = 1e-4
    epochs: int = 200
    betas: tuple[float, float] = (0.5, 0.999)  # usual GAN Adam momentum
    l1_weight: float = 10.0


class CGAN(PSNBase):
    kind = "cgan"
    # sampling needs the generator only; fine-tuning a shipped cGAN starts a new discriminator
    training_only = ("discriminator.",)

    def __init__(self, config: CGANConfig):
        super().__init__(config)
        c = config
        # 3 FC layers each (paper); G ends in a sigmoid because latents are sigmoid outputs
        self.generator = mlp([c.cond_dim + c.noise_dim, c.hidden, c.hidden, c.latent_dim], final_act=nn.Sigmoid())
        self.discriminator = mlp([c.cond_dim + c.latent_dim, c.hidden, c.hidden, 1])

    def generate(self, yn: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        return self.generator(torch.cat([yn, noise], -1))

    def critic(self, yn: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return self.discriminator(torch.cat([yn, z], -1)).squeeze(-1)

    def loss(self, y: torch.Tensor, z: torch.Tensor, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        yn = self.norm_y(y)
        noise = torch.randn(y.shape[0], self.config.noise_dim, generator=generator, device=y.device)
        fake = self.generate(yn, noise)
        # discriminator sees a detached fake; generator loss is the non-saturating -log D(G)
        d_loss = F.softplus(-self.critic(yn, z)).mean() + F.softplus(self.critic(yn, fake.detach())).mean()
        g_loss = self._g_loss(yn, fake, z)
        return {"loss": g_loss + d_loss, "g_loss": g_loss, "d_loss": d_loss}

    def _g_loss(self, yn: torch.Tensor, fake: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        adv = F.softplus(-self.critic(yn, fake)).mean()
        return adv + self.config.l1_weight * (fake - z).abs().mean()

    def make_optimizers(self) -> tuple[torch.optim.Optimizer, torch.optim.Optimizer]:
        c = self.config
        opt_g = torch.optim.Adam(self.generator.parameters(), lr=c.lr, betas=c.betas)
        opt_d = torch.optim.Adam(self.discriminator.parameters(), lr=c.lr_d, betas=c.betas)
        return opt_g, opt_d

    def train_step(self, y: torch.Tensor, z: torch.Tensor, opt_g: torch.optim.Optimizer,
                   opt_d: torch.optim.Optimizer) -> dict[str, float]:
        """One discriminator then one generator update (each optimiser owns only its net)."""
        yn = self.norm_y(y)
        noise = torch.randn(y.shape[0], self.config.noise_dim, device=y.device)
        fake = self.generate(yn, noise)
        d_loss = F.softplus(-self.critic(yn, z)).mean() + F.softplus(self.critic(yn, fake.detach())).mean()
        opt_d.zero_grad(set_to_none=True)
        d_loss.backward()
        opt_d.step()
        g_loss = self._g_loss(yn, fake, z)
        opt_g.zero_grad(set_to_none=True)
        g_loss.backward()  # also fills D grads; zeroed at D's next step, never applied
        opt_g.step()
        g, d = float(g_loss.detach()), float(d_loss.detach())
        return {"loss": g + d, "g_loss": g, "d_loss": d}

    @torch.no_grad()
    def sample(self, y: torch.Tensor, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        b = y.shape[0]
        yn = self.norm_y(y)
        noise = torch.randn(b, n, self.config.noise_dim, generator=generator, device=y.device)
        return self.generate(yn[:, None, :].expand(b, n, -1), noise)
