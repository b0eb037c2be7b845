"""The one implementation of part <-> shape placement (see docs/CONVENTIONS.md).

Placement of a part: ``x_shape = s * q_part + t`` with a uniform scale ``s`` in (0, 1] and a
translation ``t`` (bounding-box centre, shape-frame units). Both frames span [-0.5, 0.5]^3 and
their grids are cell-centred, which is exactly ``grid_sample(align_corners=False)``'s convention,
so identity placement (s=1, t=0) at equal resolution is exact identity resampling.

Volumes are tensors ``(N, C, X, Y, Z)``; grid_sample coordinates are ordered ``(z, y, x)`` and a
frame point ``p`` has grid coordinate ``2 p``.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

Tensor = torch.Tensor


def placement_theta(s: Tensor, t: Tensor) -> Tensor:
    """Affine ``theta [B, 3, 4]`` for ``affine_grid`` that resamples a part grid into the shape grid.

    For an output (shape-grid) coordinate ``g = 2 x`` the input (part-grid) coordinate is
    ``2 q = 2 (x - t) / s = g / s - 2 t / s``. Rows follow grid_sample's (z, y, x) order, hence
    the reversed translation components.
    """
    s = s.reshape(-1)
    t = t.reshape(-1, 3)
    inv = 1.0 / s
    theta = torch.zeros(s.shape[0], 3, 4, dtype=s.dtype, device=s.device)
    theta[:, 0, 0] = inv
    theta[:, 1, 1] = inv
    theta[:, 2, 2] = inv
    theta[:, 0, 3] = -2.0 * t[:, 2] * inv
    theta[:, 1, 3] = -2.0 * t[:, 1] * inv
    theta[:, 2, 3] = -2.0 * t[:, 0] * inv
    return theta


def place_volume(part_vol: Tensor, s: Tensor, t: Tensor, out_res: int | None = None,
                 mode: str = "bilinear") -> Tensor:
    """Resample part-frame volumes ``[B, C, R, R, R]`` into shape-frame volumes ``[B, C, o, o, o]``.

    Differentiable in the volume and in ``s [B]``, ``t [B, 3]`` (trilinear resampling; outside the
    part box the volume is zero).
    """
    res = out_res if out_res is not None else part_vol.shape[-1]
    theta = placement_theta(s.to(part_vol.dtype), t.to(part_vol.dtype))
    grid = placement_grid(theta, res)
    return F.grid_sample(part_vol, grid, mode=mode, padding_mode="zeros", align_corners=False)


def placement_grid(theta: Tensor, res: int) -> Tensor:
    """``F.affine_grid(theta, [B, C, res, res, res], align_corners=False)``, bit for bit, for
    the diagonal ``theta`` of ``placement_theta``: each output axis depends on one input axis,
    so the product runs on ``res`` rows per axis and is broadcast, instead of on res^3 rows
    (affine_grid took half of a synthesis round's time at 64^3)."""
    axes = placement_axes(theta, res)
    return _axes_grid(axes[..., 0], axes[..., 1], axes[..., 2])


def _axes_grid(gz: Tensor, gy: Tensor, gx: Tensor) -> Tensor:
    """grid_sample's grid ``[B, X, Y, Z, 3]`` from per-axis coordinates ``[B, Z]``, ``[B, Y]``,
    ``[B, X]`` (the volume is (X, Y, Z); grid_sample's last grid axis indexes Z)."""
    shape = (gz.shape[0], gx.shape[1], gy.shape[1], gz.shape[1])
    return torch.stack([gz[:, None, None, :].expand(shape), gy[:, None, :, None].expand(shape),
                        gx[:, :, None, None].expand(shape)], dim=-1)


def placement_axes(theta: Tensor, res: int) -> Tensor:
    """``[B, res, 3]``: column c holds the input coordinate that output index i along grid
    axis c (grid_sample's order: z, y, x) samples, for the diagonal ``theta``."""
    b = theta.shape[0]
    lin = torch.linspace(-1, 1, res, dtype=theta.dtype, device=theta.device) * (res - 1) / res
    base = torch.ones(b, res, 4, dtype=theta.dtype, device=theta.device)
    base[..., :3] = lin[None, :, None]
    return base.bmm(theta.transpose(1, 2))


@torch.no_grad()
def place_volume_boxed(part_vol: Tensor, s: Tensor, t: Tensor, out_res: int) -> Tensor:
    """``place_volume`` (trilinear) bit for bit, for inference: each part is resampled only
    inside its placed box, one voxel wider, and the rest is left zero, which is what the zero
    padding gives there. A tail or an engine fills a few percent of the 64^3 shape grid, and
    resampling all of it for every candidate was a fifth of a synthesis round."""
    b, c, r = part_vol.shape[0], part_vol.shape[1], part_vol.shape[-1]
    theta = placement_theta(s.to(part_vol.dtype), t.to(part_vol.dtype))
    axes = placement_axes(theta, out_res)
    # Output samples at |coordinate| >= 1 + 1/r weigh only padding voxels; two voxels of
    # margin keep float rounding near that edge on the computed side.
    inside = axes.abs() < 1.0 + 2.0 / r
    out = part_vol.new_zeros(b, c, out_res, out_res, out_res)
    for i in range(b):
        span = []
        for k in range(3):
            idx = torch.nonzero(inside[i, :, k])[:, 0]
            if len(idx) == 0:
                break
            span.append((int(idx[0]), int(idx[-1]) + 1))
        else:
            (z0, z1), (y0, y1), (x0, x1) = span
            a = axes[i:i + 1]
            g = _axes_grid(a[:, z0:z1, 0], a[:, y0:y1, 1], a[:, x0:x1, 2])
            out[i:i + 1, :, x0:x1, y0:y1, z0:z1] = F.grid_sample(
                part_vol[i:i + 1], g, mode="bilinear", padding_mode="zeros",
                align_corners=False)
    return out


def sample_volume(vol: Tensor, points: Tensor) -> Tensor:
    """Trilinear values of ``vol [B, 1, X, Y, Z]`` (grid over [-0.5, 0.5]^3) at part-frame
    ``points [B, M, 3]`` (x, y, z) -> ``[B, M]``; clamped to the border outside the box."""
    b, m = points.shape[:2]
    g = (2.0 * points[..., [2, 1, 0]]).reshape(b, 1, 1, m, 3).to(vol.dtype)
    out = F.grid_sample(vol, g, mode="bilinear", padding_mode="border", align_corners=False)
    return out.reshape(b, m)


def place_points(q: Tensor, s: Tensor, t: Tensor) -> Tensor:
    """Part-frame points ``q [B, M, 3]`` (x, y, z) -> shape frame: ``s q + t``."""
    return q * s.reshape(-1, 1, 1) + t.reshape(-1, 1, 3)


def unplace_points(x: Tensor, s: Tensor, t: Tensor) -> Tensor:
    """Shape-frame points ``x [B, M, 3]`` -> part frame: ``(x - t) / s``."""
    return (x - t.reshape(-1, 1, 3)) / s.reshape(-1, 1, 1)


def grid_centres(res: int, dtype: torch.dtype = torch.float32, device: str | torch.device = "cpu"
                 ) -> Tensor:
    """Voxel centres ``[res^3, 3]`` (x, y, z) of a grid over [-0.5, 0.5]^3, in ``grid[x, y, z]``
    flattening order (C order), so ``occ.reshape(-1)`` lines up with them."""
    c = (torch.arange(res, dtype=dtype, device=device) + 0.5) / res - 0.5
    gx, gy, gz = torch.meshgrid(c, c, c, indexing="ij")
    return torch.stack([gx, gy, gz], dim=-1).reshape(-1, 3)
