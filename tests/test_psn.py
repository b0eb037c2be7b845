"""Part suggestion networks: training, sampling, determinism; classifier; train_psn pipeline."""
import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from diverse_parts.engine import weights
from diverse_parts.engine.models.classifier import ClassifierConfig, LabelClassifier
from diverse_parts.engine.models.psn import KINDS, make_config, make_psn
from weights_tools.train_psn import fit, psn_metrics, train_psn

D = 128
SMALL = {"mdn": {"hidden": 64}, "cgan": {"hidden": 64}, "cimle": {"hidden": 64},
         "cddpm": {"hidden": 192, "emb_dim": 64, "blocks": 2, "sample_steps": 10, "ema_decay": 0.9}}


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    # tiny MLPs: one thread is as fast and does not fight the other work on a 2-core machine
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def toy(n=256, modes=3, seed=0):
    """y random; z = one of `modes` fixed latents (chosen at random) shifted by a function of y:
    a multimodal conditional target."""
    g = torch.Generator().manual_seed(seed)
    y = torch.rand(n, D, generator=g)
    centres = 0.2 + 0.6 * torch.rand(modes, D, generator=g)
    k = torch.randint(0, modes, (n,), generator=g)
    z = centres[k] + 0.2 * (y - 0.5)
    return y, z


@pytest.mark.parametrize("kind", ["mdn", "cimle", "cddpm"])
def test_psn_trains(kind):
    y, z = toy()
    cfg = make_config(kind, **SMALL[kind])
    m = make_psn(kind, cfg)
    m.set_condition_stats(y)
    before = psn_metrics(m, y, z, k=4)["min_of_k_dist"]
    epochs = {"mdn": 20, "cimle": 20, "cddpm": 60}[kind]
    lr = {"mdn": 1e-3, "cimle": 1e-3, "cddpm": 2e-3}[kind]
    recs = fit(m, y, z, epochs, 64, lr, seed=0)
    after = psn_metrics(m, y, z, k=4)["min_of_k_dist"]
    assert recs[-1]["loss"] < recs[0]["loss"]
    assert after < 0.8 * before, (before, after)


def test_cgan_trains():
    """Adversarial losses need not fall, and matching the data's spread first moves samples away
    from the mean (min-of-k distance rises); its samples' spread stays too low (the mode
    collapse the paper reports). Check the generated latents move onto the data's mean."""
    y, z = toy(1024)
    cfg = make_config("cgan", hidden=128, lr=2e-4, lr_d=2e-4)
    m = make_psn("cgan", cfg)
    m.set_condition_stats(y)

    def marginal_error():
        s = m.sample(y, 1, torch.Generator().manual_seed(0))[:, 0]
        return float((s.mean(0) - z.mean(0)).abs().mean())

    before = marginal_error()
    recs = fit(m, y, z, 30, 64, cfg.lr, seed=0)
    assert all(np.isfinite(r["g_loss"]) and np.isfinite(r["d_loss"]) for r in recs)
    assert marginal_error() < 0.75 * before


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("n", [1, 4, 7])
def test_sample_shape_distinct_and_seeded(kind, n):
    m = make_psn(kind, make_config(kind, **SMALL[kind]))
    if kind == "cddpm":  # zero-initialised output layer: give the untrained denoiser some weights
        torch.nn.init.normal_(m.ema.out[-1].weight, std=0.05)
    y = torch.rand(3, D)
    a = m.sample(y, n, torch.Generator().manual_seed(1))
    b = m.sample(y, n, torch.Generator().manual_seed(1))
    c = m.sample(y, n, torch.Generator().manual_seed(2))
    assert a.shape == (3, n, D)
    assert torch.equal(a, b) and not torch.equal(a, c)
    if n > 1:
        d = torch.cdist(a, a) + torch.eye(n) * 1e3
        assert d.min() > 1e-4  # n distinct suggestions per condition


def test_cimle_picks_nearest():
    m = make_psn("cimle", make_config("cimle", hidden=32, samples=6))
    y, z = torch.rand(5, D), torch.rand(5, D)
    noise = torch.randn(5, 6, m.config.noise_dim)
    fake, idx = m.nearest(y, z, noise)
    dist = (fake - z[:, None]).norm(dim=2).detach()  # [5, 6]: the brute-force reference
    brute = torch.tensor([min(range(6), key=lambda j: float(dist[i, j])) for i in range(5)])
    assert torch.equal(idx, brute)
    loss = m.loss(y, z, noise=noise)["loss"]
    assert torch.allclose(loss, ((fake[torch.arange(5), idx] - z) ** 2).mean())
    # any other choice would be further away
    assert loss <= ((fake - z[:, None]) ** 2).mean((0, 2)).min() + 1e-6


