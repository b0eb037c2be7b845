"""The latent prior for initial parts: per-label Gaussian over codes, optionally joint with the
part's placement in its shape."""
import numpy as np
import pytest
import torch

from diverse_parts.engine.models.prior import LatentPrior, PriorConfig


def toy(n=4000, d=6, seed=0):
    """Codes whose first coordinate sets the part's height in the shape (t_z), as a seat's
    shape does not: t_z = 0.3 * (z0 - 0.5) + noise; scale spread lognormal."""
    g = torch.Generator().manual_seed(seed)
    z = 0.5 + 0.1 * torch.randn(n, d, generator=g)
    tz = 0.3 * (z[:, 0] - 0.5) + 0.05 * torch.randn(n, generator=g)
    t = torch.stack([torch.zeros(n), -0.03 + 0.02 * torch.randn(n, generator=g), tz], 1)
    s = torch.exp(np.log(0.4) + 0.1 * torch.randn(n, generator=g))
    return z, torch.zeros(n, dtype=torch.long), s, t


def test_placement_prior_draws_placements_at_their_real_spread():
    z, lab, s, t = toy()
    prior = LatentPrior(PriorConfig(latent_dim=6, num_labels=1, placement=True,
                                    temperature=0.5)).fit(z, lab, s, t)
    zs, labels, (ss, ts) = prior.sample_placed(4000, torch.Generator().manual_seed(1))
    assert zs.shape == (4000, 6) and labels.eq(0).all()
    # the code's noise is tempered (0.5), the placement's own conditional noise is not: the
    # height's spread is sqrt((0.3 * 0.1 * 0.5)^2 + 0.05^2) = 0.0522, not tempered to 0.026
    assert zs[:, 1].std() == pytest.approx(0.05, rel=0.1)
    assert ts[:, 2].std() == pytest.approx(0.0522, rel=0.1)
    assert ss.log().mean() == pytest.approx(np.log(0.4), abs=0.01)
    assert ss.log().std() == pytest.approx(0.1, rel=0.1)
    # and it follows the code: higher z0, higher part
    assert torch.corrcoef(torch.stack([zs[:, 0], ts[:, 2]]))[0, 1] > 0.2


def test_placement_prior_keeps_heights_a_cube_clamp_would_lift():
    """A long, flat part (an airplane's body: s 0.94, centre 0.04 under the middle) sits at
    heights outside the cube of side s, which only its decoded extent rules on: the prior
    draws them as fitted (clamping that cube lifted 73 % of the shipped airplane bodies)."""
    z, lab, _, _ = toy(2000)
    g = torch.Generator().manual_seed(5)
    s = torch.exp(np.log(0.94) + 0.01 * torch.randn(2000, generator=g))
    t = torch.stack([torch.zeros(2000), -0.02 + 0.01 * torch.randn(2000, generator=g),
                     -0.04 + 0.01 * torch.randn(2000, generator=g)], 1)
    prior = LatentPrior(PriorConfig(latent_dim=6, num_labels=1, placement=True)).fit(
        z, lab, s, t)
    _, _, (ss, ts) = prior.sample_placed(4000, torch.Generator().manual_seed(1))
    assert ts[:, 2].mean() == pytest.approx(-0.04, abs=0.002)
    assert ts[:, 2].std() == pytest.approx(0.01, rel=0.1)
    assert (ts[:, 2].abs() > 0.5 - ss / 2).float().mean() > 0.5  # outside the cube, as fitted


def test_code_only_prior_samples_as_before_and_has_no_placement():
    z, lab, s, t = toy(500)
    prior = LatentPrior(PriorConfig(latent_dim=6, num_labels=1)).fit(z, lab)
    a = prior.sample(8, torch.Generator().manual_seed(3))
    b = prior.sample_placed(8, torch.Generator().manual_seed(3))
    assert torch.equal(a[0], b[0]) and b[2] is None
    with pytest.raises(ValueError, match="scale and translation"):
        LatentPrior(PriorConfig(latent_dim=6, num_labels=1, placement=True)).fit(z, lab)


