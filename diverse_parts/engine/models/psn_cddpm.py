"""Conditional DDPM PSN: a small time-conditioned residual-MLP denoiser over the part latent.

- Data space: latents are sigmoid outputs in (0, 1); diffusion runs on x = 2 z - 1 in [-1, 1]
  (the range the cosine schedule assumes) and samples map back with z = (x + 1) / 2, clipped.
- Training: cosine schedule with T = 1000 steps, v-objective (stable at both ends of the
  schedule), the condition standardised by the buffers of PSNBase (identical at sampling).
- An EMA copy of the denoiser is kept as a submodule, so it is saved with the weights, and it
  is what ``sample`` uses.
- Sampling: DDIM over ``sample_steps`` evenly spaced steps, batched over all B * n suggestions;
  deterministic by default (eta = 0: the only randomness is the initial noise, drawn from
  ``generator``); ``eta`` > 0 adds fresh noise at each step, from the same generator.
- Classifier-free guidance, optional: trained with ``cond_dropout`` > 0, the denoiser also learns
  the part distribution without its assembly (a learned null condition), and sampling blends the
  two predictions by ``guidance``: 1 is the plain conditional model, below 1 widens suggestions
  towards the unconditioned spread, above 1 narrows them onto the condition.
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import torch
from torch import nn

from .psn import PSNBase, PSNConfig


@dataclass
class CDDPMConfig(PSNConfig):
    hidden: int = 256      # ~1 M parameters: CPU budget (the paper's U-Net had ~15 M)
    blocks: int = 3
    emb_dim: int = 256     # width of the time + condition embedding feeding FiLM
    time_dim: int = 128
    timesteps: int = 1000
    sample_steps: int = 40
    ema_decay: float = 0.999
    cond_dropout: float = 0.0  # > 0: also learn the unconditioned model (classifier-free guidance)
    guidance: float = 1.0      # sampling weight w: v_null + w (v_cond - v_null); needs cond_dropout
    # scale of the initial noise: DDIM at eta 0 maps it to a code deterministically, so > 1
    # draws from wider in the learned distribution, < 1 nearer its modes (1: as trained)
    temperature: float = 1.0
    # DDIM's stochasticity: 0 is deterministic (the initial noise decides the code), 1 adds
    # the ancestral sampler's fresh noise at every step, so a step's error need not carry to
    # the end (the chair's deterministic draws hedge: 41 % of entries mid-way, 39 % at 1)
    eta: float = 0.0
    lr: float = 5e-4
    epochs: int = 600
    batch_size: int = 256

    def __post_init__(self) -> None:
        super().__post_init__()
        # refused here, before any training, rather than when the first suggestion is drawn
        if self.guidance != 1.0 and self.cond_dropout <= 0:
            raise ValueError("cDDPM guidance other than 1 needs cond_dropout > 0 in training")
        if not self.temperature > 0:
            raise ValueError(f"cDDPM temperature must be > 0, not {self.temperature!r}")
        if not 0 <= self.eta <= 1:
            raise ValueError(f"cDDPM eta must be in [0, 1], not {self.eta!r}")


def cosine_alpha_bar(timesteps: int, s: float = 0.008) -> torch.Tensor:
    """alpha_bar(t) for t = 0..T (Nichol & Dhariwal), index t = step t; clipped away from 0."""
    t = torch.arange(timesteps + 1, dtype=torch.float64) / timesteps
    f = torch.cos((t + s) / (1 + s) * math.pi / 2) ** 2
    ab = f / f[0]
    # clip the per-step beta at 0.999 as in the reference schedule
    betas = (1 - ab[1:] / ab[:-1]).clamp(max=0.999)
    ab = torch.cat([torch.ones(1, dtype=torch.float64), torch.cumprod(1 - betas, 0)])
    return ab.float()


def timestep_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal embedding of (continuous) step indices t [B] -> [B, dim]."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    a = t.float()[:, None] * freqs[None]
    return torch.cat([a.sin(), a.cos()], -1)


class ResBlock(nn.Module):
    def __init__(self, width: int, emb: int):
        super().__init__()
        self.norm = nn.LayerNorm(width)
        self.fc1 = nn.Linear(width, width)
        self.film = nn.Linear(emb, 2 * width)  # scale/shift from time + condition
        self.fc2 = nn.Linear(width, width)
        self.act = nn.SiLU()

    def forward(self, h: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
        scale, shift = self.film(e).chunk(2, -1)
        x = self.act(self.fc1(self.norm(h)))
        x = x * (1 + scale) + shift
        return h + self.fc2(self.act(x))


class Denoiser(nn.Module):
    """v-prediction from (x_t, t, y_normalised)."""

    def __init__(self, c: CDDPMConfig):
        super().__init__()
        self.time_dim = c.time_dim
        emb = c.emb_dim
        self.t_mlp = nn.Sequential(nn.Linear(c.time_dim, emb), nn.SiLU(), nn.Linear(emb, emb))
        self.y_mlp = nn.Sequential(nn.Linear(c.cond_dim, emb), nn.SiLU(), nn.Linear(emb, emb))
        self.inp = nn.Linear(c.latent_dim + c.cond_dim, c.hidden)  # y concatenated to x_t too
        self.blocks = nn.ModuleList([ResBlock(c.hidden, emb) for _ in range(c.blocks)])
        self.out = nn.Sequential(nn.LayerNorm(c.hidden), nn.SiLU(), nn.Linear(c.hidden, c.latent_dim))
        nn.init.zeros_(self.out[-1].weight)
        nn.init.zeros_(self.out[-1].bias)

    def forward(self, x: torch.Tensor, t: torch.Tensor, yn: torch.Tensor) -> torch.Tensor:
        e = nn.functional.silu(self.t_mlp(timestep_embedding(t, self.time_dim)) + self.y_mlp(yn))
        h = self.inp(torch.cat([x, yn], -1))
        for blk in self.blocks:
            h = blk(h, e)
        return self.out(h)


class CDDPM(PSNBase):
    kind = "cddpm"
    # sampling reads the EMA; the online denoiser only trains (a shipped cDDPM goes on from
    # its EMA, see restore_training_only)
    training_only = ("denoiser.",)

    def __init__(self, config: CDDPMConfig):
        super().__init__(config)
        self.denoiser = Denoiser(config)
        self.ema = copy.deepcopy(self.denoiser)
        for p in self.ema.parameters():
            p.requires_grad_(False)
        # recomputed, not saved: weights are stored as fp16, which would round alpha_bar near 0/1
        self.register_buffer("alpha_bar", cosine_alpha_bar(config.timesteps), persistent=False)
        self.register_buffer("ema_steps", torch.zeros((), dtype=torch.long))
        # a learned "no assembly" condition: zero is the mean assembly, not an absent one;
        # only models trained with dropout have it, so older weights load unchanged
        if config.cond_dropout > 0:
            self.null_y = nn.Parameter(torch.zeros(config.cond_dim))

    def trainable_parameters(self):
        extra = [self.null_y] if hasattr(self, "null_y") else []
        return [*self.denoiser.parameters(), *extra]

    @torch.no_grad()
    def restore_training_only(self) -> None:
        self.denoiser.load_state_dict(self.ema.state_dict())

    @torch.no_grad()
    def update_ema(self) -> None:
        # warm-up: early on the EMA follows the weights closely, later it averages ~1/(1-decay)
        n = int(self.ema_steps) + 1
        d = min(self.config.ema_decay, (1 + n) / (10 + n))
        for pe, p in zip(self.ema.parameters(), self.denoiser.parameters()):
            pe.lerp_(p, 1 - d)
        self.ema_steps += 1

    def loss(self, y: torch.Tensor, z: torch.Tensor, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        c = self.config
        b = y.shape[0]
        x0 = 2 * z - 1
        t = torch.randint(1, c.timesteps + 1, (b,), generator=generator, device=y.device)
        eps = torch.randn(x0.shape, generator=generator, device=y.device)
        ab = self.alpha_bar[t][:, None]
        a, s = ab.sqrt(), (1 - ab).sqrt()
        xt = a * x0 + s * eps
        v = a * eps - s * x0
        yn = self.norm_y(y)
        if c.cond_dropout > 0 and self.training:
            keep = torch.rand(b, 1, generator=generator, device=y.device) >= c.cond_dropout
            yn = torch.where(keep, yn, self.null_y.expand_as(yn))
        mse = ((self.denoiser(xt, t, yn) - v) ** 2).mean()
        return {"loss": mse}

    @torch.no_grad()
    def sample(self, y: torch.Tensor, n: int, generator: torch.Generator | None = None,
               steps: int | None = None, use_ema: bool = True,
               guidance: float | None = None) -> torch.Tensor:
        c = self.config
        net = self.ema if use_ema else self.denoiser
        b = y.shape[0]
        yn = self.norm_y(y).repeat_interleave(n, 0)  # all B * n suggestions in one batch
        w = c.guidance if guidance is None else guidance
        if w != 1.0 and not hasattr(self, "null_y"):
            raise ValueError("guidance needs a cDDPM trained with cond_dropout > 0")
        guided = w != 1.0

        def predict(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            if not guided:
                return net(x, t, yn)
            # conditioned and null predictions in one batch
            both = net(torch.cat([x, x]), torch.cat([t, t]),
                       torch.cat([yn, self.null_y.expand_as(yn)]))
            v_c, v_u = both.chunk(2)
            return v_u + w * (v_c - v_u)

        # times 1.0 is exact, so at the default the draws are bit for bit those from before it
        x = torch.randn(b * n, c.latent_dim, generator=generator, device=y.device) * c.temperature
        steps = steps or c.sample_steps
        ts = torch.linspace(c.timesteps, 0, steps + 1, device=y.device).round().long()
        for i in range(steps):
            t, t_next = ts[i], ts[i + 1]
            ab, ab_next = self.alpha_bar[t], self.alpha_bar[t_next]
            v = predict(x, t.expand(b * n))
            x0 = (ab.sqrt() * x - (1 - ab).sqrt() * v).clamp(-1, 1)
            eps = ((1 - ab).sqrt() * x + ab.sqrt() * v)
            if t_next == 0:
                x = x0
            else:
                # re-derive eps from the clipped x0 so the trajectory stays consistent
                eps = (x - ab.sqrt() * x0) / (1 - ab).sqrt().clamp_min(1e-8)
                # DDIM's sigma (Song et al. eq. 16): 0 at eta 0, the ancestral step's at eta 1
                sigma = c.eta * ((1 - ab_next) / (1 - ab) * (1 - ab / ab_next)).clamp_min(0).sqrt()
                x = ab_next.sqrt() * x0 + (1 - ab_next - sigma ** 2).clamp_min(0).sqrt() * eps
                if c.eta > 0:  # only then is fresh noise drawn: eta 0 samples as before
                    x = x + sigma * torch.randn(x.shape, generator=generator, device=x.device)
        return ((x + 1) / 2).clamp(0, 1).view(b, n, c.latent_dim)
