"""PCN, frames and implicit decoder on toy data (tiny models, a few seconds each)."""
import json

import numpy as np
import pytest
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
    vol = torch.rand(2, 1, 16, 16, 16, generator=torch.Generator().manual_seed(0))
    out = frames.place_volume(vol, torch.ones(2), torch.zeros(2, 3))
    # exact up to float32 rounding of the sample coordinates (about 1e-6 of a voxel's weight)
    assert torch.allclose(out, vol, atol=1e-5)
    theta = frames.placement_theta(torch.ones(1), torch.zeros(1, 3))
    assert torch.equal(theta, torch.eye(3, 4)[None])


@pytest.mark.parametrize("b,res", [(1, 32), (7, 64), (25, 64), (3, 17)])
def test_placement_grid_is_affine_grid_bit_for_bit(b, res):
    """The broadcast grid must give exactly what affine_grid gives (the shipped rounds'
    results do not move), and the same gradients in s and t (training places through it)."""
    import torch.nn.functional as F

    g = torch.Generator().manual_seed(b * res)
    s = (torch.rand(b, generator=g) * 0.9 + 0.05).requires_grad_()
    t = (torch.rand(b, 3, generator=g) - 0.5).requires_grad_()
    ours = frames.placement_grid(frames.placement_theta(s, t), res)
    ref = F.affine_grid(frames.placement_theta(s, t), [b, 1, res, res, res], align_corners=False)
    assert torch.equal(ours, ref)
    w = torch.rand(ref.shape, generator=g)
    ds, dt = torch.autograd.grad((ours * w).sum(), (s, t))
    rs, rt = torch.autograd.grad((ref * w).sum(), (s, t))
    for ours_g, ref_g in ((ds, rs), (dt, rt)):  # sums over res^3 terms in another order
        assert torch.allclose(ours_g, ref_g, rtol=1e-3, atol=1e-4 * float(ref_g.abs().max()))


@pytest.mark.parametrize("b,r,res", [(6, 32, 64), (5, 16, 33), (4, 32, 32)])
def test_boxed_placement_is_place_volume_bit_for_bit(b, r, res):
    """Rounds place candidates only inside their boxes: every voxel must equal the full
    resampling, for boxes inside the grid, crossing its border, tiny, and off it."""
    g = torch.Generator().manual_seed(b * res)
    vol = torch.rand(b, 1, r, r, r, generator=g)
    s = torch.rand(b, generator=g) * 0.95 + 0.02
    t = (torch.rand(b, 3, generator=g) - 0.5) * 1.2
    s[0], t[0] = 0.01, torch.tensor([0.1, -0.2, 0.3])  # smaller than a voxel
    t[1] = torch.tensor([2.0, 0.0, 0.0])                 # off the grid: all zero
    full = frames.place_volume(vol, s, t, res)
    boxed = frames.place_volume_boxed(vol, s, t, res)
    assert torch.equal(boxed, full)
    assert not boxed[1].any() and boxed[2:].any()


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
    vol, s, t = _toy_parts(8, res=16)
    placed = frames.place_volume(vol, s, t)
    ae = PartAutoencoder(AutoencoderConfig(res=16, channels=(8, 16, 16, 32), latent_dim=32))
    loc = Localizer(LocalizerConfig(res=16, channels=(8, 8, 16, 16), hidden=(32,), latent_dim=32))
    opt_ae = torch.optim.Adam(ae.parameters(), 3e-3)
    opt_loc = torch.optim.Adam(loc.parameters(), 3e-3)
    losses = []
    for _ in range(20):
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
    with torch.no_grad():  # train-mode BN: 20 steps are too few for running statistics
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


