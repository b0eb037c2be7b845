"""Smoke tests of the evaluation pieces on a tiny box-chair dataset (seconds, no weights);
with shipped chair weights and data, a 3-shape run of the CLI."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from diverse_parts.engine.models.pcn import PartAutoencoder
from tests.meshes import cube
from weights_tools import baselines as B
from weights_tools import eval_report as R
from weights_tools import evaluate as E
from weights_tools import metrics as M
from weights_tools.dataset import load_dataset, preprocess
from weights_tools.shapes import Part, Shape

ROOT = Path(__file__).resolve().parents[1]


def box(lo, hi):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    v, f = cube(size=1.0)
    return (v + 0.5) * (hi - lo) + lo, f


def chair(i: int) -> Shape:
    w, h = 0.4 + 0.04 * i, 1.2 + 0.05 * (i % 3)
    parts = [Part("seat", *box((-w, -0.5, 0.4), (w, 0.5, 0.6))),
             Part("back", *box((-w, 0.3, 0.6), (w, 0.5, h))),
             Part("legs", *box((-w, -0.5, 0.0), (w, 0.5, 0.4)))]
    if i % 2:
        parts.append(Part("arms", *box((-w, -0.4, 0.6), (-w + 0.15, 0.2, 0.9))))
    return Shape(f"box_{i}", "chair", parts)


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    d = tmp_path_factory.mktemp("evalds")
    preprocess([chair(i) for i in range(10)], "chair", d, samples=256, seed=1, progress=False)
    return load_dataset(d)


@pytest.fixture(scope="module")
def bank(ds):
    return E.build_bank(ds, n_pairs=20)


def placed_parts(ds, parts):
    out = []
    for p in parts:
        v, f = ds.part_mesh(p)
        out.append(E.Placed(np.asarray(v, np.float64), f, ds.label_name(p), float(ds.scale[p]),
                            np.asarray(ds.translation[p], np.float64)))
    return out


def test_initial_part_is_first_label(ds):
    for s in range(len(ds)):
        assert ds.label_name(E.initial_part(ds, s)) == "seat"


def test_any_initial_part_is_one_of_the_shapes_drawn_per_round(ds):
    """``--initial-part any``: a part of the shape itself, the same for the same round, and
    over the rounds every label (the paper's figure starts from arms, legs, wings, a neck)."""
    picks = [E.initial_part(ds, 1, "any", rank) for rank in range(40)]
    assert set(picks) == {int(p) for p in ds.parts_of_shape(1)}  # shape 1 has arms: 4 parts
    assert picks == [E.initial_part(ds, 1, "any", rank) for rank in range(40)]
    with pytest.raises(ValueError, match="unknown initial part mode"):
        E.initial_part(ds, 1, "random")


def test_round_of_true_parts(ds, bank):
    s = int(ds.test_shapes[0])
    seat = E.initial_part(ds, s)
    others = [p for p in ds.parts_of_shape(s) if p != seat]
    r = E.score_round(placed_parts(ds, others), ds.placed_grids(seat), bank, seed=0)
    assert r["empty"] == 0 and r["ed"] > 0 and r["cd"] > 0 and r["emd"] > 0
    assert r["sd"] == len(others)          # true parts carry distinct labels
    assert r["pq"] == len(others)          # true parts touch the seat, barely overlap it
    assert r["vq"] == len(others)          # a real test part is its own nearest real part
    assert r["pq_detached"] == r["pq_overlap"] == r["pq_outside"] == 0


def test_pq_failures_name_the_rule_broken(ds, bank):
    """A back shrunk about its centre (so it floats above the seat) fails only "touching"; a
    copy of the seat only the overlap rule; a back lifted past the shape box is "outside" (and
    no longer touches)."""
    s = int(ds.test_shapes[0])
    seat = E.initial_part(ds, s)
    back = [p for p in ds.parts_of_shape(s) if ds.label_name(p) == "back"][0]
    q = placed_parts(ds, [back])[0]
    shrunk = E.Placed(q.t + 0.5 * (q.verts - q.t), q.faces, q.label, 0.5 * q.s, q.t)
    lifted = E.Placed(q.verts + [0, 0, 0.3], q.faces, q.label, q.s, q.t + [0, 0, 0.3])
    asm = ds.placed_grids(seat)
    r = E.score_round([q, shrunk], asm, bank, seed=0)
    assert r["pq"] == 1 and r["pq_detached"] == 1 and r["pq_overlap"] == r["pq_outside"] == 0
    r = E.score_round([q, lifted], asm, bank, seed=0)
    assert r["pq"] == 1 and r["pq_outside"] == 1 and r["pq_detached"] == 1
    r = E.score_round(placed_parts(ds, [back, seat]), asm, bank, seed=0)
    assert r["pq"] == 1 and r["pq_overlap"] == 1 and r["pq_detached"] == 0


def test_identical_suggestions_are_not_diverse(ds, bank):
    s = int(ds.test_shapes[0])
    seat = E.initial_part(ds, s)
    back = [p for p in ds.parts_of_shape(s) if ds.label_name(p) == "back"][0]
    r = E.score_round(placed_parts(ds, [back] * 3), ds.placed_grids(seat), bank, seed=0)
    assert r["ed"] == 0 and r["cd"] == pytest.approx(0, abs=1e-12) and r["vd"] == 0
    assert r["sd"] == 1
    summary = E.summarise_rounds([r, {"empty": 4, "error": "x"}], 4)
    assert summary["failed_rounds"] == 1 and summary["sd"] == 0.5


def test_retrieval_synthesis_and_training_set_scores(ds):
    torch.manual_seed(0)
    retr = B.Retrieval(ds, PartAutoencoder().eval())
    got = retr.query(ds.placed_grids(E.initial_part(ds, int(ds.test_shapes[0]))), 3,
                     exclude_labels={"seat"})
    assert len(got) == 3 and all(g.label != "seat" for g in got)
    parts = retr.synthesize(3, seed=0)
    assert len(parts) == 3 and len({ds.label_name(p) for p in parts}) == 3
    ctx = E.synth_context(ds, ds.test_shapes)
    gen = E.synth_retrieval(retr, ds, ds.test_shapes)
    res = E.score_synthesis(gen, ctx)
    assert 0 <= res["cov_pct"] <= 100 and res["mmd_e3"] >= 0 and 0 <= res["nna_pct"] <= 100
    same = E.score_synthesis(ctx.test, ctx)   # the test set against itself
    assert same["cov_pct"] == 100 and same["mmd_e3"] == pytest.approx(0, abs=1e-9)


SMALL_AE = B.ShapeAEConfig(channels=(4, 8, 16, 16), latent_dim=8, noise_dim=16, gan_hidden=64)
SMALL_BUDGET = B.ShapeAEBudget(epochs=6, gan_steps=60)


@pytest.fixture(scope="module")
def shape_ae(ds):
    return B.train_shape_ae(ds, SMALL_BUDGET, cfg=SMALL_AE, log=lambda m: None)


def test_keep_spread_keeps_one_of_each_near_duplicate_and_failures_only_when_short():
    rng = np.random.default_rng(0)
    cloud = rng.random((E.SURFACE_POINTS, 3)) - 0.5
    forms = [cloud, cloud * [1, 0.2, 0.2], cloud * [0.2, 1, 1]]  # a cube, a bar, a slab

    def grown(g: int, k: int) -> E.Synthesized:  # the k-th near-copy of form g
        return E.Synthesized(forms[g] + 1e-4 * k, [], codes=(("f", np.float32(g)),))

    pool = [grown(0, 0), None, grown(0, 1), grown(1, 0), grown(2, 0), grown(1, 1), grown(2, 1)]
    kept = E.keep_spread(pool, 3)
    assert sorted(int(x.codes[0][1]) for x in kept) == [0, 1, 2]
    where = [next(i for i, y in enumerate(pool) if y is x) for x in kept]
    assert where == sorted(where)                         # in the pool's order
    assert all(x is y for x, y in zip(E.keep_spread(pool[:3], 3), pool[:3]))  # no larger: as is
    a, b = grown(0, 0), grown(1, 0)
    short = E.keep_spread([None, a, None, b], 3)          # 2 grown of 4: both, and one None
    assert short[0] is a and short[1] is b and short[2] is None
    # a shape with a part off or unlike any real one is kept only where too few are whole
    broken = E.Synthesized(forms[0] * 3, ["legs"], codes=(("f", np.float32(9)),))
    unreal = E.Synthesized(forms[1] * 3, [], unlike=("back",), codes=(("f", np.float32(8)),))
    assert not any(x is broken or x is unreal for x in E.keep_spread(pool + [broken, unreal], 3))
    assert sum(x is broken for x in E.keep_spread([a, broken, None, b], 3)) == 1
    # the failed ones of the pool are counted, though the spread needs none to stand in
    assert E.pool_failures(pool, 3) == {"pool_failed": 1, "pool_grown": 7}
    assert E.pool_failures([None, a, None, b], 3) == {"pool_failed": 2, "pool_grown": 4}
    assert E.stack_synthesized(short)[1] == 1             # failed: the one shape short
    assert E.pool_failures(pool[:3], 3) == {}             # no pool: nothing to add
    pts = np.stack([x.points for x in pool if x is not None])
    assert sorted(E.keep_spread_points(pts, 3)[:, 0, 1].round(3)) == sorted(
        np.stack(forms)[:, 0, 1].round(3))


def test_pending_plays_and_times_its_rounds_once():
    """A second ``result()`` (the pooled synthesis reads the grown set twice) neither plays
    the rounds again nor counts their worker time twice."""
    from concurrent.futures import Future

    calls = []

    def local():
        calls.append(1)
        return ["a", "b"], 2.5

    p = E.Pending([], [], 2, local=local)
    first = p.result()
    assert p.result() is first and calls == [1] and p.seconds == 2.5
    f0, f1 = Future(), Future()
    f0.set_result((["x"], 1.0))
    f1.set_result((["y"], 3.0))
    q = E.Pending([[1], [0]], [f0, f1], 2)
    assert q.result() == ["y", "x"] and q.result() == ["y", "x"] and q.seconds == 4.0


def test_parts_off_counts_shapes_and_labels_left_off():
    """A part more than a voxel away, or with a piece touching nothing, is off; failed
    syntheses are neither counted nor in the denominator; regrown shapes are counted."""
    from diverse_parts.engine.contact import left_off

    assert not left_off(1.0, 0)
    assert left_off(1.5, 0)
    assert left_off(0.0, 2)
    pts = np.zeros((E.SURFACE_POINTS, 3))
    sets = [E.Synthesized(pts, ["legs"], 2), None, E.Synthesized(pts, [], 1, ("arms",)),
            E.Synthesized(pts, ["legs", "back"], 0, ("arms", "back"))]
    assert E.parts_off(sets) == {"shapes": 2, "of": 3, "by_label": {"back": 1, "legs": 2},
                                 "regrown": 2, "unlike_shapes": 2,
                                 "unlike_by_label": {"arms": 2, "back": 1}}
    gen, failed = E.stack_synthesized(sets)
    assert gen.shape == (3, E.SURFACE_POINTS, 3) and failed == 1


def test_shape_ae_baseline_roundtrip(ds, shape_ae, tmp_path):
    model, info = shape_ae
    assert (info["epochs"], info["gan_steps"]) == (6, 60) and info["budget"] == {
        "epochs": 6, "gan_steps": 60}
    assert info["gan_critic_steps"] == info["gan_n_critic"] * info["gan_steps"]
    assert info["ae_seconds"] > 0 and info["gan_seconds"] > 0
    assert "WGAN-GP" in info["latent_model"] and "gaussian" not in info["latent_model"].lower()
    assert not any(k.startswith("latent_") for k in model.state_dict())   # no Gaussian left
    B.save_baseline(tmp_path, "shape_ae", model, SMALL_AE, info)
    loaded, extra = B.load_shape_ae(tmp_path)
    assert extra["gan_steps"] == info["gan_steps"]
    for k, v in model.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k])
    assert any(k.startswith("gan.generator.") for k in loaded.state_dict())
    z = model.sample(5, torch.Generator().manual_seed(7))
    assert torch.equal(z, loaded.sample(5, torch.Generator().manual_seed(7)))
    assert torch.equal(z, model.sample(5, torch.Generator().manual_seed(7)))
    assert not torch.equal(z, loaded.sample(5, torch.Generator().manual_seed(8)))
    meshes, empty = B.sample_shape_meshes(loaded, 2, seed=0, max_tries=1)
    again, _ = B.sample_shape_meshes(model, 2, seed=0, max_tries=1)
    assert len(meshes) >= 1 and len(meshes) + empty == 2
    assert all(len(v) and len(f) for v, f in meshes)
    assert all(np.array_equal(a[0], b[0]) for a, b in zip(meshes, again))