def test_mdn_weights_get_gradient_and_sampling_follows_weights():
    m = make_psn("mdn", make_config("mdn", hidden=32))
    h = m.config.components
    y, z = toy(64)
    m.loss(y, z)["loss"].backward()
    last = m.net[-1]
    assert last.weight.grad[:h].abs().sum() > 0 and last.bias.grad[:h].abs().sum() > 0
    # fix the mixture: weights (.6, .3, .1, 0), component j has mean j/4, tiny std
    with torch.no_grad():
        last.weight.zero_()
        last.bias.zero_()
        last.bias[:h] = torch.log(torch.tensor([0.6, 0.3, 0.1, 1e-9]))
        last.bias[h:h + h * D] = (torch.arange(h).float() / 4).repeat_interleave(D)
        last.bias[h + h * D:] = -20.0  # log-std at its floor
    s = m.sample(torch.rand(2, D), 4000, torch.Generator().manual_seed(0))
    comp = (s.mean(-1) * 4).round().long()
    freq = torch.bincount(comp.flatten(), minlength=h).float() / comp.numel()
    assert torch.allclose(freq, torch.tensor([0.6, 0.3, 0.1, 0.0]), atol=0.03)
    # the likelihood really mixes: a point at component 1's mean gets log(0.3) + its density
    lp = m.log_prob(torch.rand(1, D), torch.full((1, D), 0.25))
    _, _, log_std = m.mixture(torch.rand(1, D))
    expect = np.log(0.3) - float(log_std[0, 1].sum().detach()) - 0.5 * D * np.log(2 * np.pi)
    assert abs(float(lp.detach()) - expect) < 1e-2 * abs(expect)


def test_classifier_separable():
    g = torch.Generator().manual_seed(0)
    centres = torch.rand(4, D, generator=g)
    lab = torch.randint(0, 4, (400,), generator=g)
    z = (centres[lab] + 0.1 * torch.randn(400, D, generator=g)).clamp(0, 1)
    clf = LabelClassifier(ClassifierConfig(num_labels=4, hidden=64))
    fit(clf, z[:300], lab[:300], 20, 64, 1e-3)
    assert float((clf.predict(z[300:]) == lab[300:]).float().mean()) >= 0.9


@pytest.mark.parametrize("kind", KINDS)
def test_save_load_roundtrip(kind, tmp_path):
    m = make_psn(kind, make_config(kind, **SMALL[kind]))
    m.set_condition_stats(torch.rand(32, D))
    weights.save_module(tmp_path, f"psn_{kind}", m, m.config)
    m2 = weights.load_module(tmp_path, f"psn_{kind}")
    assert type(m2) is type(m) and m2.config == m.config
    assert torch.allclose(m2.y_std, m.y_std, rtol=1e-3)
    if kind == "cddpm":
        assert any(k.startswith("ema.") for k in m2.state_dict())
        assert torch.allclose(m2.alpha_bar, m.alpha_bar)  # recomputed in fp32, not stored in fp16
    y = torch.rand(2, D)
    a = m.sample(y, 3, torch.Generator().manual_seed(0))
    b = m2.sample(y, 3, torch.Generator().manual_seed(0))
    assert (a - b).abs().max() < 0.05  # fp16 storage


def _fake_dataset(shapes=6, seed=0):
    """64^3 dataset double (CONVENTIONS.md layout): parts are random boxes, labels = local index."""
    rng = np.random.default_rng(seed)
    counts = [4 if i % 2 else 3 for i in range(shapes)]
    P, R = sum(counts), 64
    placed = np.zeros((P, R, R, R), bool)
    part = np.zeros((P, R, R, R), bool)
    for p in range(P):
        lo = rng.integers(0, 40, 3)
        sz = rng.integers(8, 24, 3)
        placed[p, lo[0]:lo[0] + sz[0], lo[1]:lo[1] + sz[1], lo[2]:lo[2] + sz[2]] = True
        part[p, :sz[0] * 2, :sz[1] * 2, :sz[2] * 2] = True
    ptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)
    parts = {"label": np.concatenate([np.arange(c) for c in counts]).astype(np.int16),
             "placed_grid": np.packbits(placed.reshape(P, -1), axis=1),
             "part_grid": np.packbits(part.reshape(P, -1), axis=1)}
    meta = {"resolution": R, "labels": ["a", "b", "c", "d"], "hash": "x",
            "split": {"train": list(range(shapes - 2)), "test": [shapes - 2, shapes - 1]}}
    return SimpleNamespace(meta=meta, parts=parts, shapes={"part_ptr": ptr})