def test_implicit_decoder_voxel_prior_matches_concat():
    torch.manual_seed(0)
    dec = ImplicitDecoder(ImplicitConfig(latent_dim=16, hidden=(32, 16), voxel_prior=True))
    pts = torch.rand(2, 40, 3) - 0.5
    from diverse_parts.engine.frames import sample_volume

    z, vox = torch.rand(2, 16), torch.rand(2, 1, 8, 8, 8)
    zz = z[:, None].expand(-1, 40, -1)
    x = torch.cat([pts, sample_volume(vox, pts)[..., None]], -1)
    h = torch.nn.functional.leaky_relu(dec.layers[0](torch.cat([x, zz], -1)), 0.02)
    h = torch.nn.functional.leaky_relu(dec.layers[1](torch.cat([h, x, zz], -1)), 0.02)
    assert torch.allclose(dec(pts, z, vox), dec.out(h)[..., 0], atol=1e-5)
    with pytest.raises(ValueError, match="voxel prior"):
        dec(pts, z)


def test_implicit_decoder_prior_stencil_samples_the_neighbours():
    from diverse_parts.engine.frames import grid_centres, sample_volume

    torch.manual_seed(0)
    dec = ImplicitDecoder(ImplicitConfig(latent_dim=16, hidden=(32, 16), voxel_prior=True,
                                         prior_stencil=1))
    assert dec.n_point == 3 + 27 and dec.layers[0].in_features == 3 + 27 + 16
    vox = torch.rand(1, 1, 8, 8, 8)
    # at a voxel centre well inside, the 27 samples are exactly the 3x3x3 block around it
    centre = grid_centres(8)[None, [(3 * 8 + 4) * 8 + 5]]  # voxel (3, 4, 5)
    got = dec.sample_prior(vox, centre)[0, 0]
    assert torch.allclose(got, vox[0, 0, 2:5, 3:6, 4:7].reshape(-1), atol=1e-6)
    # at any point, in the box or past it, each sample is the border-clamped prior at
    # point + offset (what the one-channel-per-offset shortcut must reproduce), for k = 1 and 2
    pts = (torch.rand(2, 40, 3) - 0.5) * 1.4
    vox2 = torch.rand(2, 1, 8, 8, 8)
    for k in (1, 2):
        d = ImplicitDecoder(ImplicitConfig(latent_dim=16, hidden=(8,), voxel_prior=True,
                                           prior_stencil=k))
        r = torch.arange(-k, k + 1, dtype=torch.float32)
        offsets = torch.stack(torch.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)
        q = (pts[:, :, None, :] + offsets / 8).reshape(2, -1, 3)
        want = sample_volume(vox2, q).reshape(2, 40, (2 * k + 1) ** 3)
        assert torch.allclose(d.sample_prior(vox2, pts), want, atol=1e-5)
    assert torch.allclose(dec.sample_prior(vox2, pts)[..., 13], sample_volume(vox2, pts),
                          atol=1e-5)
    # the batched training path and the one-part inference path agree
    z = torch.rand(1, 16)
    with torch.no_grad():
        one = dec.forward_terms(pts[:1], dec.latent_terms(z), vox2[:1])
    assert torch.allclose(one, dec(pts[:1].expand(2, -1, -1), z.expand(2, -1),
                                   vox2[:1].expand(2, -1, -1, -1, -1))[0].detach(), atol=1e-5)
    # meshing passes the prepared prior volume once per part: the same field
    with torch.no_grad():
        again = dec.forward_terms(pts[:1], dec.latent_terms(z), prior=dec.prior_volume(vox2[:1]))
    assert torch.equal(one, again)
    with pytest.raises(ValueError, match="needs voxel_prior"):
        ImplicitDecoder(ImplicitConfig(prior_stencil=1))


def test_sample_volume_hits_voxel_centres():
    from diverse_parts.engine.frames import grid_centres, sample_volume

    vol = torch.rand(2, 1, 8, 8, 8)
    pts = grid_centres(8)[None].expand(2, -1, -1)
    assert torch.allclose(sample_volume(vol, pts), vol.reshape(2, -1), atol=1e-6)
    # halfway between two x-neighbours: their mean (x is the first grid axis)
    mid = (pts[:, :1] + torch.tensor([1 / 16, 0, 0]))
    assert torch.allclose(sample_volume(vol, mid)[:, 0], vol[:, 0, :2, 0, 0].mean(1), atol=1e-6)