def test_shape_ae_rejects_a_gaussian_era_cache(shape_ae, tmp_path):
    """A cache written before the latent GAN (Gaussian buffers, no gan.*) is a WeightsError,
    on which evaluate retrains the baseline rather than crashing."""
    from safetensors.torch import save_file

    from diverse_parts.engine.weights import WeightsError, sha256_file

    model, info = shape_ae
    B.save_baseline(tmp_path, "shape_ae", model, SMALL_AE, info)
    old = {k: v for k, v in model.state_dict().items() if not k.startswith("gan.")}
    st = tmp_path / "shape_ae.safetensors"
    save_file(old | {"latent_mean": torch.zeros(8), "latent_chol": torch.eye(8)}, str(st))
    rec = json.loads((tmp_path / "shape_ae.json").read_text())
    (tmp_path / "shape_ae.json").write_text(json.dumps(rec | {"sha256": sha256_file(st)}))
    with pytest.raises(WeightsError, match="retrain"):
        B.load_shape_ae(tmp_path)


def latent_chamfer(gan, z, n=256, seed=5):
    """Both-ways mean nearest-neighbour distance between ``n`` generated latents and ``z``, in
    the GAN's normalised latent space."""
    d = torch.cdist(gan.normalise(gan.sample(n, torch.Generator().manual_seed(seed))),
                    gan.normalise(z))
    return float(d.min(1).values.mean() + d.min(0).values.mean())