def test_train_psn_pipeline_and_resume(tmp_path):
    ds = _fake_dataset()
    w = torch.randn(32 ** 3, D, generator=torch.Generator().manual_seed(0)) / 40
    encode = lambda v: torch.sigmoid(v.flatten(1) @ w)  # noqa: E731 - a fixed random "encoder"
    cfgs = {k: dict(SMALL[k], epochs=3) for k in KINDS}
    res = train_psn(tmp_path, ds, list(KINDS), "cpu", 0, 1.0, encode=encode, configs=cfgs)
    for k in KINDS:
        assert (tmp_path / "weights" / f"psn_{k}.safetensors").is_file()
        lines = (tmp_path / "logs" / f"psn_{k}.jsonl").read_text().splitlines()
        assert len(lines) == 3 and "loss" in json.loads(lines[0])
        assert res[k]["train_s"] > 0 and np.isfinite(res[k]["min_of_k_dist"])
    assert "nll" in res["mdn"] and 0.0 <= res["label_accuracy"] <= 1.0
    assert res["train_pairs"] == 2 * 9 + 2 * 28 and res["test_pairs"] == 9 + 28
    again = train_psn(tmp_path, ds, ["cimle"], "cpu", 0, 1.0, encode=encode, configs=cfgs)
    assert again["cimle"]["skipped"] and again["cimle"]["min_of_k_dist"] == res["cimle"]["min_of_k_dist"]
    # a PSN saved from other codes (another encoder, or a regenerated dataset) is trained again
    other = lambda v: torch.sigmoid(v.flatten(1) @ (2 * w))  # noqa: E731
    redo = train_psn(tmp_path, ds, ["cimle"], "cpu", 0, 1.0, encode=other, configs=cfgs)
    assert not redo["cimle"].get("skipped")
    assert again["classifier"]["skipped"] and not redo["classifier"].get("skipped")
    assert redo["cimle"]["codes_sha256"] != res["cimle"]["codes_sha256"]
    # the same codes under another config (a changed default, a --psn-config) train again too
    more = {**cfgs, "cimle": dict(cfgs["cimle"], samples=7)}
    moved = train_psn(tmp_path, ds, ["cimle"], "cpu", 0, 1.0, encode=other, configs=more)
    assert not moved["cimle"].get("skipped")
    saved = json.loads((tmp_path / "weights" / "psn_cimle.json").read_text())["config"]
    assert saved["samples"] == 7
    kept = train_psn(tmp_path, ds, ["cimle"], "cpu", 0, 1.0, encode=other, configs=more)
    assert kept["cimle"]["skipped"]
    # density weighting is a training setting: the same model learns from other draws
    dense = {**more, "cimle": dict(more["cimle"], density_weight=2.0, density_k=2)}
    runs = []
    for c in (more, dense):
        torch.manual_seed(0)  # the same initial weights for both
        runs.append(train_psn(tmp_path, ds, ["cimle"], "cpu", 0, 1.0, encode=other, configs=c,
                              overwrite=True, classifier=False)["cimle"]["min_of_k_dist"])
    assert runs[0] != runs[1]
    saved = json.loads((tmp_path / "weights" / "psn_cimle.json").read_text())["config"]
    assert saved["density_weight"] == 2.0 and saved["density_k"] == 2
    # the same power given per label, to every label, is the same weighting: the same model
    per_label = {**more, "cimle": dict(more["cimle"], density_k=2,
                                       density_weight_by_label={lb: 2.0 for lb in "abcd"})}
    torch.manual_seed(0)
    got = train_psn(tmp_path, ds, ["cimle"], "cpu", 0, 1.0, encode=other, configs=per_label,
                    overwrite=True, classifier=False)["cimle"]["min_of_k_dist"]
    assert got == runs[1]
    with pytest.raises(ValueError, match=r"density_weight_by_label names 'legs'"):
        train_psn(tmp_path, ds, ["cimle"], "cpu", 0, 1.0, encode=other, overwrite=True,
                  configs={"cimle": dict(more["cimle"], density_weight_by_label={"legs": 4})})


def test_psn_config_flag_parses_and_refuses_bad_fields():
    from weights_tools.train import parse_psn_configs

    assert parse_psn_configs(["cimle.samples=16", "cddpm.lr=2e-4", "cimle.noise_dim=8"]) == {
        "cimle": {"samples": 16, "noise_dim": 8}, "cddpm": {"lr": 2e-4}}
    assert parse_psn_configs([]) == {}
    for bad in ("cimle.samples", "samples=16", "gan.samples=16", "cimle.smaples=16",
                "cddpm.guidance=0.5",  # guidance without cond_dropout: nothing to guide with
                "cddpm.density_weight=-1", "cimle.density_k=0"):
        with pytest.raises(SystemExit) as e:
            parse_psn_configs([bad])
        assert "--psn-config" in str(e.value)