def test_grid_centres_order():
    c = frames.grid_centres(4)
    assert c.shape == (64, 3)
    assert torch.allclose(c[1], torch.tensor([-0.375, -0.375, -0.125]))  # z fastest


class _ToyDataset:
    """Dataset double in the on-disk layout (packed 64^3 grids): shapes of 3 random parts."""

    def __init__(self, n_shapes=6, seed=0):
        res = 64
        rng = np.random.default_rng(seed)
        c = (np.arange(res) + 0.5) / res - 0.5
        p = np.stack(np.meshgrid(c, c, c, indexing="ij"), -1)
        part, placed, sc, tr, sidx = [], [], [], [], []
        for si in range(n_shapes):
            for j in range(3):
                half = rng.uniform(0.2, 0.5, 3)
                half[j] = 0.5
                g = np.all(np.abs(p) <= half, -1)
                s = rng.uniform(0.3, 0.7)
                t = rng.uniform(-(0.5 - s / 2), 0.5 - s / 2, 3)
                q = (p - t) / s
                pl = np.all(np.abs(q) <= half, -1)
                part.append(np.packbits(g.reshape(-1)))
                placed.append(np.packbits(pl.reshape(-1)))
                sc.append(s)
                tr.append(t)
                sidx.append(si)
        k = 256
        pts = rng.uniform(-0.5, 0.5, (len(part), k, 3)).astype(np.float16)
        occ = np.stack([np.all(np.abs(pts[i]) <= 0.3, -1) for i in range(len(part))])
        self.parts = {"part_grid": np.stack(part), "placed_grid": np.stack(placed),
                      "scale": np.float32(sc), "translation": np.float32(tr),
                      "shape_index": np.int32(sidx), "sample_points": pts,
                      "sample_occ": occ.astype(np.uint8)}
        self.shapes = {"name": np.array([f"s{i}" for i in range(n_shapes)]),
                       "part_ptr": np.arange(0, 3 * n_shapes + 1, 3, dtype=np.int32)}
        self.meta = {"category": "chair", "resolution": 64, "hash": "toy",
                     "split": {"train": list(range(n_shapes - 2)),
                               "test": list(range(n_shapes - 2, n_shapes))}}