def test_latent_gan_moves_toward_training_latents():
    # Seeded latents (three clusters in the AE's (0, 1) range), not a trained AE's.
    g0 = torch.Generator().manual_seed(3)
    centres = torch.rand(3, SMALL_AE.latent_dim, generator=g0) * 0.6 + 0.2
    z = (centres[torch.arange(240) % 3]
         + 0.03 * torch.randn(240, SMALL_AE.latent_dim, generator=g0)).clamp(0, 1)
    torch.manual_seed(0)
    gan = B.LatentGAN(SMALL_AE.latent_dim, SMALL_AE.noise_dim, SMALL_AE.gan_hidden)
    gan.set_range(z)
    before = latent_chamfer(gan, z)
    info = B.train_latent_gan(gan, z, 100, seed=0, log=lambda m: None)
    after = latent_chamfer(gan, z)
    assert info["gan_steps"] == 100 and info["gan_critic_steps"] == 500
    assert after < 0.8 * before, (before, after)
    assert info["gan_critic_loss_last"] < info["gan_critic_loss_first"] - 1.0
    g = gan.sample(1000, torch.Generator().manual_seed(0))    # tanh keeps it in the range
    assert ((g - gan.center).abs() <= gan.halfwidth + 1e-5).all()


def test_seed_spread_is_the_mean_and_sample_sd_of_each_figure():
    runs = [{"cov_pct": c, "mmd_e3": 1.0, "jsd_e2": 2.0 * c, "nna_pct": 50.0}
            for c in (52.0, 55.0, 58.0)]
    s = E.seed_spread(runs)
    assert s["offsets"] == [0, E.SEED_STRIDE, 2 * E.SEED_STRIDE]
    assert s["cov_pct"]["values"] == [52.0, 55.0, 58.0]
    assert s["cov_pct"]["mean"] == pytest.approx(55.0) and s["cov_pct"]["sd"] == pytest.approx(3.0)
    assert s["mmd_e3"]["sd"] == 0.0 and s["jsd_e2"]["mean"] == pytest.approx(110.0)
    assert E.seed_spread(runs[:1])["cov_pct"]["sd"] == 0.0


def _one_point_sets(xs) -> np.ndarray:
    return np.array([[[x, 0.0, 0.0]] for x in xs])


def test_reference_draws_of_the_reference_itself_cover_it_all():
    ref = _one_point_sets([0.0, 1.0, 2.0])
    d = E.reference_draws(ref, ref, n=3, draws=20, target_cov=100.0)
    assert d["cov_pct"]["mean"] == pytest.approx(100.0) and d["cov_pct"]["sd"] == 0.0
    assert d["mmd_e3"]["mean"] == 0.0 and d["jsd_e2"]["mean"] == pytest.approx(0.0, abs=1e-12)
    assert d["share_cov_at_target"] == 1.0 and (d["n"], d["pool"]) == (3, 3)


def test_reference_draws_of_a_shifted_pool_measure_the_shift():
    ref = _one_point_sets([0.0, 1.0, 2.0])
    # each pooled point 0.1 from one reference point: CD (squared, both ways) 2 * 0.01
    pool = _one_point_sets([0.1, 1.1, 2.1, 0.1, 1.1, 2.1])
    d = E.reference_draws(pool, ref, n=3, draws=200, seed=0, target_cov=100.0)
    # a draw covers the references it holds a copy of: 1, 2 or 3 of them
    assert 100 / 3 - 1e-6 <= d["cov_pct"]["p5"] <= d["cov_pct"]["mean"] <= 100.0
    assert 0 < d["share_cov_at_target"] < 1 and d["cov_pct"]["sd"] > 0
    # a draw holding all three has MMD 0.02 (x 10^3: 20); one missing a reference, more
    assert d["mmd_e3"]["p5"] == pytest.approx(20.0) and d["mmd_e3"]["mean"] > 20.0


def test_merge_seeds_refuses_another_dataset_or_engine():
    row = {"cov_pct": 50.0, "mmd_e3": 1.0, "jsd_e2": 2.0, "nna_pct": 60.0}
    full = {"category": "chair", "weights": "w", "dataset_hash": "h",
            "synthesis": {"cimle": dict(row), "cgan": dict(row)}}
    seeds = {"category": "chair", "weights": "w", "dataset_hash": "h",
             "synthesis": {"cimle": {**row, "seeds": {"offsets": [0, 1000]}},
                           "training_set": {"draws": {"n": 100}}}}
    m = E.merge_seeds(full, seeds, "cmd")
    assert m["synthesis"]["cimle"]["seeds"] == {"offsets": [0, 1000]}
    assert m["synthesis"]["training_set"]["draws"] == {"n": 100}
    assert m["seeds_commands"] == {"cimle": "cmd"}
    # a later run of another PSN adds its spread and its command; cIMLE keeps its own
    m2 = E.merge_seeds(m, {**seeds, "synthesis": {"cgan": {**row, "seeds": {"offsets": [0]}}}},
                       "cmd2")
    assert m2["seeds_commands"] == {"cimle": "cmd", "cgan": "cmd2"}
    assert m2["synthesis"]["cimle"]["seeds"] == {"offsets": [0, 1000]}
    # a JSON from before per-PSN merges names one command for every PSN with a spread
    old = {**m, "seeds_command": "old"}
    del old["seeds_commands"]
    m3 = E.merge_seeds(old, {**seeds, "synthesis": {"cgan": {**row, "seeds": {}}}}, "cmd3")
    assert m3["seeds_commands"] == {"cimle": "old", "cgan": "cmd3"} and "seeds_command" not in m3
    assert "seeds" not in full["synthesis"]["cimle"]  # the input is left as it was
    with pytest.raises(ValueError, match="dataset_hash"):
        E.merge_seeds({**full, "dataset_hash": "other"}, seeds, "cmd")
    moved = {**seeds, "synthesis": {"cimle": {**row, "cov_pct": 49.0, "seeds": {}}}}
    with pytest.raises(ValueError, match="re-run the full evaluation"):
        E.merge_seeds(full, moved, "cmd")