def test_initial_parts_sit_where_the_placement_prior_puts_them(tmp_path):
    """A bundle whose prior models placement places initial parts at the drawn (s, t), not at
    the geometry-only head's regression."""
    import shutil

    from diverse_parts.engine import weights
    from diverse_parts.engine.session import Session

    src = Session("chair").bundle
    b = tmp_path / "chair"
    shutil.copytree(src, b)
    old = weights.load_module(b, "prior")
    d = old.config.latent_dim
    prior = LatentPrior(PriorConfig(latent_dim=d, num_labels=old.config.num_labels,
                                    placement=True))
    g = torch.Generator().manual_seed(0)
    z = (old.mean[0, :d] + 0.02 * torch.randn(200, d, generator=g)).clamp(0, 1)
    t = torch.tensor([0.0, -0.02, 0.21]) + 0.001 * torch.randn(200, 3, generator=g)
    s = torch.full((200,), 0.45)
    prior.fit(z, torch.zeros(200, dtype=torch.long), s, t)
    weights.save_module(b, "prior", prior, prior.config)
    man = weights._read_json(b / weights.MANIFEST)
    man.pop("models"), man.pop("files")
    weights.write_manifest(b, man)
    sess = Session("chair", weights_dir=tmp_path)
    parts = sess.initial_parts(3, seed=0, label="seat")
    for p in parts:
        assert p.scale == pytest.approx(0.45, rel=0.02)
        assert p.translation[2] == pytest.approx(0.21, abs=0.01)


def test_into_shape_box_moves_a_part_the_least_that_puts_it_inside():
    from diverse_parts.engine.pipeline import into_shape_box

    flat = np.array([[-0.5, -0.1, -0.05], [0.5, 0.1, 0.05]])  # a part frame's vertices
    # scale 0.5: x spans 0.5 (fits anywhere within 0.25 of the centre), z spans 0.05
    assert np.allclose(into_shape_box(flat, 0.5, [0.0, 0.3, -0.49]), [0.0, 0.3, -0.475])
    assert np.allclose(into_shape_box(flat, 0.5, [0.4, -0.2, 0.1]), [0.25, -0.2, 0.1])
    assert np.array_equal(into_shape_box(flat, 0.5, [0.1, 0.2, 0.3]), [0.1, 0.2, 0.3])
    wide = flat * np.array([3.0, 1.0, 1.0])  # wider than the box in x: centred there
    assert np.allclose(into_shape_box(wide, 0.5, [0.3, 0.0, 0.0]), [0.0, 0.0, 0.0])


@pytest.mark.parametrize("category", ["airplane", "chair", "guitar"])
def test_initial_parts_lie_in_the_shape_box_at_their_drawn_heights(category):
    """Shipped bundles: every initial part's mesh lies inside the shape box, and it is moved
    only as far as that takes (the translation the prior drew, else the nearest inside)."""
    from diverse_parts.engine.pipeline import into_shape_box
    from diverse_parts.engine.session import Session

    se = Session(category)
    lab = se.labels[0]
    _, _, (s, t) = se.prior.sample_placed(6, torch.Generator().manual_seed(2),
                                          se.labels.index(lab))
    parts = se.initial_parts(6, seed=2, label=lab)
    for p, si, ti in zip(parts, s, t):
        assert p.scale == pytest.approx(float(si))
        assert p.verts.min() >= -0.5 - 1e-9 and p.verts.max() <= 0.5 + 1e-9
        q = (p.verts - p.translation) / p.scale  # the part's own frame
        assert np.allclose(p.translation, into_shape_box(q, p.scale, ti.double().numpy()))