def test_cddpm_guidance_widens_towards_the_unconditioned_spread(tmp_path):
    """Trained with the condition dropped at random, guidance 0 samples the parts of every
    assembly (wide), guidance 1 those of the given one (narrow, on target); untrained for it,
    guidance is refused rather than silently ignored."""
    d = 8  # small latents: the toy trains in seconds
    y = torch.rand(512, d, generator=torch.Generator().manual_seed(0))
    z = 0.1 + 0.8 * y  # the part follows from its assembly; over all assemblies it spreads wide
    small = dict(SMALL["cddpm"], hidden=128, latent_dim=d, cond_dim=d)
    m = make_psn("cddpm", make_config("cddpm", **small, cond_dropout=0.3))
    m.set_condition_stats(y)
    fit(m, y, z, 60, 64, 2e-3, seed=0)
    y0, z0 = y[:8], z[:8]

    def spread_and_error(w):
        s = m.sample(y0, 16, torch.Generator().manual_seed(0), guidance=w)
        spread = float((s - s.mean(1, keepdim=True)).norm(dim=-1).mean())
        return spread, float((s.mean(1) - z0).norm(dim=-1).mean())

    (s1, e1), (s0, e0) = spread_and_error(1.0), spread_and_error(0.0)
    (sh, eh) = spread_and_error(0.5)
    assert s1 < sh < s0 and s0 > 2 * s1, (s1, sh, s0)
    assert e1 < 0.5 * e0, (e1, e0)
    # the null condition is saved with the weights and the guidance with the config
    m.config.guidance = 0.5
    weights.save_module(tmp_path, "psn_cddpm", m, m.config)
    back = weights.load_module(tmp_path, "psn_cddpm")
    assert back.config.guidance == 0.5 and torch.allclose(back.null_y, m.null_y, atol=1e-3)
    again = back.sample(y0, 16, torch.Generator().manual_seed(0))
    assert abs(float((again - again.mean(1, keepdim=True)).norm(dim=-1).mean()) - sh) < 0.05 * sh
    plain = make_psn("cddpm", make_config("cddpm", **small))
    with pytest.raises(ValueError, match="cond_dropout"):
        plain.sample(y0, 2, guidance=0.5)
    assert plain.sample(y0, 2).shape == (8, 2, d)  # guidance 1, the default, needs nothing


def test_cddpm_temperature_widens_its_draws_and_leaves_them_as_they_were_at_1(tmp_path):
    """The initial noise's scale: > 1 spreads a trained model's draws for one assembly wider,
    < 1 narrower; at 1 the draws are those of a model without the setting, bit for bit; it is
    saved with the config and refused when not positive."""
    d = 8
    g = torch.Generator().manual_seed(0)
    y = torch.rand(512, d, generator=g)
    z = (0.5 + 0.3 * torch.randn(512, d, generator=g)).clamp(0.05, 0.95)  # wide given y
    small = dict(SMALL["cddpm"], hidden=128, latent_dim=d, cond_dim=d)
    m = make_psn("cddpm", make_config("cddpm", **small))
    m.set_condition_stats(y)
    fit(m, y, z, 30, 64, 2e-3, seed=0)
    y0 = y[:8]

    def draws(t):
        m.config.temperature = t
        return m.sample(y0, 32, torch.Generator().manual_seed(0))

    def spread(s):
        return float((s - s.mean(1, keepdim=True)).norm(dim=-1).mean())

    plain = draws(1.0)
    assert torch.equal(plain, m.sample(y0, 32, torch.Generator().manual_seed(0)))
    narrow, wide = spread(draws(0.5)), spread(draws(1.5))
    assert narrow < spread(plain) < wide, (narrow, spread(plain), wide)
    m.config.temperature = 1.5
    weights.save_module(tmp_path, "psn_cddpm", m, m.config)
    back = weights.load_module(tmp_path, "psn_cddpm")
    assert back.config.temperature == 1.5
    assert torch.allclose(back.sample(y0, 32, torch.Generator().manual_seed(0)), draws(1.5),
                          atol=0.02)
    for bad in (0.0, -1.0):
        with pytest.raises(ValueError, match="temperature"):
            make_config("cddpm", **small, temperature=bad)


def test_sharpen_codes_moves_entries_to_their_own_corner():
    from diverse_parts.engine.models.psn import sharpen_codes

    z = torch.tensor([0.02, 0.3, 0.5, 0.7, 0.98])
    assert torch.equal(sharpen_codes(z, 1.0), z)
    s = sharpen_codes(z, 2.0)
    # each entry keeps its side of 0.5 and moves away from it; 0.5 itself stays
    assert torch.all((s - 0.5).sign() == (z - 0.5).sign())
    assert torch.all((s - 0.5).abs()[[0, 1, 3, 4]] > (z - 0.5).abs()[[0, 1, 3, 4]])
    assert abs(float(s[2]) - 0.5) < 1e-6
    assert torch.all((sharpen_codes(z, 4.0) - 0.5).abs() >= (s - 0.5).abs())