def test_run_time_gives_the_tables_and_the_model_metrics_apart():
    t = {"total": 1563.0, "models": 467.0, "diversity_cimle": 72.0}
    line = R.run_time(t, workers=2)
    assert line.startswith("Evaluation time 26.1 min") and "2 processes" in line
    assert "18.3 min for the paper's tables" in line and "7.8 min for the model metrics" in line
    # baseline training is not the evaluation's own time
    line = R.run_time({**t, "total": 1563.0 + 360.0, "baseline_training": 360.0})
    assert "Evaluation time 26.1 min" in line and "Plus 6.0 min training" in line
    assert "model metrics" not in R.run_time({"total": 60.0})
    # the 20-minute target reads the same share, for runs of all three table sections
    r = {"n": 100, "diversity": {}, "synthesis": {}, "placement": {}, "timings_s": t}
    assert "tables of one category in <= 20 min on" in R.check_targets(r)[-1]
    assert R.check_targets(r)[-1].endswith(": met (18.3 min for 100 items per section)")
    r["timings_s"] = {**t, "total": 1563.0 + 200.0}
    assert ": MISSED (21.6 min" in R.check_targets(r)[-1]
    del r["placement"]  # a seeds run, say: no time verdict
    assert "tables of one" not in "\n".join(R.check_targets(r))


def test_verdict_pass_chance_is_a_half_at_the_bar_and_firmer_with_margin_and_sets():
    chance = R.verdict_pass_chance
    assert chance(55.0, 3.0, 5) == pytest.approx(0.5)
    assert chance(54.0, 3.0, 5) < 0.5 < chance(56.0, 3.0, 5)
    # one set's sd 3, five sets: the mean's sd is 3 / sqrt(5), and 1.96 of it gives 97.5 %
    assert chance(55.0 + 1.96 * 3.0 / 5 ** 0.5, 3.0, 5) == pytest.approx(0.975, abs=1e-3)
    assert chance(56.0, 3.0, 10) > chance(56.0, 3.0, 5) > chance(56.0, 3.0, 1)
    assert chance(55.0, 0.0, 5) == 1.0 and chance(54.9, 0.0, 5) == 0.0
    with pytest.raises(ValueError):
        chance(55.0, 3.0, 0)
    # the COV target's line says it where the seed sets and their pool draws were scored
    syn = {"cov_pct": 56.0, "jsd_e2": 1.0,
           "seeds": {"cov_pct": {"mean": 54.0, "sd": 2.0, "values": [52, 53, 54, 55, 56]},
                     "pool_draws": {"n": 100, "cov_pct": {"mean": 55.0, "sd": 3.0}}}}
    r = {"psns": ["cddpm"], "synthesis": {"cddpm": syn, "training_set": {
        "draws": {"n": 100, "cov_pct": {"mean": 58.6, "sd": 3.2}}}}}
    lines = R.check_targets(r)
    cov = next(i for i, ln in enumerate(lines) if ln.startswith("- COV >= 55"))
    assert "MISSED (cddpm: 56 %" in lines[cov]
    assert lines[cov + 1].startswith("  - how reliable this 5-set verdict is")
    assert "passes it 50 % of the time, the training set's own shapes 99 %" in lines[cov + 1]
    del syn["seeds"]["pool_draws"]  # one seed set's figures alone: nothing to say it from
    assert not any("how reliable" in ln for ln in R.check_targets(r))


def test_report_replaces_only_its_section(tmp_path):
    path = tmp_path / "RESULTS.md"
    path.write_text("# Results\n\nkeep me\n\n<!-- eval:chair:begin -->\nold\n"
                    "<!-- eval:chair:end -->\n\ntail stays\n")
    r = {"n": 2, "weights": "w", "data": "d", "command": "cmd", "psns": ["cimle", "cgan"],
         "timings_s": {"total": 60.0},
         "diversity": {"cimle": {"ed": 1.0, "cd_e2": 2.0, "emd_e2": 1.0, "vd": 3, "sd": 2.5,
                                 "vq": 3, "pq": 3.6, "empty_suggestions": 0, "failed_rounds": 0},
                       "cgan": {"ed": 0.5, "cd_e2": 1.0, "emd_e2": 0.5, "vd": 1, "sd": 1,
                                "vq": 3, "pq": 3, "empty_suggestions": 0, "failed_rounds": 0}}}
    R.update_results(path, "chair", r)
    text = path.read_text()
    assert "keep me" in text and "tail stays" in text and "old" not in text
    assert text.count("<!-- eval:chair:begin -->") == 1
    assert "cimle pairwise CD > cGAN's: met" in text and "cddpm pairwise CD" in text
    R.update_results(path, "guitar", r)
    assert "<!-- eval:guitar:end -->" in path.read_text() and "keep me" in path.read_text()
    assert "not the bundle's own" not in path.read_text()
    # measured on data other than the bundle's training data: the block says so
    R.update_results(path, "guitar", {**r, "dataset_hash": "a" * 64, "trained_on_hash": "b" * 64})
    assert f"trained on dataset hash `{'b' * 12}`" in path.read_text()


WEIGHTS = ROOT / "diverse_parts" / "weights" / "chair"


