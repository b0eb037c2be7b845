"""PCN, frames and implicit decoder on toy data (tiny models, a few seconds each)."""
import numpy as np
import torch

from diverse_parts.engine import frames
from diverse_parts.engine.models.config import (AutoencoderConfig, ImplicitConfig,
                                                LocalizerConfig)
from diverse_parts.engine.models.implicit import ImplicitDecoder
from diverse_parts.engine.models.pcn import (Localizer, PartAutoencoder, iou, pcn_losses,
                                             prepare_volume)

torch.set_num_threads(2)


def _box_grid(res, lo, hi):
    c = (np.arange(res) + 0.5) / res - 0.5
    gx, gy, gz = np.meshgrid(c, c, c, indexing="ij")
    p = np.stack([gx, gy, gz], -1)
    return np.all((p >= lo) & (p <= hi), axis=-1)


def _toy_parts(n, res=32, seed=0):
    """Random boxes/ellipsoids filling their normalised box, with random placements."""
    rng = np.random.default_rng(seed)
    c = (np.arange(res) + 0.5) / res - 0.5
    p = np.stack(np.meshgrid(c, c, c, indexing="ij"), -1)
    parts, s, t = [], [], []
    for _ in range(n):
        half = rng.uniform(0.15, 0.5, 3)
        half[rng.integers(3)] = 0.5  # longest side fills the part box
        if rng.random() < 0.5:
            g = np.all(np.abs(p) <= half, -1)
        else:
            g = ((p / half) ** 2).sum(-1) <= 1
        parts.append(g)
        sc = rng.uniform(0.3, 0.8)
        s.append(sc)
        t.append(rng.uniform(-(0.5 - sc / 2), 0.5 - sc / 2, 3))
    return (torch.from_numpy(np.stack(parts)).float()[:, None], torch.tensor(s).float(),
            torch.tensor(np.stack(t)).float())


def test_identity_placement_is_exact():
    vol = torch.rand(2, 1, 16, 16, 16)
    out = frames.place_volume(vol, torch.ones(2), torch.zeros(2, 3))
    assert torch.allclose(out, vol, atol=1e-6)
    theta = frames.placement_theta(torch.ones(1), torch.zeros(1, 3))
    assert torch.equal(theta, torch.eye(3, 4)[None])


def test_placed_box_matches_analytic():
    res = 64
    lo, hi = np.array([-0.5, -0.3, -0.2]), np.array([0.5, 0.3, 0.4])
    part = torch.from_numpy(_box_grid(res, lo, hi)).float()[None, None]
    s, t = 0.5, np.array([0.2, -0.1, 0.15])
    placed = frames.place_volume(part, torch.tensor([s]), torch.from_numpy(t[None]).float())[0, 0] >= 0.5
    want = _box_grid(res, s * lo + t, s * hi + t)
    inter = (placed.numpy() & want).sum()
    assert inter / (placed.numpy() | want).sum() > 0.93
    # where they differ, it is within one voxel of the analytic box boundary
    c = (np.arange(res) + 0.5) / res - 0.5
    pts = np.stack(np.meshgrid(c, c, c, indexing="ij"), -1)[placed.numpy() != want]
    d = np.minimum(np.abs(pts - (s * lo + t)), np.abs(pts - (s * hi + t))).min(-1)
    assert np.all(d <= 1.0 / res + 1e-6)
    # the placed box's centre is s * centre + t (axis order x, y, z not mixed up)
    idx = np.argwhere(placed.numpy())
    assert np.allclose(c[idx].mean(0), s * (lo + hi) / 2 + t, atol=1.0 / res)


def test_points_round_trip():
    q = torch.rand(3, 10, 3) - 0.5
    s, t = torch.rand(3) * 0.8 + 0.1, torch.rand(3, 3) - 0.5
    x = frames.place_points(q, s, t)
    assert torch.allclose(frames.unplace_points(x, s, t), q, atol=1e-6)
    assert torch.allclose(x[1, 2], q[1, 2] * s[1] + t[1])


def test_prepare_volume_pools_and_thresholds():
    g = np.zeros((1, 64, 64, 64), bool)
    g[0, :2, :2, :1] = True  # half a coarse voxel
    v = prepare_volume(g)
    assert v.shape == (1, 1, 32, 32, 32) and v[0, 0, 0, 0, 0] == 0.5


def test_pcn_trains_and_loss_falls():
    torch.manual_seed(0)
    vol, s, t = _toy_parts(16, res=16)
    placed = frames.place_volume(vol, s, t)
    ae = PartAutoencoder(AutoencoderConfig(res=16, channels=(8, 16, 16, 32), latent_dim=32))
    loc = Localizer(LocalizerConfig(res=16, channels=(8, 8, 16, 16), hidden=(32,), latent_dim=32))
    opt_ae = torch.optim.Adam(ae.parameters(), 3e-3)
    opt_loc = torch.optim.Adam(loc.parameters(), 3e-3)
    losses = []
    for _ in range(30):
        logits, _ = ae(vol)
        s_hat, t_hat = loc(torch.sigmoid(logits).detach())
        parts = pcn_losses(logits, vol, placed, s_hat, t_hat, s, t)
        loss = sum(parts.values())
        opt_ae.zero_grad()
        opt_loc.zero_grad()
        loss.backward()
        opt_ae.step()
        opt_loc.step()
        losses.append(loss.item())
    assert np.mean(losses[-5:]) < 0.6 * np.mean(losses[:3])
    with torch.no_grad():  # train-mode BN: 30 steps are too few for running statistics
        rec = torch.sigmoid(ae(vol)[0]) >= 0.5
    assert iou(rec, vol >= 0.5).mean() > 0.3


def test_assembly_aware_localizer_gets_gradient_from_y():
    loc = Localizer(LocalizerConfig(res=16, channels=(4, 4, 8, 8), hidden=(16,), latent_dim=8,
                                    assembly_aware=True))
    torch.nn.init.normal_(loc.fc[-1].weight)
    vol = torch.rand(2, 1, 16, 16, 16)
    y = torch.rand(2, 8, requires_grad=True)
    s, t = loc(vol, y)
    (s.sum() + t.sum()).backward()
    assert y.grad is not None and y.grad.abs().sum() > 0
    # geometry-only head ignores y
    geo = Localizer(LocalizerConfig(res=16, channels=(4, 4, 8, 8), hidden=(16,), latent_dim=8))
    assert geo.fc[0].in_features + 8 == loc.fc[0].in_features


def test_implicit_decoder_latent_terms_match_concat():
    torch.manual_seed(0)
    dec = ImplicitDecoder(ImplicitConfig(latent_dim=16, hidden=(32, 32, 16)))
    pts = torch.rand(2, 50, 3) - 0.5
    z = torch.rand(2, 16)
    out = dec(pts, z)
    assert out.shape == (2, 50)
    # reference: explicit concatenation of [h, xyz, z] at each layer
    zz = z[:, None].expand(-1, 50, -1)
    h = torch.nn.functional.leaky_relu(dec.layers[0](torch.cat([pts, zz], -1)), 0.02)
    for lin in dec.layers[1:]:
        h = torch.nn.functional.leaky_relu(lin(torch.cat([h, pts, zz], -1)), 0.02)
    assert torch.allclose(out, dec.out(h)[..., 0], atol=1e-5)


def test_grid_centres_order():
    c = frames.grid_centres(4)
    assert c.shape == (64, 3)
    assert torch.allclose(c[1], torch.tensor([-0.375, -0.375, -0.125]))  # z fastest