def test_pipeline_pcn_decoder_export_on_toy_data(tmp_path):
    from diverse_parts.engine import weights
    from diverse_parts.engine.models.config import DecoderTrainConfig, PCNTrainConfig
    from weights_tools import export, train_pcn

    ds = _ToyDataset()
    data = train_pcn.prepare_data(ds)
    assert data.part32.shape == (18, 1, 32, 32, 32) and len(data.test) == 6
    # "others" of part 0 = union of parts 1 and 2 of its shape
    assert torch.equal(data.others32[0] > 0, (data.placed32[1] > 0) | (data.placed32[2] > 0))
    m = train_pcn.train_pcn(
        tmp_path, data, ae_cfg=AutoencoderConfig(channels=(4, 8, 8, 16), latent_dim=16),
        loc_cfg=LocalizerConfig(channels=(4, 4, 8, 8), hidden=(16,), latent_dim=16),
        tcfg=PCNTrainConfig(epochs=2, batch_size=12), eval_every=0, progress=False)
    for k in ("pcn_iou", "placed_iou", "placement_translation_error", "placement_scale_error",
              "geometry_only_placed_iou", "geometry_only_placement_translation_error",
              "geometry_only_placement_scale_error"):
        assert 0.0 <= m[k] < 10, k
    # per label: the split of the same per-part figures (part-weighted means give them back)
    ae, aw, geo = (weights.load_module(tmp_path / "weights", n)
                   for n in ("pcn", "localizer", "localizer_geometry_only"))
    labels = ["seat", "back", "legs"] * 6
    ev = train_pcn.evaluate_placement(ae, aw, geo, data, data.test, "cpu", labels=labels)
    by = ev["by_label"]
    assert set(by) == {"seat", "back", "legs"} and sum(v["parts"] for v in by.values()) == 6
    for k, total in (("placed_iou", "placed_iou"),
                     ("placed_iou_gt_placement", "placed_iou_gt_placement"),
                     ("translation_error", "placement_translation_error")):
        assert sum(v[k] * v["parts"] for v in by.values()) / 6 == pytest.approx(ev[total])
    for v in by.values():
        assert max(v["translation_error_xyz"]) <= v["translation_error"] + 1e-6
    d = train_pcn.train_decoder(
        tmp_path, data, (ds.parts["sample_points"], ds.parts["sample_occ"]),
        cfg=ImplicitConfig(latent_dim=16, hidden=(16, 16)),
        tcfg=DecoderTrainConfig(epochs=3, batch_size=6, points_per_part=128), eval_parts=2,
        progress=False)
    assert 0.0 <= d["decoder_iou"] <= 1.0
    assert (tmp_path / "ckpt" / "pcn.pt").is_file() and (tmp_path / "logs" / "pcn.jsonl").is_file()
    man = export.export(tmp_path, tmp_path / "bundle", "chair")
    assert set(man["models"]) == {"pcn", "localizer", "localizer_geometry_only", "decoder"}
    assert "decoder_iou" in man["metrics"] and "pcn_iou" in man["metrics"]
    b = weights.load_bundle(tmp_path / "bundle")
    assert b["modules"]["localizer"].cfg.assembly_aware
    # the placement sampler reads the trained head's features; added on top of the bundle, it
    # leaves every other file and manifest field as they were
    from weights_tools.train_sampler import SamplerTrainConfig, train_sampler

    sm = train_sampler(tmp_path, data, tcfg=SamplerTrainConfig(epochs=3, draws=2),
                       progress=False)
    assert np.isfinite(sm["sampler_test_nll"]) and sm["sampler_seconds"] >= 0
    assert sm["sampler_examples"] == 2 * len(data.train)
    # from another dataset's parts (all of them, none seen by the head), recorded as such
    other = train_pcn.prepare_data(_ToyDataset())
    so = train_sampler(tmp_path, data, tcfg=SamplerTrainConfig(epochs=2, draws=1),
                       progress=False, fit_data=other, fit_info={"path": "toy"})
    assert so["sampler_examples"] == other.part32.shape[0]
    rec = json.loads((tmp_path / "weights" / "placement_sampler.json").read_text())
    assert rec["extra"]["train"]["fit_data"] == {"path": "toy"}
    sm = train_sampler(tmp_path, data, tcfg=SamplerTrainConfig(epochs=3, draws=2),
                       progress=False)
    before = {f: h for f, h in man["files"].items()}
    man2 = export.add_to_bundle(tmp_path, tmp_path / "bundle", "placement_sampler", "sampler")
    assert {f: man2["files"][f] for f in before} == before
    assert set(man2["files"]) - set(before) == {"placement_sampler.json",
                                                 "placement_sampler.safetensors"}
    assert man2["metrics"]["sampler_test_nll"] == sm["sampler_test_nll"]
    assert man2["metrics"]["pcn_iou"] == man["metrics"]["pcn_iou"]
    assert weights.load_bundle(tmp_path / "bundle")["modules"]["placement_sampler"].cfg.in_dim \
        == 16 + 16
    # resuming a finished stage trains nothing more and gives the same metrics
    m2 = train_pcn.train_pcn(
        tmp_path, data, ae_cfg=AutoencoderConfig(channels=(4, 8, 8, 16), latent_dim=16),
        loc_cfg=LocalizerConfig(channels=(4, 4, 8, 8), hidden=(16,), latent_dim=16),
        tcfg=PCNTrainConfig(epochs=2, batch_size=12), eval_every=0, progress=False)
    assert m2 == m