def test_cli_on_three_shapes(tmp_path):
    """The CLI end to end on shipped weights and a small fresh procedural dataset; the JSON
    has the issue's shape (diversity / counts / synthesis / placement_failures, paper names)."""
    from weights_tools.procedural import generate_many

    data = tmp_path / "chair"
    preprocess(generate_many("chair", 15, seed=3), "chair", data, source="procedural",
               resolution=64, samples=256, seed=3, progress=False)
    out = tmp_path / "out.json"
    import shutil

    bundle = tmp_path / "weights" / "chair"
    shutil.copytree(WEIGHTS, bundle)
    rc = E.main(["--category", "chair", "--weights", str(bundle), "--data", str(data),
                 "--json", str(out), "--n", "3", "--psn", "cimle", "--psn", "cgan",
                 "--sections", "diversity,synthesis,placement,models",
                 "--retrieval-pairs-per-shape", "2", "--workers", "2",
                 "--baseline-epochs", "8", "--baseline-gan-steps", "40",
                 "--train-baselines", "--baseline-dir", str(tmp_path / "baselines"),
                 "--synthesis-retries", "1", "--synthesis-choose", "2"])
    assert rc == 0
    r = json.loads(out.read_text())
    assert r["category"] == "chair"
    assert set(r["diversity"]) == {"cimle", "cgan", "retrieval", "test_parts"}
    assert r["counts"]["test_parts"]["pq"] >= 2  # real box-free chairs: parts touch the seat
    assert all(set(v) == {"ed", "cd", "emd"} and v["cd"] > 0 for v in r["diversity"].values())
    assert all(set(v) == {"vd", "sd", "vq", "pq"} for v in r["counts"].values())
    assert all(0 <= c <= 4 for v in r["counts"].values() for c in v.values())
    assert {"cimle", "cgan", "retrieval", "training_set", "imnet_baseline"} <= set(r["synthesis"])
    for v in r["synthesis"].values():
        assert 0 <= v["cov"] <= 100 and v["mmd"] >= 0 and 0 <= v["nna"] <= 100
    assert set(r["placement_failures"]) == {"assembly_aware", "geometry_only"}
    assert all(0 <= k <= 3 for k in r["placement_failures"].values())
    assert r["details"]["diversity"]["cimle"]["rounds"] == 3
    for psn in ("cimle", "cgan"):  # every shape is synthesized or failed; off ones are counted
        row = r["details"]["synthesis"][psn]
        assert row["parts_off"]["of"] + row["failed"] == 3
        assert sum(row["parts_off"]["by_label"].values()) >= row["parts_off"]["shapes"]
        assert 0 <= row["parts_off"]["regrown"] <= row["parts_off"]["of"]
    row = r["details"]["synthesis"]["cimle"]
    report = R.render_section("chair", r["details"])
    assert (f"| cimle | {row['failed']} | {row['parts_off']['regrown']} | "
            f"{row['parts_off']['shapes']} / {row['parts_off']['of']} |") in report
    assert f"| {row['parts_off']['unlike_shapes']} / {row['parts_off']['of']} |" in report
    assert "brackets how many of the grown" not in report    # no pool: no pool column text
    pooled = json.loads(json.dumps(r["details"]))
    pooled["synthesis"]["cimle"].update(pool_failed=2, pool_grown=6)
    assert (f"| cimle | {row['failed']} (2 of 6 grown) | "
            in R.render_section("chair", pooled))
    assert "--synthesis-start train" not in report  # the paper's loop: initial parts drawn
    assert r["details"]["rules"]["synthesis_choose"] == 2
    assert "keeps one at random (`--synthesis-choose 2`)" in report
    first_pick = {**r["details"], "rules": {**r["details"]["rules"], "synthesis_choose": 1}}
    assert "Each round keeps its first pick" in R.render_section("chair", first_pick)
    r["details"]["rules"]["synthesis_start"] = "train"  # a block of real starts says so
    assert "`--synthesis-start train`" in R.render_section("chair", r["details"])
    r["details"]["rules"]["synthesis_start"] = "decoded"
    assert "`--synthesis-start decoded`" in R.render_section("chair", r["details"])
    assert r["details"]["rules"]["synthesis_retries"] == 1
    assert "`--synthesis-retries 1`" in report and "--synthesis-retries 1" in r["details"]["command"]
    mm = r["details"]["models"]
    assert 0 < mm["placed_iou"] <= mm["placed_iou_ceiling"] + 0.05 and mm["pcn_iou"] > 0.3
    # placed IoU is of the decoder's part (what a suggestion's mesh is); the voxel one beside it
    assert 0 < mm["placed_iou_voxel"] <= 1 and 0 < mm["placed_iou_gt_placement_voxel"] <= 1
    assert mm["placement_translation_error"] < mm["geometry_only_placement_translation_error"]
    # the decoder is scored on every test part, and recovers these procedural parts' shape
    assert mm["decoder_iou_parts"] == mm["n_test_parts"] and 0.3 < mm["decoder_iou"] <= 1.0
    assert r["details"]["synthesis"]["imnet_baseline"]["trained_in_this_run"] is True
    # the baseline is trained once per dataset and budget, then reused; another budget retrains
    ds3 = load_dataset(data)
    _, info, trained = E.get_shape_ae(ds3, "chair", False, B.ShapeAEBudget(8, 40),
                                      tmp_path / "baselines")
    assert not trained and info["dataset_hash"] == ds3.meta["hash"]
    _, info, trained = E.get_shape_ae(ds3, "chair", False, B.ShapeAEBudget(2, 40),
                                      tmp_path / "baselines")
    assert trained and info["budget"] == {"epochs": 2, "gan_steps": 40} and info["epochs"] == 2
    # one process or two: every round's seed is its shape's rank, so the figures are the same;
    # a second seed set plays other rounds and leaves the main table as it was
    out1 = tmp_path / "one.json"
    rc = E.main(["--category", "chair", "--weights", str(bundle), "--data", str(data),
                 "--json", str(out1), "--n", "3", "--psn", "cimle", "--workers", "1",
                 "--sections", "diversity,synthesis", "--retrieval-pairs-per-shape", "2",
                 "--baseline-epochs", "8", "--baseline-gan-steps", "40",
                 "--baseline-dir", str(tmp_path / "baselines"),
                 "--synthesis-seeds", "2", "--merge-into", str(out), "--synthesis-retries", "1",
                 "--synthesis-choose", "2", "--save-shapes", str(tmp_path / "shapes.npz")])
    assert rc == 0
    r1 = json.loads(out1.read_text())
    # the saved point sets are the ones scored: the test shapes, each seed set's syntheses
    saved = np.load(tmp_path / "shapes.npz")
    assert saved["test"].shape == (3, E.SURFACE_POINTS, 3)
    assert list(saved["test_shapes"]) == list(load_dataset(data).test_shapes[:3])
    for j in (0, 1):
        assert saved[f"cimle_{j}"].shape == (int(saved[f"cimle_{j}_ok"].sum()),
                                             E.SURFACE_POINTS, 3)
    d = M.chamfer_matrix(saved["cimle_0"], saved["test"])
    assert 100 * M.coverage(d) == pytest.approx(r1["synthesis"]["cimle"]["cov"])
    # part types: every seed set's shapes typed; the training mix typed the same way
    from weights_tools import part_types as PT

    types, _ = PT.dataset_types(load_dataset(data))
    pt = r1["details"]["synthesis"]["cimle"]["part_types"]
    n_ok = int(saved["cimle_0_ok"].sum() + saved["cimle_1_ok"].sum())
    assert pt["legs"]["typed"] == pt["legs"]["pairs"] == n_ok  # every chair has legs
    index = PT.type_index(E.open_session("chair", bundle).models, load_dataset(data), types)
    left = index.left_out_types()  # the reference is typed as the syntheses are
    train_legs = [left[int(s)]["legs"] for s in load_dataset(data).train_shapes]
    assert pt["legs"]["training_shares"] == {
        t: pytest.approx(100 * train_legs.count(t) / len(train_legs)) for t in set(train_legs)}
    for v in pt.values():
        assert sum(v["shares"].values()) == pytest.approx(100.0) and 0 <= v["tv_pct"] <= 100
    assert r1["details"]["part_types_note"].startswith("the generator's seat_type")
    assert set(r1["details"]["part_types_accuracy"]) == set(pt)
    assert f"| cimle | legs | {n_ok} |" in R.render_section("chair", r1["details"])
    # each type's part box: the training shapes' from the dataset's meshes, in (0, 1]
    for v in pt.values():
        assert set(v["training_box"]) == set(v["training_shares"]) and set(v["box"]) <= set(v["shares"])
        assert all(0 < x <= 1 + 1e-6 for b in (*v["box"].values(), *v["training_box"].values()) for x in b)
    # each round showed 2 suggestions and kept one at random, in the workers as here
    assert "--synthesis-choose 2" in r1["details"]["command"]
    small = load_dataset(data)
    here = E.synth_shapes(E.open_session("chair", bundle), small, small.test_shapes[:1],
                          "cimle", retries=1, choose=2)[0]
    if saved["cimle_0_ok"][0]:
        assert np.array_equal(here.points.astype(np.float32), saved["cimle_0"][0])
    # merged into the full run's JSON: cIMLE's spread and the training set's draws join it,
    # every other figure stays the full run's
    merged = json.loads(out.read_text())
    assert merged["details"]["synthesis"]["cimle"]["seeds"] == r1["details"]["synthesis"][
        "cimle"]["seeds"]
    assert merged["details"]["synthesis"]["training_set"]["draws"]["n"] == 3
    assert merged["details"]["seeds_commands"] == {"cimle": r1["details"]["command"]}
    assert "--merge-into" in merged["details"]["seeds_commands"]["cimle"]
    for key in ("diversity", "counts", "synthesis", "placement_failures"):
        assert merged[key] == r[key]
    assert merged["details"]["models"] == r["details"]["models"]
    assert "training_set, 200 draws" in R.render_section("chair", merged["details"])
    # the pool draws: random 3-subsets of both seed sets' shapes, merged with the spread
    pool = merged["details"]["synthesis"]["cimle"]["seeds"]["pool_draws"]
    assert pool["pool"] == 6 and pool["n"] == 3 and pool["draws"] == E.REFERENCE_DRAWS
    assert pool["cov_pct"]["p5"] <= pool["cov_pct"]["mean"] <= pool["cov_pct"]["p95"]
    assert "cimle, 200 pool draws" in R.render_section("chair", merged["details"])
    assert r["details"]["workers"] > 1 and r1["details"]["workers"] == 1
    for key in ("diversity", "counts", "synthesis"):
        assert r1[key]["cimle"] == r[key]["cimle"]
    spread = r1["details"]["synthesis"]["cimle"]["seeds"]
    assert spread["offsets"] == [0, E.SEED_STRIDE]
    assert spread["cov_pct"]["values"][0] == r["synthesis"]["cimle"]["cov"]
    mmd = spread["mmd_e3"]["values"]
    assert mmd[0] == r["synthesis"]["cimle"]["mmd"] and mmd[1] != mmd[0]
    assert "--synthesis-seeds 2" in r1["details"]["command"]
    report = R.render_section("chair", r1["details"])
    assert "2 sets of round seeds" in report and "over 2 seed sets" in report
    # the COV verdict reads the seed sets' mean where they were played
    syn = r1["details"]["synthesis"]["cimle"]
    syn["cov_pct"], syn["seeds"]["cov_pct"]["mean"] = 60.0, 50.0
    assert "COV >= 55 % for the best PSN: MISSED (cimle: 60 %" in "\n".join(
        R.check_targets(r1["details"]))
    syn["cov_pct"], syn["seeds"]["cov_pct"]["mean"] = 50.0, 56.0
    assert "COV >= 55 % for the best PSN: met (cimle: 50 %" in "\n".join(
        R.check_targets(r1["details"]))
    # no PSN at all: the baselines' rows alone, with the workers started and given nothing
    out2 = tmp_path / "baselines.json"
    rc = E.main(["--category", "chair", "--weights", str(bundle), "--data", str(data),
                 "--json", str(out2), "--n", "3", "--psn", "none", "--workers", "2",
                 "--sections", "diversity,synthesis", "--retrieval-pairs-per-shape", "2",
                 "--baseline-epochs", "8", "--baseline-gan-steps", "40",
                 "--baseline-dir", str(tmp_path / "baselines"),
                 "--synthesis-pool", "2"])
    assert rc == 0
    r2 = json.loads(out2.read_text())
    assert set(r2["diversity"]) == {"retrieval", "test_parts"}
    assert set(r2["synthesis"]) == {"retrieval", "training_set", "imnet_baseline"}
    # --synthesis-pool 2: the baselines grow 6 shapes and are scored on the spread of 3
    assert r2["details"]["rules"]["synthesis_pool"] == 2
    assert "--synthesis-pool 2" in r2["details"]["command"]
    assert "(`--synthesis-pool 2`" in R.render_section("chair", r2["details"])
    assert "synthesis-pool" not in R.render_section("chair", r["details"])
    retr = B.Retrieval(small, E.open_session("chair", bundle).models.autoencoder,
                       max_per_shape=2)
    grown = E.synth_retrieval(retr, small, np.tile(small.test_shapes[:3], 2))
    assert np.array_equal(grown[:3], E.synth_retrieval(retr, small, small.test_shapes[:3]))
    ctx = E.synth_context(small, small.test_shapes[:3])
    kept = E.keep_spread_points(grown, 3)
    assert r2["details"]["synthesis"]["retrieval"]["cov_pct"] == pytest.approx(
        E.score_synthesis(kept, ctx)["cov_pct"])
    assert r2["details"]["synthesis"]["retrieval"]["mmd_e3"] == pytest.approx(
        E.score_synthesis(kept, ctx)["mmd_e3"])
    # with two PSNs the best is the one with the better verdict figure, not the first set's
    other = json.loads(json.dumps(syn))
    other["cov_pct"], other["seeds"]["cov_pct"]["mean"] = 58.0, 52.0
    two = {**r1["details"], "psns": ["cimle", "cddpm"],
           "synthesis": {**r1["details"]["synthesis"], "cddpm": other}}
    assert "COV >= 55 % for the best PSN: met (cimle: 50 %" in "\n".join(R.check_targets(two))
    # --update-manifest refuses data the bundle was not trained on, and changes nothing
    before = (bundle / "manifest.json").read_bytes()
    rc = E.main(["--category", "chair", "--weights", str(bundle), "--data", str(data),
                 "--sections", "models", "--update-manifest"])
    assert rc == 2 and (bundle / "manifest.json").read_bytes() == before
    # a bundle trained before a dataset figure existed gets it from regenerated data with
    # ``export --dataset-figures``; the figures it has stay its own training data's
    from diverse_parts.engine import weights as engine_weights
    from weights_tools import export
    from weights_tools.train import label_above

    man = json.loads(before)
    summary = {k: v for k, v in man["dataset"].items() if k not in ("label_above",
                                                                     "figures_from")}
    engine_weights.write_manifest(bundle, {**{k: v for k, v in man.items()
                                              if k not in ("models", "files")},
                                           "dataset": summary})
    assert export.main(["--dataset-figures", str(data), "--out", str(bundle)]) == 0
    got = json.loads((bundle / "manifest.json").read_text())["dataset"]
    assert got["label_above"] == label_above(load_dataset(data))
    assert got["part_overlap"] == summary["part_overlap"]
    assert got["figures_from"]["label_above"]["hash"] == load_dataset(data).meta["hash"]
    assert E.open_session("chair", bundle).models.label_above == {k: tuple(v) for k, v in
                                                                 got["label_above"].items()}
    guitar = tmp_path / "weights" / "guitar"
    shutil.copytree(ROOT / "diverse_parts" / "weights" / "guitar", guitar)
    with pytest.raises(SystemExit, match="holds 'chair' shapes"):
        export.add_dataset_figures(guitar, data)


