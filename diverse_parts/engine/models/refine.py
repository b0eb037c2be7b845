"""Placement refiner: a second look at where a part was placed, from how it meets the assembly.

The localisers regress (s, t) from pooled features of the part and of the assembly, seen apart,
at 32^3 of the whole shape: about a 64^3 voxel off on average, which costs thin parts (legs,
spindles, struts) most of their placed IoU. The refiner instead sees both *together*, in a
window around the placed part (its own frame widened a little), so a gap or an overlap at the
joint shows up as local evidence; it predicts a small correction, applied ``steps`` times.

Channels of the window volume: the part's voxel reconstruction, the assembly (resampled from
the 64^3 shape grid) and the shape box (1 inside [-0.5, 0.5]^3), all at the same points.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import RefinerConfig
from .pcn import _conv_stack, zero_start_mlp

Tensor = torch.Tensor


def window_points(s: Tensor, t: Tensor, res: int, window: float) -> Tensor:
    """Shape-frame coordinates ``[B, res, res, res, 3]`` (x, y, z) of the window's cell centres:
    part-frame points ``p`` in [-window/2, window/2]^3 placed as ``s p + t``."""
    c = ((torch.arange(res, dtype=s.dtype, device=s.device) + 0.5) / res - 0.5) * window
    gx, gy, gz = torch.meshgrid(c, c, c, indexing="ij")
    p = torch.stack([gx, gy, gz], dim=-1)
    return p[None] * s.reshape(-1, 1, 1, 1, 1) + t.reshape(-1, 1, 1, 1, 3)


def _sample(vol: Tensor, xyz: Tensor) -> Tensor:
    """``vol [B or 1, C, X, Y, Z]`` over [-0.5, 0.5]^3 at frame points ``xyz [B, r, r, r, 3]``,
    zero outside: ``[B, C, r, r, r]`` (grid_sample wants (z, y, x) and coordinate 2p)."""
    if vol.shape[0] == 1 and xyz.shape[0] > 1:
        vol = vol.expand(xyz.shape[0], -1, -1, -1, -1)
    g = 2.0 * xyz[..., [2, 1, 0]].to(vol.dtype)
    return F.grid_sample(vol, g, mode="bilinear", padding_mode="zeros", align_corners=False)


def window_volume(part_vol: Tensor, assembly: Tensor, s: Tensor, t: Tensor, res: int,
                  window: float) -> Tensor:
    """The refiner's input ``[B, 3, res, res, res]`` for parts ``part_vol [B,1,R,R,R]`` (part
    frame) placed at (s, t) against ``assembly [B or 1, 1, A, A, A]`` (shape frame)."""
    xyz = window_points(s, t, res, window)
    own = window_points(torch.ones_like(s), torch.zeros_like(t), res, window)  # part frame
    part = _sample(part_vol, own)
    asm = _sample(assembly, xyz)
    box = (xyz.abs() <= 0.5).all(-1, keepdim=True).movedim(-1, 1).to(part.dtype)
    return torch.cat([part, asm, box], dim=1)


class PlacementRefiner(nn.Module):
    """``forward(window [B,3,r,r,r]) -> (dlog_s [B], dt [B,3])``, dt in part-frame units."""

    def __init__(self, cfg: RefinerConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or RefinerConfig()
        n = len(cfg.channels)
        bottom = cfg.res >> n
        if bottom < 1 or (bottom << n) != cfg.res:
            raise ValueError("res must be divisible by 2**len(channels)")
        self.convs = _conv_stack(cfg.channels, cfg.leaky, cin=3)
        # An untrained refiner leaves placements as they are.
        self.fc = zero_start_mlp([cfg.channels[-1] * bottom ** 3, *cfg.hidden], 4, cfg.leaky)

    def forward(self, window: Tensor) -> tuple[Tensor, Tensor]:
        out = self.cfg.max_step * torch.tanh(self.fc(self.convs(window).flatten(1)))
        return out[:, 0], out[:, 1:]

    def step(self, part_vol: Tensor, assembly: Tensor, s: Tensor, t: Tensor
             ) -> tuple[Tensor, Tensor]:
        """One correction: the new (s, t)."""
        w = window_volume(part_vol, assembly, s, t, self.cfg.res, self.cfg.window)
        dlog_s, dt = self(w)
        return s * torch.exp(dlog_s), t + dt * s[:, None]

    def refine(self, part_vol: Tensor, assembly: Tensor, s: Tensor, t: Tensor,
               steps: int | None = None) -> tuple[Tensor, Tensor]:
        """``steps`` corrections (the config's by default); t stays inside the shape box."""
        for _ in range(self.cfg.steps if steps is None else steps):
            s, t = self.step(part_vol, assembly, s, t)
            t = t.clamp(-0.5, 0.5)
        return s, t
