"""The part code bank: distances to real parts of a label, thresholds, the selection tier it
feeds, and the bank stage on a run."""
import json

import numpy as np
import pytest
import torch

from diverse_parts.engine import weights
from diverse_parts.engine.models.part_bank import (EXTENT_SHARE, FLOOR, PartCodeBank,
                                                   grid_extent, mesh_extent)
from diverse_parts.engine.selection import CandidateScores, FilterConfig, select_diverse


def two_label_bank(percentile=95.0, floor=FLOOR):
    """Label 0: codes on the 0.25 plane, label 1 on the 0.75 plane, each with a spread of
    held-out codes around them."""
    rng = np.random.default_rng(0)
    base0 = np.full((40, 8), 0.25) + rng.uniform(-0.02, 0.02, (40, 8))
    base1 = np.full((40, 8), 0.75) + rng.uniform(-0.02, 0.02, (40, 8))
    held0 = base0[:20] + rng.normal(0, 0.1, (20, 8))
    held1 = base1[:20] + rng.normal(0, 0.1, (20, 8))
    codes = np.concatenate([base0, base1])
    labels = np.r_[np.zeros(40, int), np.ones(40, int)]
    bank = PartCodeBank.fit(codes, labels, ("a", "b"), np.concatenate([held0, held1]),
                            np.r_[np.zeros(20, int), np.ones(20, int)], percentile, floor)
    return bank, codes, labels


def test_distance_is_to_the_nearest_code_of_the_same_label_only():
    bank, codes, _ = two_label_bank()
    # a bank code is at distance 0 from itself (up to the byte storage, 1/510 per dimension)
    assert bank.distance(codes[:1], [0])[0] < 1 / 500
    # a code on the other label's plane: RMS 0.5 from every code of its own label
    far = np.full((1, 8), 0.75)
    assert bank.distance(far, [0])[0] == pytest.approx(0.5, abs=0.03)
    assert bank.distance(far, [1])[0] < 0.03
    # a label the bank has no code of is infinitely far
    assert np.isinf(bank.distance(far, [5])[0])


def test_nearest_returns_the_closest_code_of_the_same_label():
    bank, codes, _ = two_label_bank()
    probe = np.full((2, 8), 0.5)
    d, near = bank.nearest(probe, [0, 1])
    stored = bank.codes.numpy()
    for k, lb in enumerate((0, 1)):
        own = stored[bank.label.numpy() == lb]
        j = np.linalg.norm(own - probe[k], axis=1).argmin()
        np.testing.assert_allclose(near[k].numpy(), own[j])
        assert d[k] == pytest.approx(np.linalg.norm(own[j] - probe[k]) / np.sqrt(8), rel=1e-5)
    np.testing.assert_array_equal(d, bank.distance(probe, [0, 1]))
    # no code of that label: the probe comes back as it is
    d, near = bank.nearest(probe[:1], [5])
    assert np.isinf(d[0]) and torch.equal(near, torch.as_tensor(probe[:1], dtype=torch.float32))


def test_threshold_is_the_held_out_percentile_with_a_floor():
    bank, _, _ = two_label_bank()
    loose = two_label_bank(percentile=99.0)[0]
    assert all(a < b for a, b in zip(bank.config.threshold, loose.config.threshold))
    assert all(0.05 < t < 0.2 for t in bank.config.threshold)  # held-out spread 0.1 a dimension
    floored = two_label_bank(floor=0.4)[0]
    assert floored.config.threshold == (0.4, 0.4)
    assert bank.plausible(np.full((2, 8), 0.25), [0, 1]).tolist() == [True, False]


def leave_one_out_threshold(bank, lb, percentile=95.0):
    """By hand: the percentile of each stored code's distance to the nearest other code of its
    label, per-dimension RMS, at least the floor."""
    own = bank.codes.numpy()[bank.label.numpy() == lb].astype(np.float64)
    d = np.linalg.norm(own[:, None] - own[None], axis=2) / np.sqrt(own.shape[1])
    np.fill_diagonal(d, np.inf)
    return max(float(np.percentile(d.min(1), percentile)), bank.config.floor)