def test_update_manifest_writes_the_dataset_summary_before_the_rounds_read_it(ds):
    """A bundle whose manifest lacks the overlap limits (trained before them) is stale, so
    ``--update-manifest`` writes its dataset summary before the suggestion rounds run; one
    with the dataset's own figures is not."""
    from types import SimpleNamespace

    from weights_tools.train import dataset_figures, label_above, label_frequency, part_overlap

    fresh = {"label_frequency": label_frequency(ds), "part_overlap": part_overlap(ds),
             "label_above": label_above(ds)}
    figures = dataset_figures(ds)
    assert figures == fresh
    assert not E.dataset_summary_stale(SimpleNamespace(manifest={"dataset": fresh}), figures)
    old = {"dataset": {"label_frequency": fresh["label_frequency"]}}
    assert E.dataset_summary_stale(SimpleNamespace(manifest=old), figures)
    assert fresh["part_overlap"] and all(0 <= v <= 1 for v in fresh["part_overlap"].values())


def test_update_manifest_shows_the_written_figures_in_the_report_column(tmp_path):
    """Models measured and written in one run: the report's "bundle manifest" column shows the
    manifest as written, not as it was before (session 37's airplane block showed the stale one)."""
    import shutil
    from types import SimpleNamespace

    bundle = tmp_path / "guitar"
    shutil.copytree(ROOT / "diverse_parts" / "weights" / "guitar", bundle)
    man = json.loads((bundle / "manifest.json").read_text())
    session = SimpleNamespace(manifest=man, bundle=bundle)
    mm = {k: man["metrics"][k] for k in E.MODEL_KEYS if k in man["metrics"]}
    mm["pcn_iou"] = 0.123  # a re-measured figure
    mm["manifest"] = E.manifest_numbers(man)
    assert mm["manifest"]["pcn_iou"] != 0.123
    ds = SimpleNamespace(meta={"hash": man["dataset_hash"]})
    figures = {"label_frequency": man["dataset"]["label_frequency"]}  # as they are
    E.update_manifest(session, mm, "evaluate --update-manifest", ds, figures=figures)
    assert json.loads((bundle / "manifest.json").read_text())["metrics"]["pcn_iou"] == 0.123
    assert mm["manifest"]["pcn_iou"] == 0.123
    assert mm["manifest"]["decoder_iou"] == man["metrics"]["decoder_iou"]


