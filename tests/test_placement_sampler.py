"""The placement sampler learns a residual that the features leave open as two modes, and a
fixed one as narrow; sampling is deterministic for a seed."""
import numpy as np
import torch

from diverse_parts.engine.models.placement_sampler import (PlacementSampler,
                                                           PlacementSamplerConfig, apply_residual)


def _toy(n: int, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    # feature 0 says whether the height is open (a wing with nothing under it): then the true
    # height is 0.03 above or below the head's, else it is the head's, both give or take 0.001
    x = torch.randn(n, 8, generator=g)
    open_ = x[:, 0] > 0
    sign = torch.where(torch.rand(n, generator=g) < 0.5, -1.0, 1.0)
    r = 0.001 * torch.randn(n, 4, generator=g)
    r[:, 3] += torch.where(open_, 0.03 * sign, torch.zeros(n))
    return x, r


def test_sampler_learns_two_modes_where_the_features_leave_the_placement_open():
    g = torch.Generator().manual_seed(0)
    x, r = _toy(2000, g)
    torch.manual_seed(0)
    model = PlacementSampler(PlacementSamplerConfig(in_dim=8, hidden=32))
    model.set_normalisation(x)
    opt = torch.optim.Adam(model.parameters(), 3e-3)
    first = float(model.nll(x, r).mean().detach())
    for _ in range(150):
        for a in range(0, len(x), 250):
            loss = model.nll(x[a:a + 250], r[a:a + 250]).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
    assert float(model.nll(x, r).mean().detach()) < first - 3.0
    model.eval()
    xo = torch.zeros(400, 8)
    xo[:, 0] = 1.5           # open
    xf = torch.zeros(400, 8)
    xf[:, 0] = -1.5          # fixed
    zo = model.sample(xo, torch.Generator().manual_seed(1))[:, 3].numpy()
    zf = model.sample(xf, torch.Generator().manual_seed(1))[:, 3].numpy()
    # open: both modes drawn, few in between; fixed: near the head's placement
    assert (zo > 0.02).mean() > 0.3 and (zo < -0.02).mean() > 0.3
    assert (np.abs(zo) < 0.01).mean() < 0.1
    assert np.abs(zf).max() < 0.01
    # deterministic for a seed
    again = model.sample(xo, torch.Generator().manual_seed(1))[:, 3].numpy()
    assert np.array_equal(zo, again)


def test_apply_residual_scales_and_keeps_t_in_the_box():
    s, t = torch.tensor([0.5, 0.5]), torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 0.49]])
    r = torch.tensor([[float(np.log(2.0)), 0.1, 0.0, 0.0], [0.0, 0.0, 0.0, 0.1]])
    s1, t1 = apply_residual(s, t, r)
    assert torch.allclose(s1, torch.tensor([1.0, 0.5]))
    assert torch.allclose(t1, torch.tensor([[0.1, 0.0, 0.0], [0.0, 0.0, 0.5]]))