def test_sharpen_is_calibrated_to_the_real_codes_and_kept_without_retraining(tmp_path):
    """A PSN trained on near-binary codes hedges the entries it cannot tell from its condition;
    train_psn calibrates the factor that gives its samples as few entries between the corners
    as the real codes have; the sharpen stage does the same to a saved PSN without training it
    again, leaving its weights file as it is; a factor given with --psn-config is kept."""
    from weights_tools.train_psn import calibrate_sharpen, draw_samples, mid_share, sharpen_psns

    d = 16
    g = torch.Generator().manual_seed(0)
    y = torch.rand(512, d, generator=g)
    # half the entries follow the condition, half are coin flips it cannot predict
    z = torch.cat([(y[:, :8] > 0.5).float(), torch.randint(0, 2, (512, 8), generator=g).float()], 1)
    z = 0.03 + 0.94 * z
    m = make_psn("mdn", make_config("mdn", hidden=64, latent_dim=d, cond_dim=d, components=1))
    fit(m, y, z, 40, 64, 3e-3, seed=0)
    cal = calibrate_sharpen(m, y[:128], z[:128], seed=0)
    assert cal["mid_share_real"] == 0.0 and cal["mid_share_raw"] > 0.2, cal
    assert cal["sharpen"] > 1.5 and cal["mid_share_sharpened"] <= cal["mid_share_raw"] / 2, cal
    # the psn stage draws the test samples once for its metrics and the calibration alike
    smp = draw_samples(m, y[:128], seed=0)
    assert smp.shape == (128, 8, d)
    assert calibrate_sharpen(m, y[:128], z[:128], seed=0, samples=smp) == cal
    assert psn_metrics(m, y[:128], z[:128], seed=0, samples=smp) == psn_metrics(m, y[:128], z[:128], seed=0)
    # and the calibration reads the samples it is given: binary ones need no sharpening
    assert calibrate_sharpen(m, y[:128], z[:128], samples=smp.clamp(0, 1).round())["sharpen"] == 1.0

    ds = _fake_dataset()
    w = torch.randn(32 ** 3, D, generator=torch.Generator().manual_seed(0)) / 40
    encode = lambda v: torch.sigmoid(v.flatten(1) @ w)  # noqa: E731 - a fixed random "encoder"
    cfgs = {"cimle": dict(SMALL["cimle"], epochs=3)}
    res = train_psn(tmp_path, ds, ["cimle"], "cpu", 0, 1.0, encode=encode, configs=cfgs,
                    classifier=False)
    wdir = tmp_path / "weights"
    rec = json.loads((wdir / "psn_cimle.json").read_text())
    assert rec["config"]["sharpen"] == res["cimle"]["sharpen"] >= 1.0
    assert 0.0 <= res["cimle"]["mid_share_sharpened"] <= res["cimle"]["mid_share_raw"]
    assert weights.load_module(wdir, "psn_cimle").config.sharpen == res["cimle"]["sharpen"]
    # a saved PSN from before calibration (factor 1, no shares recorded) is calibrated, not trained
    weights.update_record(wdir, "psn_cimle", config={"sharpen": 1.0},
                          extra={k: v for k, v in rec["extra"].items() if not k.startswith("mid")})
    before = (wdir / "psn_cimle.safetensors").read_bytes()
    again = sharpen_psns(tmp_path, ds, ["cimle"], encode=encode)
    assert again["cimle"]["sharpen"] == res["cimle"]["sharpen"]
    assert (wdir / "psn_cimle.safetensors").read_bytes() == before
    kept = train_psn(tmp_path, ds, ["cimle"], "cpu", 0, 1.0, encode=encode, configs=cfgs,
                     classifier=False)
    assert kept["cimle"]["skipped"]  # the calibrated factor is not a changed config
    given = {"cimle": dict(cfgs["cimle"], sharpen=3.0)}
    fixed = train_psn(tmp_path, ds, ["cimle"], "cpu", 0, 1.0, encode=encode, configs=given,
                      classifier=False)
    assert fixed["cimle"]["skipped"] and fixed["cimle"]["sharpen"] == 3.0
    assert weights.load_module(wdir, "psn_cimle").config.sharpen == 3.0
    assert (wdir / "psn_cimle.safetensors").read_bytes() == before
    # a bank pull is a sampling setting too: a saved one is kept as it is, a given one is set
    weights.update_record(wdir, "psn_cimle", config={"bank_pull": 0.5})
    kept = train_psn(tmp_path, ds, ["cimle"], "cpu", 0, 1.0, encode=encode, configs=cfgs,
                     classifier=False)
    assert kept["cimle"]["skipped"] and weights.load_module(wdir, "psn_cimle").config.bank_pull == 0.5
    pulled = {"cimle": dict(cfgs["cimle"], bank_pull=0.25)}
    kept = train_psn(tmp_path, ds, ["cimle"], "cpu", 0, 1.0, encode=encode, configs=pulled,
                     classifier=False)
    assert kept["cimle"]["skipped"] and weights.load_module(wdir, "psn_cimle").config.bank_pull == 0.25
    by_label = {"cimle": dict(cfgs["cimle"], bank_pull_by_label={"b": 0.0})}
    kept = train_psn(tmp_path, ds, ["cimle"], "cpu", 0, 1.0, encode=encode, configs=by_label,
                     classifier=False)
    cfg = weights.load_module(wdir, "psn_cimle").config
    assert kept["cimle"]["skipped"] and cfg.bank_pull_by_label == {"b": 0.0}
    # a label the data lacks would never be pulled: refused before anything is touched
    with pytest.raises(ValueError, match=r"'legs', not a label of this dataset \(a, b, c, d\)"):
        train_psn(tmp_path, ds, ["cimle"], "cpu", 0, 1.0, encode=encode, classifier=False,
                  configs={"cimle": dict(cfgs["cimle"], bank_pull_by_label={"legs": 0.0})})
    assert weights.load_module(wdir, "psn_cimle").config.bank_pull_by_label == {"b": 0.0}
    assert cfg.bank_pull == 0.25  # not given this time: kept as it was
    assert (wdir / "psn_cimle.safetensors").read_bytes() == before
    with pytest.raises(FileNotFoundError, match="psn_mdn"):
        sharpen_psns(tmp_path, ds, ["mdn"], encode=encode)
    assert mid_share(torch.tensor([0.05, 0.5, 0.95, 0.2])) == 0.5