def test_label_order_is_read_off_the_training_split(ds):
    """The box chairs have their back above the seat above the legs in every shape; a rule
    needs enough shapes that have both labels."""
    from weights_tools.train import label_above

    n = len(ds.train_shapes)
    got = label_above(ds, min_shapes=n)
    assert {k: sorted(v) for k, v in got.items()} == {"back": ["legs", "seat"], "seat": ["legs"]}
    assert label_above(ds, min_shapes=n + 1) == {}


def test_the_baseline_budget_is_work_so_a_loaded_machine_trains_the_same_model(ds):
    """The whole-shape baseline trains for a fixed number of epochs and generator steps on one
    torch thread: a machine busy with other work (here: the caller on two threads, and a
    thread keeping a core busy meanwhile) trains the same weights bit for bit, and the
    caller's thread count is given back. A CPU-seconds budget had given the same data 83 or
    161 epochs by the machine (sessions 43, 50). The CPU time it took is recorded."""
    import threading

    with B.torch_threads(2):
        a, info = B.train_shape_ae(ds, B.ShapeAEBudget(3, 20), cfg=SMALL_AE, log=lambda m: None)
        assert torch.get_num_threads() == 2
    assert (info["epochs"], info["gan_steps"], info["gan_critic_steps"]) == (3, 20, 100)
    assert info["ae_cpu_seconds"] > 0 and info["gan_cpu_seconds"] > 0
    stop = threading.Event()
    busy = threading.Thread(target=lambda: [sum(range(10_000)) for _ in iter(stop.is_set, True)])
    busy.start()
    try:
        b, _ = B.train_shape_ae(ds, B.ShapeAEBudget(3, 20), cfg=SMALL_AE, log=lambda m: None)
    finally:
        stop.set()
        busy.join()
    for k, v in a.state_dict().items():
        assert torch.equal(v, b.state_dict()[k]), k
    c, _ = B.train_shape_ae(ds, B.ShapeAEBudget(3, 21), cfg=SMALL_AE, log=lambda m: None)
    assert not torch.equal(a.gan.generator[0].weight, c.gan.generator[0].weight)
    for bad in ((0, 5), (3, 0), (2.5, 5), (True, 5)):
        with pytest.raises(ValueError):
            B.ShapeAEBudget(*bad)