def two_families(n=2000, d=6, seed=0):
    """Codes of two families of one label (round and square seats, say): clusters at 0.3 and
    0.7 on every coordinate, spread 0.03 within each."""
    g = torch.Generator().manual_seed(seed)
    fam = torch.randint(2, (n,), generator=g)
    z = 0.3 + 0.4 * fam[:, None].float() + 0.03 * torch.randn(n, d, generator=g)
    return z, torch.zeros(n, dtype=torch.long)


def test_mixture_prior_draws_near_real_families_at_their_full_spread():
    """One Gaussian fitted to two families draws most codes between them at temperature 1 (and
    too few far out at a lower one); the tied mixture draws them inside the families, with the
    data's spread."""
    z, lab = two_families()
    gen = lambda: torch.Generator().manual_seed(1)  # noqa: E731

    def off_family(x):  # share of draws farther than 4 within-family SDs from both centres
        d = torch.minimum((x - 0.3).norm(dim=1), (x - 0.7).norm(dim=1)) / (0.03 * 6 ** 0.5)
        return float((d > 2.0).float().mean())

    one = LatentPrior(PriorConfig(latent_dim=6, num_labels=1, temperature=1.0)).fit(z, lab)
    mix = LatentPrior(PriorConfig(latent_dim=6, num_labels=1, temperature=1.0,
                                  components=4)).fit(z, lab)
    a, b = one.sample(4000, gen())[0], mix.sample(4000, gen())[0]
    assert off_family(a) > 0.5
    assert off_family(b) < 0.05
    # the mixture keeps the data's total spread (between + within the families)
    assert b.std(0).mean() == pytest.approx(z.std(0).mean(), rel=0.05)
    # and both families at their frequency
    assert float((b[:, 0] > 0.5).float().mean()) == pytest.approx(
        float((z[:, 0] > 0.5).float().mean()), abs=0.03)


def test_mixture_prior_round_trips_through_a_bundle_file(tmp_path):
    """The centres are buffers: saved and loaded with the prior (safetensors, half precision),
    so a loaded mixture draws what the fitted one drew, to the stored precision."""
    from diverse_parts.engine import weights

    z, lab = two_families(300)
    cfg = PriorConfig(latent_dim=6, num_labels=2, temperature=1.0, components=8)
    prior = LatentPrior(cfg).fit(z, lab)  # label 1 has no rows: weight 0, never drawn
    weights.save_module(tmp_path, "prior", prior, prior.config)
    back = weights.load_module(tmp_path, "prior")
    assert back.config.components == 8
    a = prior.sample(16, torch.Generator().manual_seed(5))[0]
    b = back.sample(16, torch.Generator().manual_seed(5))[0]
    assert torch.allclose(a, b, atol=2e-3)
    # more centres than rows: the extra ones carry no weight
    few = LatentPrior(PriorConfig(latent_dim=6, num_labels=1, components=8)).fit(
        z[:3], lab[:3])
    assert int((few.centre_weight[0] > 0).sum()) <= 3
    assert float(few.centre_weight[0].sum()) == pytest.approx(1.0)