def test_refine_placement_trains_only_the_heads(tmp_path):
    """The placement stage starts from the run's weights (no pcn checkpoint needed, as in an
    unpacked bundle), changes the localisers and nothing of the autoencoder (its reconstruction
    IoU is unchanged), resumes to the same result, and a further run trains on top."""
    from diverse_parts.engine import weights
    from diverse_parts.engine.models.config import PCNTrainConfig
    from weights_tools import train_pcn

    data = train_pcn.prepare_data(_ToyDataset())
    with pytest.raises(SystemExit, match="pcn stage first"):
        train_pcn.refine_placement(tmp_path, data, epochs=1, progress=False)
    m = train_pcn.train_pcn(
        tmp_path, data, ae_cfg=AutoencoderConfig(channels=(4, 8, 8, 16), latent_dim=16),
        loc_cfg=LocalizerConfig(channels=(4, 4, 8, 8), hidden=(16,), latent_dim=16),
        tcfg=PCNTrainConfig(epochs=2, batch_size=12), eval_every=0, progress=False)
    w = tmp_path / "weights"
    before = {n: (w / f"{n}.safetensors").read_bytes()
              for n in ("pcn", "localizer", "localizer_geometry_only")}
    (tmp_path / "ckpt" / "pcn.pt").unlink()
    r = train_pcn.refine_placement(tmp_path, data, epochs=2, lr_factor=0.5, progress=False)
    assert (w / "pcn.safetensors").read_bytes() == before["pcn"]
    assert (w / "localizer.safetensors").read_bytes() != before["localizer"]
    assert (w / "localizer_geometry_only.safetensors").read_bytes() != \
        before["localizer_geometry_only"]
    assert r["pcn_iou"] == pytest.approx(m["pcn_iou"], abs=1e-6)
    assert weights.load_module(w, "localizer").cfg.assembly_aware
    logged = [json.loads(line) for line in (tmp_path / "logs" / "placement.jsonl").open()]
    assert [e["epoch"] for e in logged] == [0, 1, 2, 2] and "test" in logged[-1]
    assert train_pcn.refine_placement(tmp_path, data, epochs=2, lr_factor=0.5,
                                      progress=False) == r
    trained = (w / "localizer.safetensors").read_bytes()
    train_pcn.refine_placement(tmp_path, data, epochs=1, lr_factor=0.5, progress=False)
    assert (w / "localizer.safetensors").read_bytes() != trained
    history = json.loads((w / "localizer.json").read_text())["extra"]["placement"]["history"]
    assert history["epochs"] == 2


def test_refiner_stage_on_toy_data(tmp_path):
    """The refiner stage trains on a run's PCN and heads, reports the head's own figures beside
    the refined ones, resumes to the same result, and ships in the exported bundle."""
    from diverse_parts.engine import weights
    from diverse_parts.engine.models.config import PCNTrainConfig, RefinerConfig
    from diverse_parts.engine.session import load_models
    from weights_tools import export, train_pcn
    from weights_tools.train_refiner import RefinerTrainConfig, train_refiner

    data = train_pcn.prepare_data(_ToyDataset())
    train_pcn.train_pcn(
        tmp_path, data, ae_cfg=AutoencoderConfig(channels=(4, 8, 8, 16), latent_dim=16),
        loc_cfg=LocalizerConfig(channels=(4, 4, 8, 8), hidden=(16,), latent_dim=16),
        tcfg=PCNTrainConfig(epochs=1, batch_size=12), eval_every=0, progress=False)
    cfg = RefinerConfig(res=16, channels=(4, 8, 8, 8), hidden=(16,))
    tcfg = RefinerTrainConfig(epochs=2, batch_size=6)
    m = train_refiner(tmp_path, data, cfg=cfg, tcfg=tcfg, progress=False)
    for k in ("placed_iou", "unrefined_placed_iou", "placement_translation_error",
              "unrefined_placement_translation_error"):
        assert 0.0 <= m[k] <= 1.0, k
    # the geometry-only head and the reconstruction are not the refiner's business
    assert m["geometry_only_placed_iou"] == pytest.approx(
        json.loads((tmp_path / "metrics.json").read_text())["pcn"]["geometry_only_placed_iou"])
    assert m["placement_translation_error"] != m["unrefined_placement_translation_error"]
    assert train_refiner(tmp_path, data, cfg=cfg, tcfg=tcfg, progress=False) == m
    export.export(tmp_path, tmp_path / "bundle", "chair", require=("pcn", "localizer"))
    b = weights.load_bundle(tmp_path / "bundle")
    assert b["modules"]["refiner"].cfg.res == 16