def test_cli_refuses_a_baseline_budget_of_no_work(capsys):
    rc = E.main(["--category", "chair", "--weights", str(WEIGHTS), "--data", "nowhere",
                 "--baseline-epochs", "0"])
    assert rc == 2 and "epochs must be a positive whole number" in capsys.readouterr().err


def test_synthesis_can_start_from_a_real_training_part(ds):
    """``--synthesis-start train``: the k-th shape grows from the seat of a training shape drawn
    with seed k, kept as it is (verts, placement) while the PSN adds the rest."""
    session = E.open_session("chair", WEIGHTS)
    assert E.synthesis_start(session, ds, 0, "prior") is None
    with pytest.raises(ValueError, match="unknown synthesis start"):
        E.synthesis_start(session, ds, 0, "test")
    a, b = (E.synthesis_start(session, ds, 5, "train") for _ in range(2))
    assert np.array_equal(a.verts, b.verts) and a.label == "seat"
    seats = [E.initial_part(ds, int(sh)) for sh in ds.train_shapes]
    assert any(np.allclose(a.verts, ds.part_mesh(p)[0]) and a.scale == float(ds.scale[p])
               for p in seats)
    assert a.latent.shape == (session.prior.config.latent_dim,)
    # decoded: the same seat from its own code, at the same placement, in the same place
    d = E.synthesis_start(session, ds, 5, "decoded")
    assert np.array_equal(d.latent, a.latent) and (d.scale, d.label) == (a.scale, "seat")
    assert not np.array_equal(d.verts, a.verts)
    assert np.abs(d.verts.mean(0) - a.verts.mean(0)).max() < 0.03
    assert np.abs(np.ptp(d.verts, 0) - np.ptp(a.verts, 0)).max() < 0.05
    its = len(ds.parts_of_shape(int(ds.test_shapes[0]))) - 1  # what synth_shapes grows
    leaf = session.synthesize(iterations=its, seed=5, model="cimle", retries=0, start=a)[0]
    assert leaf.parts[0] is a and len(leaf.parts) == its + 1
    assert {"back", "legs"} <= {p.label for p in leaf.parts[1:]}
    got = E.synth_shapes(session, ds, ds.test_shapes[:1], "cimle", ranks=[5], start="train")[0]
    assert np.allclose(got.points, E.shape_points([(p.verts, p.faces) for p in leaf.parts],
                                                  seed=5))


def test_filter_settings_reach_this_process_and_the_workers(ds, capsys):
    """``--filter FIELD=VALUE`` sets the rounds' FilterConfig in this process's session and in
    each worker's, and is written into the Regenerate line; a wrong one stops the run."""
    assert E.filter_config(["contact_shell=false", "snap_voxels=3"]).contact_shell is False
    assert E.filter_config(["snap_voxels=3"]).snap_voxels == 3.0
    assert E.filter_config([]) == E.FilterConfig()
    for bad in (["contact_shell=yes"], ["nope=1"], ["snap_voxels"]):
        with pytest.raises(ValueError):
            E.filter_config(bad)
    assert not E.open_session("chair", WEIGHTS, ["contact_shell=false"]).filters.contact_shell
    E._worker_init("chair", str(WEIGHTS), str(ds.path), 1, ("contact_shell=false",))
    assert not E._WORKER["session"].filters.contact_shell
    args = E.parse(["--category", "chair", "--weights", "w", "--data", "d",
                    "--filter", "contact_shell=false"])
    assert "--filter contact_shell=false" in E.command_line(args)
    assert E.main(["--category", "chair", "--weights", str(WEIGHTS), "--data", str(ds.path),
                   "--filter", "contact_shell=maybe"]) == 2
    assert "contact_shell wants true or false" in capsys.readouterr().err


_ORPHAN = '''
import multiprocessing, sys, time
from pathlib import Path
from weights_tools.evaluate import exit_with_parent


def child(ready: str, watch: bool) -> None:
    if watch:
        exit_with_parent()
    Path(ready).write_text("ready")
    time.sleep(300)  # a worker's long job


if __name__ == "__main__":
    ctx = multiprocessing.get_context("spawn")
    kids = [ctx.Process(target=child, args=(f"{sys.argv[1]}/{w}", w == "watch"))
            for w in ("watch", "plain")]
    for k in kids:
        k.start()
    print(" ".join(str(k.pid) for k in kids), flush=True)
    time.sleep(300)
'''


def _running(pid: int) -> bool:
    """Alive and not a zombie (a container's init may never reap an orphan)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != "Z"


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc")
def test_a_worker_ends_when_the_evaluation_that_spawned_it_is_killed(tmp_path):
    script = tmp_path / "parent.py"
    script.write_text(_ORPHAN)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    parent = subprocess.Popen([sys.executable, str(script), str(tmp_path)], env=env,
                              stdout=subprocess.PIPE, text=True)
    watching, plain = map(int, parent.stdout.readline().split())
    try:
        for _ in range(600):  # both children imported the module and are in their jobs
            if (tmp_path / "watch").exists() and (tmp_path / "plain").exists():
                break
            time.sleep(0.1)
        else:
            pytest.fail("the children never started")
        parent.send_signal(signal.SIGKILL)  # as `kill -9` of an evaluation: no cleanup runs
        parent.wait()
        for _ in range(300):
            if not _running(watching):
                break
            time.sleep(0.1)
        assert not _running(watching), "the watching worker outlived its parent"
        # without the watch a worker plays its job on with no one to give it to
        assert _running(plain)
    finally:
        for pid in (watching, plain):
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