def test_a_calibrated_factor_ships_without_changing_where_the_model_learned(tmp_path):
    """export --add psn_KIND --stage sharpen ships a new factor: only that model's JSON changes,
    and the manifest's record of the data the model was trained on stays as it was (the sharpen
    stage calibrates on this data, it does not train on it)."""
    import shutil

    from diverse_parts.engine.session import Session
    from weights_tools import export

    bundle = tmp_path / "chair"
    shutil.copytree(Session("chair").bundle, bundle)
    before = json.loads((bundle / weights.MANIFEST).read_text())
    run = tmp_path / "run"
    export.unpack(bundle, run)
    (run / "dataset.json").write_text(json.dumps({"hash": "f" * 64}))  # other data than the bundle's
    weights.update_record(run / "weights", "psn_cimle", config={"sharpen": 2.0})
    weights.update_record(run / "weights", "psn_cddpm", config={"sharpen": 1.5})
    for kind in ("cimle", "cddpm"):
        man = export.add_to_bundle(run, bundle, f"psn_{kind}", "sharpen")
    changed = {f for f in man["files"] if man["files"][f] != before["files"].get(f)}
    assert changed == {"psn_cimle.json", "psn_cddpm.json"}
    assert man["dataset"].get("models_from", {}) == before["dataset"].get("models_from", {})
    loaded = weights.load_bundle(bundle)["modules"]
    assert loaded["psn_cimle"].config.sharpen == 2.0 and loaded["psn_cddpm"].config.sharpen == 1.5


def test_export_set_changes_a_shipped_models_setting_and_nothing_else(tmp_path, capsys):
    """export --set psn_cimle.bank_pull=0.3: that model's JSON and the manifest change, every
    weights file stays byte for byte, and the bundle loads with the new value. A model or a field
    the bundle lacks is refused before anything is written."""
    import shutil

    from diverse_parts.engine.session import Session
    from weights_tools import export

    bundle = tmp_path / "chair"
    shutil.copytree(Session("chair").bundle, bundle)
    before = {p.name: p.read_bytes() for p in bundle.iterdir()}
    assert export.main(["--out", str(bundle), "--set", "psn_cimle.bank_pull=0.3",
                        "--set", "psn_cddpm.sharpen=1.5"]) == 0
    assert "bank_pull" in capsys.readouterr().out
    after = {p.name: p.read_bytes() for p in bundle.iterdir()}
    changed = {n for n in before if before[n] != after[n]}
    assert changed == {"psn_cimle.json", "psn_cddpm.json", weights.MANIFEST}
    loaded = weights.load_bundle(bundle)["modules"]
    assert loaded["psn_cimle"].config.bank_pull == 0.3 and loaded["psn_cddpm"].config.sharpen == 1.5
    # a share per label: read as a JSON object, loaded as it was set
    assert export.main(["--out", str(bundle), "--set",
                        'psn_cimle.bank_pull_by_label={"legs": 0, "back": 0.25}']) == 0
    assert weights.load_bundle(bundle)["modules"]["psn_cimle"].config.bank_pull_by_label == {
        "legs": 0, "back": 0.25}
    # the prior's pull too (initial parts)
    assert export.main(["--out", str(bundle), "--set", "prior.bank_pull=0.5"]) == 0
    assert weights.load_bundle(bundle)["modules"]["prior"].config.bank_pull == 0.5
    after = {p.name: p.read_bytes() for p in bundle.iterdir()}
    for bad in ("psn_cimle.bank_pul=0.3", "psn_none.sharpen=2", "psn_cimle=0.3",
                "psn_cimle.bank_pull=1.5", 'psn_cimle.bank_pull_by_label={"leg": 0}',
                'psn_cimle.bank_pull_by_label={"legs": -1}', "psn_cimle.bank_pull_by_label=0.2",
                "prior.bank_pull=1.5"):
        with pytest.raises(SystemExit):
            export.main(["--out", str(bundle), "--set", bad])
        assert {p.name: p.read_bytes() for p in bundle.iterdir()} == after