def test_without_held_out_parts_a_threshold_is_the_codes_leave_one_out_percentile():
    rng = np.random.default_rng(5)
    # label 0 tight, label 1 four times as spread: their thresholds follow their own spreads
    codes = np.concatenate([0.5 + rng.normal(0, 0.05, (60, 16)),
                            0.5 + rng.normal(0, 0.2, (60, 16))]).clip(0, 1)
    labels = np.r_[np.zeros(60, int), np.ones(60, int)]
    bank = PartCodeBank.fit(codes, labels, ("a", "b"), floor=0.01)
    for lb in (0, 1):
        assert bank.config.threshold[lb] == pytest.approx(leave_one_out_threshold(bank, lb),
                                                          abs=1e-6)
    assert bank.config.threshold[1] > 2.5 * bank.config.threshold[0]
    # about 95 % of fresh parts from the same spread fall within
    fresh = np.concatenate([0.5 + rng.normal(0, 0.05, (400, 16)),
                            0.5 + rng.normal(0, 0.2, (400, 16))]).clip(0, 1)
    within = bank.plausible(fresh, np.r_[np.zeros(400, int), np.ones(400, int)]).mean()
    assert 0.85 < within <= 1.0


def test_grid_and_mesh_extents_are_the_placed_boxes():
    occ = np.zeros((2, 32, 32, 32), bool)
    occ[0, 4:12, :, 10] = True   # 8 cells in x, all 32 in y, one in z
    got = grid_extent(occ, np.array([0.5, 1.0]))
    np.testing.assert_allclose(got[0], [8 / 32 * 0.5, 0.5, 1 / 32 * 0.5])
    np.testing.assert_array_equal(got[1], 0.0)  # empty
    cube = np.array([[-0.5, -0.25, 0.0], [0.5, 0.25, 0.1]])
    np.testing.assert_allclose(mesh_extent(cube, 0.4), [0.4, 0.2, 0.04])


def test_floors_are_a_share_of_a_low_percentile_of_real_boxes_per_label_and_axis(tmp_path):
    rng = np.random.default_rng(1)
    codes = rng.random((45, 8))
    labels = np.r_[np.zeros(40, int), np.ones(4, int), 0]
    ext = np.c_[rng.uniform(0.2, 0.4, 45), rng.uniform(0.5, 0.6, 45), rng.uniform(0.1, 0.2, 45)]
    ext[7] = (0.01, 0.55, 0.15)  # one real part broken small: the percentile steps over it
    bank = PartCodeBank.fit(codes, labels, ("legs", "rare"), extents=ext, extent_percentile=5.0)
    own = ext[labels == 0]
    want = EXTENT_SHARE * np.percentile(own, 5.0, axis=0)
    np.testing.assert_allclose(bank.config.min_extent[0], want, atol=1e-4)
    assert bank.config.min_extent[0][0] > 0.05  # not half of the broken 0.01
    assert bank.config.min_extent[1] == ()  # 4 parts: too few for a floor
    probe = np.array([want + 0.01, want * [0.9, 1.1, 1.1], want * [1.1, 1.1, 0.5], want * 0.1])
    np.testing.assert_array_equal(bank.undersized(probe, [0, 0, 0, 1]), [False, True, True, False])
    # banks from before the floors: never undersized
    assert not PartCodeBank.fit(codes, labels, ("legs", "rare")).undersized(probe, [0] * 4).any()
    # the floors travel with the weights
    weights.save_module(tmp_path, "part_bank", bank, bank.config)
    back = weights.load_module(tmp_path, "part_bank")
    np.testing.assert_array_equal(back.undersized(probe, [0, 0, 0, 1]), [False, True, True, False])


def test_bank_round_trips_through_a_weights_file(tmp_path):
    bank, codes, labels = two_label_bank()
    weights.save_module(tmp_path, "part_bank", bank, bank.config)
    back = weights.load_module(tmp_path, "part_bank")
    assert back.config == bank.config
    probe = np.random.default_rng(3).random((16, 8))
    np.testing.assert_array_equal(back.distance(probe, labels[:16]),
                                  bank.distance(probe, labels[:16]))
    # bytes, not floats: 80 codes of 8 dimensions and their labels
    assert (tmp_path / "part_bank.safetensors").stat().st_size < 80 * 8 + 80 + 400


