"""Placement refiner: its window input, its neutral start, and that it learns a correction."""
import numpy as np
import pytest
import torch

from diverse_parts.engine import frames
from diverse_parts.engine.models.config import RefinerConfig
from diverse_parts.engine.models.refine import PlacementRefiner, window_points, window_volume
from weights_tools.train_refiner import refiner_loss


def _blob(res=32, centre=(0.1, -0.05, 0.2), width=0.02):
    c = frames.grid_centres(res).reshape(res, res, res, 3)
    d2 = ((c - torch.tensor(centre)) ** 2).sum(-1)
    return torch.exp(-d2 / width)[None, None]


def test_window_points_span_the_widened_part_box():
    s, t = torch.tensor([0.5]), torch.tensor([[0.1, -0.2, 0.0]])
    p = window_points(s, t, 8, 1.25)
    lo, hi = p.reshape(-1, 3).min(0).values, p.reshape(-1, 3).max(0).values
    half = 0.5 * 1.25 * (7 / 8) * 0.5  # outermost cell centres, scaled by s
    assert torch.allclose(lo, t[0] - half, atol=1e-6)
    assert torch.allclose(hi, t[0] + half, atol=1e-6)


def test_window_sees_the_assembly_where_the_part_is():
    """The assembly channel, sampled at the true placement, lines up with the part channel;
    half a 64^3 voxel off, it does not; the box channel marks [-0.5, 0.5]^3."""
    vol = _blob().repeat(2, 1, 1, 1, 1)
    s, t = torch.tensor([0.5, 0.8]), torch.tensor([[0.1, -0.2, 0.05], [0.0, 0.0, 0.0]])
    asm = frames.place_volume(vol, s, t, 64)
    w = window_volume(vol, asm, s, t, 32, 1.0)
    assert torch.equal(w[:, 0:1], vol)  # window 1: the part channel is the part itself
    aligned = (w[:, 1:2] - w[:, 0:1]).abs().mean()
    off = t.clone()
    off[:, 2] += 0.5 / 64
    shifted = (window_volume(vol, asm, s, off, 32, 1.0)[:, 1:2] - vol).abs().mean()
    assert aligned < 0.5 * shifted
    assert torch.all(w[:, 2] == 1)  # both windows lie inside the shape box
    wide = window_volume(vol, asm, torch.tensor([1.0, 1.0]), t, 32, 1.5)
    assert 0 < float(wide[0, 2].mean()) < 1


def test_untrained_refiner_keeps_the_placement():
    r = PlacementRefiner(RefinerConfig(res=16, channels=(4, 8, 8, 8), hidden=(16,))).eval()
    vol = _blob().repeat(3, 1, 1, 1, 1)
    s, t = torch.tensor([0.4, 0.6, 0.9]), torch.tensor([[0.1, 0.0, -0.1]] * 3)
    s2, t2 = r.refine(vol, frames.place_volume(vol, s, t, 64), s, t)
    assert torch.equal(s2, s) and torch.equal(t2, t)


def test_refiner_learns_to_undo_a_shift():
    """Toy task: the assembly is the part itself at its true placement; from a placement off by
    up to ~2 voxels, a few dozen steps teach the refiner to move most of the way back."""
    torch.manual_seed(0)
    cfg = RefinerConfig(res=16, channels=(8, 16, 16, 16), hidden=(32,), steps=1)
    r = PlacementRefiner(cfg)
    opt = torch.optim.Adam(r.parameters(), 3e-3)
    g = torch.Generator().manual_seed(0)
    c = frames.grid_centres(32).reshape(32, 32, 32, 3)
    part = (c.abs() <= torch.tensor([0.45, 0.2, 0.3])).all(-1).float()[None, None]

    def batch(n=16):
        s = 0.4 + 0.3 * torch.rand(n, generator=g)
        t = 0.1 * (torch.rand(n, 3, generator=g) - 0.5)
        vol = part.repeat(n, 1, 1, 1, 1)
        asm = frames.place_volume(vol, s, t, 64)
        t_in = t + 0.03 * torch.randn(n, 3, generator=g)
        return vol, asm, s, t, t_in

    def loss_of(vol, asm, s, t, t_in):
        s_new, t_new = r.step(vol, asm, s, t_in)
        return refiner_loss(s_new, t_new, s, s, t, 64, 0.5).mean()

    held = batch(32)
    with torch.no_grad():
        before = float(loss_of(*held))
    for _ in range(60):
        loss = loss_of(*batch())
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        after = float(loss_of(*held))
    assert after < 0.5 * before, (before, after)


def test_refiner_loss_is_in_voxels():
    s = torch.tensor([0.5])
    t = torch.zeros(1, 3)
    one_voxel = torch.tensor([[1 / 64, 0.0, 0.0]])
    # 1 voxel off in x, beta 0.5: smooth-L1 = 1 - 0.25
    assert float(refiner_loss(s, one_voxel, s, s, t, 64, 0.5)) == pytest.approx(0.75)
    # a scale 2 % too large moves the part's face (half width 0.25) by 0.005 = 0.32 voxel
    ds = float(refiner_loss(s * 1.02, t, s, s, t, 64, 0.5))
    e = np.log(1.02) * 0.25 * 64
    assert ds == pytest.approx(0.5 * e * e / 0.5, rel=1e-4)