def test_unpacked_bundle_warm_starts_the_refiner(tmp_path):
    """``export --unpack`` turns a bundle back into a run folder whose re-export holds the same
    model files; the refiner's warm start goes on from the bundle's refiner (at learning rate 0
    it stays exactly that model), and records where it started."""
    from diverse_parts.engine import weights
    from diverse_parts.engine.models.config import PCNTrainConfig, RefinerConfig
    from weights_tools import export, train_pcn
    from weights_tools.train_refiner import RefinerTrainConfig, train_refiner

    data = train_pcn.prepare_data(_ToyDataset())
    run = tmp_path / "run"
    train_pcn.train_pcn(
        run, data, ae_cfg=AutoencoderConfig(channels=(4, 8, 8, 16), latent_dim=16),
        loc_cfg=LocalizerConfig(channels=(4, 4, 8, 8), hidden=(16,), latent_dim=16),
        tcfg=PCNTrainConfig(epochs=1, batch_size=12), eval_every=0, progress=False)
    tcfg = RefinerTrainConfig(epochs=2, batch_size=6)
    m = train_refiner(run, data, cfg=RefinerConfig(res=16, channels=(4, 8, 8, 8), hidden=(16,)),
                      tcfg=tcfg, progress=False)
    man = export.export(run, tmp_path / "bundle", "chair", require=("pcn", "localizer"))

    again = tmp_path / "again"
    export.unpack(tmp_path / "bundle", again)
    with pytest.raises(SystemExit, match="not empty"):
        export.unpack(tmp_path / "bundle", again)
    man2 = export.export(again, tmp_path / "bundle2", "chair", require=("pcn", "localizer"))
    assert man2["files"] == man["files"] and man2["models"] == man["models"]
    assert man2["metrics"]["placed_iou"] == m["placed_iou"]

    frozen = train_refiner(again, data, tcfg=tcfg, progress=False, warm_start=0.0)
    shipped = weights.load_module(tmp_path / "bundle", "refiner")
    kept = weights.load_module(again / "weights", "refiner")
    # lr 0: every weight is the bundle's (only batch-norm statistics follow the data)
    for (k, a), (_, b) in zip(shipped.named_parameters(), kept.named_parameters()):
        assert torch.equal(a, b), k
    assert frozen["placed_iou"] == pytest.approx(m["placed_iou"], abs=0.02)
    rec = json.loads((again / "weights" / "refiner.json").read_text())
    assert rec["extra"]["train"]["warm_start"]["sha256"] == man["files"]["refiner.safetensors"]
    assert rec["config"]["res"] == 16  # the bundle's architecture, not the default

    moved = train_refiner(again, data, tcfg=tcfg, progress=False, warm_start=1.0)
    trained = weights.load_module(again / "weights", "refiner")
    assert any(not torch.equal(a, b) for a, b in zip(shipped.parameters(), trained.parameters()))
    assert set(moved) == set(m)
    with pytest.raises(SystemExit, match="nothing to warm-start"):
        train_refiner(tmp_path / "empty", data, tcfg=tcfg, progress=False, warm_start=0.5)


def test_warm_started_stage_time_adds_to_its_earlier_time(tmp_path):
    from weights_tools.train import _record_timing

    _record_timing(tmp_path, "refiner", 10.0)
    _record_timing(tmp_path, "pcn", 5.0)
    _record_timing(tmp_path, "refiner", 3.0, add=True)
    assert json.loads((tmp_path / "timings.json").read_text()) == \
        {"pcn": 5.0, "refiner": 13.0, "total": 18.0}
    _record_timing(tmp_path, "refiner", 2.0)  # a fresh run of the stage replaces its time
    assert json.loads((tmp_path / "timings.json").read_text())["refiner"] == 2.0