def test_selection_shows_plausible_passing_parts_first_then_implausible_then_failing():
    z = np.random.default_rng(4).random((6, 128))
    sc = CandidateScores(overlap=np.zeros(6), contact=np.array([1, 1, 1, 1, 0, 0], bool),
                         volume=np.full(6, 100),
                         implausible=np.array([1, 0, 1, 0, 0, 1], bool))
    chosen, stats = select_diverse(z, 6, sc, FilterConfig())
    assert set(chosen[:2]) == {1, 3} and set(chosen[2:4]) == {0, 2}
    # the floating ones last, the plausible one of them first
    assert chosen[4:] == [4, 5]
    assert (stats.kept, stats.implausible, stats.fallback, stats.floating) == (4, 2, 2, 2)
    # without a bank's verdict, the same candidates rank as one tier
    sc.implausible = None
    chosen, stats = select_diverse(z, 6, sc, FilterConfig())
    assert stats.implausible == 0 and set(chosen[:4]) == {0, 1, 2, 3}


def test_the_demo_chairs_legs_are_like_real_legs():
    """chair_0000 of the demo (session 28): every plausible set of legs for its high seat
    decoded with a leg short of the seat (held back as detached); the only one that touched
    everywhere was a melted tangle, like no real legs, and it was shown. Plausible parts now
    rank first in every round, and held ones before implausible ones: its legs are real-like."""
    from diverse_parts.api import shape_seed, typical_parts
    from diverse_parts.engine.session import Session

    s = Session("chair")
    assert s.models.part_bank is not None
    sh = s.synthesize(iterations=typical_parts(s) - 1, branching=1, seed=shape_seed(0, 0),
                      model="cimle", retries=0)[0]
    legs = [p for p in sh.parts if p.label == "legs"]
    assert legs and all(p.scores["plausible"] for p in legs)
    # and the shape grows whole, so the demo's regrowth (retries=2) keeps it
    assert not sh.faulty()
    bank = s.models.part_bank
    i = s.labels.index("legs")
    assert bank.distance(bank.codes[bank.label == i][:1].numpy(), [i])[0] < 1 / 500


def test_a_part_like_no_real_one_makes_a_synthesized_shape_faulty():
    from diverse_parts.engine.pipeline import Suggestion
    from diverse_parts.engine.session import SynthesizedShape

    def part(label, **scores):
        return Suggestion(np.zeros((3, 3)), np.array([[0, 1, 2]]), label, 1.0, np.zeros(4), 0.5,
                          np.zeros(3), scores={"gap_voxels": 0.0, "detached_pieces": 0, **scores})

    whole = SynthesizedShape([part("seat"), part("legs", plausible=True)], (0,))
    assert not whole.faulty() and whole.parts_unlike() == []
    melted = SynthesizedShape([part("seat"), part("legs", plausible=False)], (0,))
    assert melted.faulty() and melted.parts_unlike() == ["legs"] and melted.parts_off() == []
    # suggestions of a bundle without a bank carry no verdict: never faulty for it
    assert not SynthesizedShape([part("seat"), part("back")], (0,)).faulty()