def test_a_bundle_ships_psns_without_what_only_training_reads(tmp_path):
    import json

    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    from diverse_parts.engine import weights
    from weights_tools import export as X

    run, bundle, old = tmp_path / "run", tmp_path / "bundle", tmp_path / "old"
    torch.manual_seed(0)
    saved = {}
    for kind in KINDS:
        m = make_psn(kind, make_config(kind, **SMALL[kind]))
        if kind == "cddpm":  # an EMA apart from the online weights, as after training
            torch.nn.init.normal_(m.ema.out[-1].weight, std=0.05)
            torch.nn.init.normal_(m.denoiser.out[-1].weight, std=0.05)
        weights.save_module(run, f"psn_{kind}", m.eval(), m.config)
        saved[kind] = weights.load_module(run, f"psn_{kind}")  # as training left it
    bundle.mkdir()
    old.mkdir()
    for kind in KINDS:
        weights.copy_verified(run, bundle, f"psn_{kind}")
        weights.copy_verified(run, old, f"psn_{kind}", inference_only=False)

    def keys(d, kind):
        with safe_open(str(d / f"psn_{kind}.safetensors"), "pt") as f:
            return set(f.keys())

    assert not any(k.startswith("discriminator.") for k in keys(bundle, "cgan"))
    assert not any(k.startswith("denoiser.") for k in keys(bundle, "cddpm"))
    assert any(k.startswith("ema.") for k in keys(bundle, "cddpm"))
    for kind in ("mdn", "cimle"):  # nothing to leave out: the very file
        assert ((bundle / f"psn_{kind}.safetensors").read_bytes()
                == (run / f"psn_{kind}.safetensors").read_bytes())
    assert sum(p.stat().st_size for p in bundle.iterdir()) < 0.75 * sum(
        p.stat().st_size for p in old.iterdir())
    y = torch.rand(3, D)
    for kind in KINDS:
        shipped = weights.load_module(bundle, f"psn_{kind}")
        assert torch.equal(shipped.sample(y, 4, torch.Generator().manual_seed(1)),
                           saved[kind].sample(y, 4, torch.Generator().manual_seed(1))), kind
    # a shipped cDDPM trains on from its EMA, not from a fresh denoiser
    cd = weights.load_module(bundle, "psn_cddpm")
    assert all(torch.equal(a, b) for a, b in zip(cd.denoiser.state_dict().values(),
                                                 cd.ema.state_dict().values()))
    assert not torch.equal(cd.denoiser.out[-1].weight, saved["cddpm"].denoiser.out[-1].weight)

    # a bundle exported before: stripped in place, once, and it samples as before
    weights.write_manifest(old, {"category": "toy"})
    man = X.strip_bundle(old)
    assert man["stripped"] == ["psn_cddpm", "psn_cgan"]
    assert X.strip_bundle(old)["stripped"] == []
    mods = weights.load_bundle(old)["modules"]
    assert torch.equal(mods["psn_cgan"].sample(y, 4, torch.Generator().manual_seed(1)),
                       saved["cgan"].sample(y, 4, torch.Generator().manual_seed(1)))

    # what only training reads is left out whole or not at all: part of it missing is corrupt
    t = load_file(str(run / "psn_cgan.safetensors"))
    del t[sorted(k for k in t if k.startswith("discriminator."))[0]]
    bad = tmp_path / "bad"
    bad.mkdir()
    save_file(t, str(bad / "psn_cgan.safetensors"))
    rec = json.loads((run / "psn_cgan.json").read_text())
    rec["sha256"] = weights.sha256_file(bad / "psn_cgan.safetensors")
    (bad / "psn_cgan.json").write_text(json.dumps(rec))
    with pytest.raises(weights.WeightsError, match="missing.*discriminator"):
        weights.load_module(bad, "psn_cgan")