def test_which_stage_runs_add_to_the_recorded_time(tmp_path):
    from weights_tools.train import adds_to_earlier_time

    assert adds_to_earlier_time(tmp_path, "decoder", 0.3)
    assert not adds_to_earlier_time(tmp_path, "decoder", None)
    assert not adds_to_earlier_time(tmp_path, "pcn", 0.3)
    # a second reconstruction schedule goes on from the first one's decoder
    assert not adds_to_earlier_time(tmp_path, "reconstruction", None)
    (tmp_path / "weights").mkdir()
    rec = tmp_path / "weights" / "pcn.json"
    rec.write_text(json.dumps({"extra": {"train": {}}}))
    assert not adds_to_earlier_time(tmp_path, "reconstruction", None)
    rec.write_text(json.dumps({"extra": {"reconstruction": {"epochs": 20}}}))
    assert adds_to_earlier_time(tmp_path, "reconstruction", None)
    # likewise a placement schedule on heads that have had one
    loc = tmp_path / "weights" / "localizer.json"
    loc.write_text(json.dumps({"extra": {"train": {}}}))
    assert not adds_to_earlier_time(tmp_path, "placement", None)
    loc.write_text(json.dumps({"extra": {"placement": {"epochs": 10}}}))
    assert adds_to_earlier_time(tmp_path, "placement", None)


def test_reconstruction_stage_keeps_the_encoder_and_improves_the_decoder(tmp_path):
    """The reconstruction stage trains the PCN's voxel decoder alone: every latent (hence the
    PSNs' and the prior's inputs) stays bit-identical, the training loss falls, placement is
    re-measured on the new reconstruction, and the decoder stage can warm-start after it."""
    from diverse_parts.engine import weights
    from diverse_parts.engine.models.config import DecoderTrainConfig, PCNTrainConfig
    from weights_tools import train_pcn

    data = train_pcn.prepare_data(_ToyDataset())
    with pytest.raises(SystemExit, match="pcn stage first"):
        train_pcn.refine_reconstruction(tmp_path, data, epochs=1, progress=False)
    train_pcn.train_pcn(
        tmp_path, data, ae_cfg=AutoencoderConfig(channels=(4, 8, 8, 16), latent_dim=16),
        loc_cfg=LocalizerConfig(channels=(4, 4, 8, 8), hidden=(16,), latent_dim=16),
        tcfg=PCNTrainConfig(epochs=2, batch_size=12), eval_every=0, progress=False)
    w = tmp_path / "weights"
    vol = data.part32[:6].float()
    before = weights.load_module(w, "pcn")
    r = train_pcn.refine_reconstruction(tmp_path, data, epochs=4, lr_factor=1.0, progress=False)
    after = weights.load_module(w, "pcn")
    with torch.no_grad():
        assert torch.equal(before.encode(vol), after.encode(vol))
        assert not torch.equal(before.decode(before.encode(vol)), after.decode(after.encode(vol)))
    logged = [json.loads(line) for line in (tmp_path / "logs" / "reconstruction.jsonl").open()]
    assert [e["epoch"] for e in logged] == [0, 1, 2, 3, 4, 4]
    assert logged[4]["recon"] < logged[1]["recon"]
    assert r["pcn_iou"] == pytest.approx(logged[4]["test_pcn_iou"], abs=1e-6)
    assert "placed_iou" in r and "geometry_only_placed_iou" in r
    # resuming a finished stage trains nothing more
    assert train_pcn.refine_reconstruction(tmp_path, data, epochs=4, lr_factor=1.0,
                                           progress=False) == r
    tcfg = DecoderTrainConfig(epochs=2, batch_size=6, points_per_part=128)
    with pytest.raises(SystemExit, match="nothing to warm-start"):
        train_pcn.train_decoder(tmp_path, data, None, tcfg=tcfg, eval_parts=2, progress=False,
                                warm_start=0.5)
    train_pcn.train_decoder(tmp_path, data, None, cfg=ImplicitConfig(latent_dim=16,
                            hidden=(16, 16)), tcfg=tcfg, eval_parts=2, progress=False)
    first = (w / "decoder.safetensors").read_bytes()
    (tmp_path / "ckpt" / "decoder.pt").unlink()
    train_pcn.train_decoder(tmp_path, data, None, tcfg=tcfg, eval_parts=2, progress=False,
                            warm_start=0.5)
    rec = json.loads((w / "decoder.json").read_text())
    assert (w / "decoder.safetensors").read_bytes() != first
    assert rec["config"]["hidden"] == [16, 16]  # the architecture it started from
    assert rec["extra"]["train"]["warm_start"]["lr_scale"] == 0.5
    phases = [json.loads(line).get("phase") for line in
              (tmp_path / "logs" / "decoder.jsonl").open()][-3:-1]
    assert phases == [64, 64]  # a warm start trains on the fine points only