def test_bank_stage_builds_from_a_runs_pcn_and_joins_a_bundle(tmp_path):
    """train --stage bank on a run unpacked from a bundle made before the bank, then
    export --add: the bundle gains the bank; an add that fails (no room under the size limit)
    leaves every file of the bundle as it was."""
    import shutil

    procedural = pytest.importorskip("weights_tools.procedural")
    from diverse_parts.engine.session import Session
    from weights_tools import export
    from weights_tools.dataset import load_dataset, preprocess
    from weights_tools.train import run_stages

    bundle = tmp_path / "bundle"
    shutil.copytree(Session("guitar").bundle, bundle)
    for p in bundle.glob("part_bank.*"):  # as a bundle made before the bank
        p.unlink()
    man = json.loads((bundle / "manifest.json").read_text())
    weights.write_manifest(bundle, {k: v for k, v in man.items()
                                    if k not in ("models", "files", "bytes")})
    run = tmp_path / "run"
    export.unpack(bundle, run)
    data = tmp_path / "data"
    preprocess(procedural.generate_many("guitar", 10, seed=0), "guitar", data, samples=256,
               progress=False)
    got = run_stages(run, load_dataset(data), ["bank"], [], "cpu", 0, 1.0)["bank"]
    assert got["part_bank_codes"] > 0
    assert set(got["part_bank_threshold"]) == {"body", "neck", "head"}
    assert all(t >= FLOOR for t in got["part_bank_threshold"].values())
    # the thresholds come from the training parts alone (leave-one-out), not the test split
    built = weights.load_module(run / "weights", "part_bank")
    for lb, name in enumerate(built.config.labels):
        assert got["part_bank_threshold"][name] == pytest.approx(
            leave_one_out_threshold(built, lb), abs=1e-6)
    # the box floors: half the 1st percentile of the real training parts' placed boxes
    from weights_tools.train_bank import real_extents
    from weights_tools.train_pcn import _get, prepare_data
    ds = load_dataset(data)
    pd = prepare_data(ds)
    ext, lab = real_extents(pd, pd.train), np.asarray(_get(ds, "parts", "label"))[pd.train]
    assert (ext > 0).all()
    for lb, name in enumerate(built.config.labels):
        np.testing.assert_allclose(got["part_bank_min_extent"][name],
                                   0.5 * np.percentile(ext[lab == lb], 1.0, axis=0), atol=1e-4)
    before = {p.name: p.read_bytes() for p in bundle.iterdir()}
    limit = export.MAX_BYTES
    try:
        export.MAX_BYTES = sum(len(b) for b in before.values())  # no room for the bank
        with pytest.raises(weights.WeightsError, match="over"):
            export.add_to_bundle(run, bundle, "part_bank", "bank")
    finally:
        export.MAX_BYTES = limit
    assert {p.name: p.read_bytes() for p in bundle.iterdir()} == before
    export.add_to_bundle(run, bundle, "part_bank", "bank")
    loaded = weights.load_bundle(bundle)
    assert "part_bank" in loaded["modules"]
    assert loaded["manifest"]["metrics"]["part_bank_codes"] == got["part_bank_codes"]
    # the data is not the bundle's: the manifest says where the bank came from
    assert loaded["manifest"]["dataset"]["models_from"]["part_bank"]["stage"] == "bank"


def test_a_mesh_smaller_than_any_real_part_is_held_back_and_says_so():
    """Session 49: an evaluation chair stood on a bare pole 0.04 wide (real legs are 0.19 or
    more): its legs' voxel reconstruction kept a star base the implicit field dropped, so the
    code passed the bank. The bank's floors judge the mesh and hold such legs back; a round
    shows one only when too few others mesh, and says why. (The chair of seed 10 grows such a
    pole from the shipped kernel prior's start; it was seed 61 under the earlier Gaussian.)"""
    from diverse_parts.engine.assembly import Assembly, Frame
    from diverse_parts.engine.session import Session

    s = Session("chair")
    bank, legs = s.models.part_bank, s.labels.index("legs")
    floors = bank.config.min_extent
    assert len(floors[legs]) == 3 and min(floors[legs]) > 0.05

    def grown_legs():
        shape = s.synthesize(iterations=2, branching=1, seed=10, model="cddpm", retries=0)[0]
        part = next(p for p in shape.parts if p.label == "legs")
        return shape, part, part.verts.max(0) - part.verts.min(0)  # unit frame: shape units

    shape, part, box = grown_legs()
    assert not part.scores["undersized"] and part.scores["plausible"] and not shape.faulty()
    assert (box >= np.asarray(floors[legs])).all()
    # the same chair with a bank from before the floors: a pole under the floors
    bank.config.min_extent = ()
    shape, part, box = grown_legs()
    assert (box < np.asarray(floors[legs])).any() and max(box[:2]) < 0.1
    # floors no mesh reaches: a round still shows n parts, each saying why
    bank.config.min_extent = tuple((9.0, 9.0, 9.0) for _ in s.labels)
    rnd = s.suggest(Assembly([shape.parts[0].as_part()], Frame((0.0, 0.0, 0.0), 1.0)), n=2,
                    model="cddpm", seed=0)
    assert len(rnd.suggestions) == 2 and rnd.filter_stats["undersized"] >= 2
    for sug in rnd.suggestions:
        assert sug.scores["undersized"] and not sug.scores["plausible"]
        assert f"smaller than any real {sug.label}" in sug.caveats()
    grown = s.synthesize(iterations=1, branching=1, seed=3, model="cddpm", retries=0)[0]
    assert grown.faulty() and grown.faults() == [f"{grown.parts[1].label} smaller than any "
                                                 f"real one"]