def test_density_weights_favour_the_parts_in_sparse_regions_of_their_label():
    from weights_tools.train_psn import density_weights

    g = torch.Generator().manual_seed(0)
    z = torch.cat([0.5 + 0.01 * torch.randn(5, D, generator=g),   # label 0: a tight cluster...
                   torch.full((1, D), 0.9),                        # ...and one part far off it
                   torch.rand(2, D, generator=g)])                 # label 1: only 2 parts
    labels = np.array([0] * 6 + [1] * 2)
    target = np.array([0, 0, 1, 2, 3, 4, 5, 5, 6, 7, 7])           # pairs, some parts twice
    w = density_weights(z, labels, target, k=2, power=2.0)
    assert w.shape == (len(target),)
    # each label is learned as often as before: its pairs' weights average 1
    assert float(w[:8].mean()) == pytest.approx(1.0) and torch.equal(w[8:], torch.ones(3))
    far = torch.cdist(z[5:6], z[:5]).sort().values[0, 1] ** 2  # by hand: the 2nd nearest
    near = torch.cdist(z[:1], z[1:6]).sort().values[0, 1] ** 2
    assert float(w[6] / w[0]) == pytest.approx(float(far / near), rel=1e-4)
    assert float(w[6]) > 5 * float(w[:6].max()) and torch.equal(w[6], w[7])
    assert torch.allclose(density_weights(z, labels, target, 2, 0.0), torch.ones(len(target)))
    # a power per label: the label it maps to 2 as above, the labels it leaves out alike
    assert torch.equal(density_weights(z, labels, target, 2, {0: 2.0}), w)
    assert torch.equal(density_weights(z, labels, target, 2, {1: 2.0}), torch.ones(len(target)))
    from diverse_parts.engine.models.psn import PSNConfig

    cfg = PSNConfig(density_weight=1.0, density_weight_by_label={"legs": 4})
    assert cfg.density_power("legs") == 4.0 and cfg.density_power("arms") == 1.0
    for bad in ({"legs": -1}, ["legs"], {"legs": "4"}):
        with pytest.raises(ValueError, match="density_weight_by_label"):
            PSNConfig(density_weight_by_label=bad)


def test_pair_weights_decide_which_pairs_a_psn_learns_from():
    # two modes; the pairs of the second weigh nothing, so the model only ever sees the first
    g = torch.Generator().manual_seed(3)
    y = torch.rand(256, D, generator=g)
    centres = 0.2 + 0.6 * torch.rand(2, D, generator=g)
    first = torch.arange(256) % 2 == 0
    z = centres[(~first).long()] + 0.05 * (y - 0.5)

    def share_first(weights):
        m = make_psn("mdn", make_config("mdn", **SMALL["mdn"]))
        fit(m, y, z, 20, 64, 1e-3, seed=0, pair_weights=weights)
        s = m.sample(y[:64], 4, torch.Generator().manual_seed(0)).reshape(-1, D)
        return float((torch.cdist(s, centres).argmin(1) == 0).float().mean())

    assert share_first(first.float()) == 1.0
    assert 0.2 < share_first(None) < 0.8  # unweighted, both modes come back


def test_cddpm_eta_adds_seeded_noise_per_step_and_draws_the_same_distribution():
    """eta 1 (the ancestral step) draws other codes than eta 0 from the same generator, the
    same ones again from the same seed, spread as the data are; 0, the default, is as before."""
    d = 8
    g = torch.Generator().manual_seed(0)
    y = torch.rand(512, d, generator=g)
    z = (0.5 + 0.15 * torch.randn(512, d, generator=g)).clamp(0.05, 0.95)
    small = dict(SMALL["cddpm"], hidden=128, latent_dim=d, cond_dim=d)
    m = make_psn("cddpm", make_config("cddpm", **small))
    m.set_condition_stats(y)
    fit(m, y, z, 30, 64, 2e-3, seed=0)
    y0 = y[:8]
    plain = m.sample(y0, 64, torch.Generator().manual_seed(0))
    m.config.eta = 1.0
    noisy = m.sample(y0, 64, torch.Generator().manual_seed(0))
    assert torch.equal(noisy, m.sample(y0, 64, torch.Generator().manual_seed(0)))
    assert (noisy - plain).abs().mean() > 0.02
    data_sd = float(z.std(0).mean())
    for s in (plain, noisy):
        s = s.reshape(-1, d)
        assert abs(float(s.mean()) - float(z.mean())) < 0.05
        assert 0.7 * data_sd < float(s.std(0).mean()) < 1.3 * data_sd, (float(s.std(0).mean()), data_sd)
    m.config.eta = 0.0
    assert torch.equal(plain, m.sample(y0, 64, torch.Generator().manual_seed(0)))
    for bad in (-0.1, 1.5):
        with pytest.raises(ValueError, match="eta"):
            make_config("cddpm", eta=bad)