def test_prior_stage_fits_the_mixture_on_a_run(tmp_path):
    """``train_prior`` on a run (its PCN encoder) and a dataset writes a prior with the mixture
    recipe, which draws codes and placements in range for every label of the data."""
    import shutil

    procedural = pytest.importorskip("weights_tools.procedural")
    from diverse_parts.engine import weights
    from diverse_parts.engine.session import Session
    from weights_tools.dataset import load_dataset, preprocess
    from weights_tools.train_prior import MIXTURE_COMPONENTS, train_prior

    data = tmp_path / "data"
    preprocess(procedural.generate_many("chair", 10, seed=0), "chair", data, samples=256,
               progress=False)
    ds = load_dataset(data)
    (tmp_path / "run" / "weights").mkdir(parents=True)
    for f in ("pcn.json", "pcn.safetensors"):  # the shipped encoder
        shutil.copy(Session("chair").bundle / f, tmp_path / "run" / "weights" / f)
    res = train_prior(tmp_path / "run", ds, components=MIXTURE_COMPONENTS)
    assert res["prior_components"] == MIXTURE_COMPONENTS and res["prior_temperature"] == 1.0
    prior = weights.load_module(tmp_path / "run" / "weights", "prior")
    assert prior.config.components == MIXTURE_COMPONENTS and prior.config.placement
    present = sorted(set(np.asarray(ds.label)[np.asarray(ds.split_parts("train"))].tolist()))
    for lab in present:
        z, labels, (s, t) = prior.sample_placed(32, torch.Generator().manual_seed(lab), lab)
        assert labels.eq(lab).all() and ((z >= 0) & (z <= 1)).all()
        # the box is the initial part's to keep (Session.initial_parts); centres stay inside
        assert ((s >= 0.02) & (s <= 1)).all() and (t.abs() < 0.5).all()
    # the default, one Gaussian: the tempered draw the chair bundle uses
    one = train_prior(tmp_path / "run", ds)
    assert one["prior_temperature"] == 0.8
    cfg = weights.load_module(tmp_path / "run" / "weights", "prior").config
    assert cfg.components == 1 and cfg.temperature == 0.8
    # a kernel prior (train --prior-rows 400 --prior-bandwidth 0): draws are the training
    # split's own codes, with their placements
    kernel = train_prior(tmp_path / "run", ds, rows=400, bandwidth=0.0)
    assert (kernel["prior_rows"], kernel["prior_bandwidth"]) == (400, 0.0)
    prior = weights.load_module(tmp_path / "run" / "weights", "prior")
    z, labels, (s, t) = prior.sample_placed(16, torch.Generator().manual_seed(0), present[0])
    parts = np.asarray(ds.split_parts("train"))
    own = parts[np.asarray(ds.label)[parts] == present[0]]
    real = np.c_[np.log(np.asarray(ds.scale)[own]), np.asarray(ds.translation)[own]]
    drawn = np.c_[np.log(s.numpy()), t.numpy()]
    assert np.abs(drawn[:, None] - real[None]).max(2).min(1).max() < 2e-3