def test_placed_decoder_occupancy_is_the_decoder_read_through_the_placement():
    """Read at every centre: at identity placement it is the decoder's own occupancy; at
    (s, t) a shape-grid centre x is occupied exactly when the decoder says so at (x - t) / s,
    and nothing lies outside the part's box."""
    from weights_tools.train_pcn import placed_decoder_occupancy

    torch.manual_seed(0)
    dec = ImplicitDecoder(ImplicitConfig(latent_dim=8, hidden=(16, 16), voxel_prior=True,
                                         prior_stencil=1)).eval()
    z = torch.rand(2, 8)
    rec = torch.rand(2, 1, 32, 32, 32)
    res = 16
    pts = frames.grid_centres(res)
    with torch.no_grad():
        own = dec(pts[None].expand(2, -1, -1), z, rec) >= 0
        same = placed_decoder_occupancy(dec, z, rec, torch.ones(2), torch.zeros(2, 3), res,
                                        dense=True)
        assert torch.equal(same.reshape(2, -1), own)
        s, t = torch.tensor([0.5, 0.25]), torch.tensor([[0.25, 0.0, -0.1], [0.0, 0.2, 0.0]])
        got = placed_decoder_occupancy(dec, z, rec, s, t, res, dense=True).reshape(2, -1)
        q = frames.unplace_points(pts[None].expand(2, -1, -1), s, t)
        inside = (q.abs() <= 0.5).all(-1)
        want = (dec(q, z, rec) >= 0) & inside
    assert torch.equal(got, want) and got.any() and not got[~inside].any()


@pytest.mark.parametrize("category, label", [("chair", "legs"), ("airplane", "wings")])
def test_coarse_to_fine_read_is_the_dense_read_on_shipped_decoders(category, label):
    """The add-on meshes, and the evaluation scores, the shipped implicit decoder's field read
    coarse to fine; on thin parts (chair legs, wings), in their own box and placed in the shape
    box, that read must give the voxels that reading every centre gives (session 18 found the
    16^3 read losing a quarter of a leg's voxels)."""
    from diverse_parts.engine.session import Session
    from weights_tools.train_pcn import decoder_occupancy

    se = Session(category)
    lab = se.labels.index(label)
    z, _, (s, t) = se.prior.sample_placed(3, torch.Generator().manual_seed(0), label=lab)
    models = se.models
    with torch.no_grad():
        rec = torch.sigmoid(models.autoencoder.decode(z))
        for placement in (None, (s, t)):
            c2f = decoder_occupancy(models.decoder, z, rec, 64, placement=placement)
            dense = decoder_occupancy(models.decoder, z, rec, 64, placement=placement,
                                      dense=True)
            assert dense.sum() > 100 * len(z)  # real parts, not empty fields
            assert int((c2f != dense).sum()) <= 2 * len(z)