def test_a_refitted_prior_joins_a_shipped_bundle(tmp_path):
    """``export --unpack``, a new prior in the run, ``export --add prior``: the bundle loads with
    the new prior, every other file is as it was, and the manifest's training total stays the
    sum of its stages with the prior's new time."""
    import json
    import shutil

    from diverse_parts.engine import weights
    from diverse_parts.engine.session import Session
    from weights_tools import export

    bundle = tmp_path / "guitar"
    shutil.copytree(Session("guitar").bundle, bundle)
    before = json.loads((bundle / weights.MANIFEST).read_text())
    run = tmp_path / "run"
    export.unpack(bundle, run)
    old = weights.load_module(run / "weights", "prior")
    z, lab = two_families(200, d=old.config.latent_dim)
    t = torch.zeros(200, 3)
    prior = LatentPrior(PriorConfig(latent_dim=old.config.latent_dim,
                                    num_labels=old.config.num_labels, placement=True,
                                    temperature=1.0, components=4)
                        ).fit(z, lab, torch.full((200,), 0.4), t)
    weights.save_module(run / "weights", "prior", prior, prior.config)
    times = json.loads((run / "timings.json").read_text())
    times["prior"] = 123.0
    (run / "timings.json").write_text(json.dumps(times))
    man = export.add_to_bundle(run, bundle, "prior", "prior")
    changed = {f for f in man["files"] if man["files"][f] != before["files"].get(f)}
    assert changed == {"prior.json", "prior.safetensors"}
    ts = man["training_seconds"]
    assert ts["prior"] == 123.0
    assert ts["total"] == pytest.approx(sum(v for k, v in ts.items() if k != "total"), abs=0.01)
    assert weights.load_bundle(bundle)["modules"]["prior"].config.components == 4
    # trained on the bundle's own data: no provenance note; on a regenerated dataset (another
    # hash), the manifest says which data that model came from
    others = before["dataset"].get("models_from", {})  # the shipped bundle's own records
    assert "prior" not in others
    assert man["dataset"].get("models_from", {}) == others
    (run / "dataset.json").write_text(json.dumps({"hash": "f" * 64}))
    man = export.add_to_bundle(run, bundle, "prior", "prior")
    assert man["dataset"]["models_from"] == {**others,
                                             "prior": {"hash": "f" * 64, "stage": "prior"}}
    assert man["dataset_hash"] == before["dataset_hash"]
    (run / "dataset.json").write_text(json.dumps({"hash": before["dataset_hash"]}))
    assert export.add_to_bundle(run, bundle, "prior", "prior")["dataset"]["models_from"] == others
    # a reconstruction stage's figures are the pcn's, re-measured: they join with its time
    metrics = json.loads((run / "metrics.json").read_text())
    (run / "timings.json").write_text(json.dumps({**times, "reconstruction": 45.0}))
    (run / "metrics.json").write_text(json.dumps(
        {**metrics, "pcn": {"pcn_iou": 0.5, "placed_iou": 0.4, "placed_iou_gt_placement": 0.7}}))
    assert "placed_iou_voxel" in before["metrics"]  # re-measured by the evaluation
    # as ``evaluate --update-manifest`` leaves it: these keys are the evaluation's
    info = {k: v for k, v in json.loads((bundle / weights.MANIFEST).read_text()).items()
            if k not in ("models", "files")}
    info["metrics"] = {**info["metrics"], "placed_iou": 0.69, "placed_iou_gt_placement": 0.85}
    info["metrics_remeasured"] = {"command": "evaluate", "keys": [
        "pcn_iou", "decoder_iou", "placed_iou", "placed_iou_voxel", "placement_scale_error"]}
    weights.write_manifest(bundle, info)
    man = export.add_to_bundle(run, bundle, "pcn", "reconstruction")
    assert man["metrics"]["pcn_iou"] == 0.5 and man["training_seconds"]["reconstruction"] == 45.0
    # training's placed IoU is the reconstruction's: the manifest's voxel figure; the mesh
    # figures of the old pcn are dropped, and no longer listed as the evaluation's
    m = man["metrics"]
    assert m["placed_iou_voxel"] == 0.4 and m["placed_iou_gt_placement_voxel"] == 0.7
    assert "placed_iou" not in m and "placed_iou_gt_placement" not in m
    replaced = {"pcn_iou", "placed_iou", "placed_iou_gt_placement", "placed_iou_voxel",
                "placed_iou_gt_placement_voxel"}
    assert man["metrics_remeasured"]["keys"] == ["decoder_iou", "placement_scale_error"]
    assert not replaced & set(man["metrics_remeasured"]["keys"])


def test_bank_pull_moves_drawn_codes_to_real_ones_and_draws_the_placement_given_them():
    """``bank_pull`` a moves each drawn code the share a of the way to the nearest real code
    (here one real part, z0 = 0.8, which the toy's height follows: t_z = 0.3 (z0 - 0.5)). The
    placement is then drawn given the moved code, so at a = 1 every height centres on the real
    part's 0.09 with the conditional spread 0.05; without a pull, or without a bank, the draws
    are exactly the unpulled ones."""
    z, lab, s, t = toy()
    real = torch.full((6,), 0.5)
    real[0] = 0.8
    nearest = lambda codes, labels: real.expand(len(codes), 6)  # noqa: E731
    gen = lambda: torch.Generator().manual_seed(2)  # noqa: E731
    fitted = LatentPrior(PriorConfig(latent_dim=6, num_labels=1, placement=True)).fit(z, lab, s, t)
    raw, _, (_, t_raw) = fitted.sample_placed(4000, gen())
    for share in (0.5, 1.0):
        prior = LatentPrior(PriorConfig(latent_dim=6, num_labels=1, placement=True,
                                        bank_pull=share)).fit(z, lab, s, t)
        pulled, _, (_, t_pulled) = prior.sample_placed(4000, gen(), nearest=nearest)
        assert torch.allclose(pulled, raw + share * (real - raw), atol=1e-4)
        expected = 0.3 * (raw[:, 0] + share * (0.8 - raw[:, 0]) - 0.5)
        assert (t_pulled[:, 2] - expected).mean() == pytest.approx(0.0, abs=0.005)
        assert (t_pulled[:, 2] - expected).std() == pytest.approx(0.05, rel=0.1)
        assert torch.equal(prior.sample_placed(4000, gen())[0], raw)  # no bank: as drawn
    assert t_pulled[:, 2].mean() == pytest.approx(0.09, abs=0.005)
    assert t_raw[:, 2].std() > 1.1 * t_pulled[:, 2].std()
    for bad in (-0.1, 1.5, True, "0.5"):
        with pytest.raises(ValueError, match="bank_pull must be a share"):
            PriorConfig(bank_pull=bad)


def test_kernel_prior_draws_real_rows_and_their_placements_with_the_bandwidths_noise(tmp_path):
    """``rows``: each label's draws start from one of its training rows, every row alike. At
    bandwidth 0 a draw is a training part's own code and placement; at h, the noise around it
    is h times the within-cluster spread (of ``components`` clusters). A label with more rows
    keeps a seeded subset of ``rows``; the rows are saved and loaded with the prior."""
    from diverse_parts.engine import weights

    z, lab, s, t = toy(600)
    rows = torch.cat([z, s[:, None].log(), t], 1)
    exact = LatentPrior(PriorConfig(latent_dim=6, num_labels=1, placement=True, rows=600,
                                    temperature=0.3)).fit(z, lab, s, t)
    code, _, (ss, ts) = exact.sample_placed(3000, torch.Generator().manual_seed(4))
    drawn = torch.cat([code, ss[:, None].log(), ts], 1)
    d = torch.cdist(drawn.double(), rows.double())
    # each draw is a row, code and placement together (codes kept to 1/255)
    assert d.min(1).values.max() < 0.5 / 255 * 6 ** 0.5
    hits = torch.bincount(d.argmin(1), minlength=600)
    assert (hits > 0).float().mean() > 0.98 and hits.max() < 20  # every row alike
    # a bandwidth: noise around the row at h times the label's spread, on every dimension
    wide = LatentPrior(PriorConfig(latent_dim=6, num_labels=1, placement=True, rows=600,
                                   bandwidth=0.5)).fit(z, lab, s, t)
    code, _, (ss, ts) = wide.sample_placed(3000, torch.Generator().manual_seed(4))
    dev = torch.cat([code, ss[:, None].log(), ts], 1) - rows[d.argmin(1)]
    assert dev[:, 1].std() == pytest.approx(0.5 * 0.1, rel=0.1)        # a code coordinate
    assert dev[:, 6].std() == pytest.approx(0.5 * 0.1, rel=0.15)       # log s
    # fewer rows kept than the label has: a seeded subset, the same on every fit
    few = [LatentPrior(PriorConfig(latent_dim=6, num_labels=1, placement=True, rows=50)).fit(
        z, lab, s, t) for _ in range(2)]
    assert torch.equal(few[0].row_codes, few[1].row_codes) and few[0].row_codes.shape[1] == 50
    code = few[0].sample(500, torch.Generator().manual_seed(1))[0]
    assert len(torch.unique(code, dim=0)) <= 50
    weights.save_module(tmp_path, "prior", wide, wide.config)
    back = weights.load_module(tmp_path, "prior")
    assert back.config.rows == 600 and back.config.bandwidth == 0.5
    assert torch.allclose(back.sample(64, torch.Generator().manual_seed(2))[0],
                          wide.sample(64, torch.Generator().manual_seed(2))[0], atol=2e-3)
    for bad in ({"rows": -1}, {"rows": 2.5}, {"bandwidth": -0.1}, {"rows": True}):
        with pytest.raises(ValueError, match="non-negative"):
            PriorConfig(**bad)
