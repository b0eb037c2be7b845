"""The suggestion engine on the shipped chair weights: frames, determinism, replace, bad input."""
import numpy as np
import pytest
import torch

from diverse_parts.engine.assembly import Assembly, AssemblyError, PartMesh
from diverse_parts.engine.meshing import is_watertight
from diverse_parts.engine.session import CategoryError, Session
from meshes import cube


@pytest.fixture(scope="module")
def session() -> Session:
    return Session("chair")


def seat(scale: float = 1.0, offset=(0.0, 0.0, 0.0)) -> PartMesh:
    v, f = cube(size=1.0)
    v = v * (0.45, 0.42, 0.07) + (0.0, 0.0, -0.02)  # a seat-like slab, shape-frame sized
    return PartMesh(v * scale + np.asarray(offset), f, name="seat")


def test_same_seed_gives_bit_identical_meshes(session):
    a = session.suggest(Assembly([seat()]), n=3, model="cimle", seed=5)
    b = session.suggest(Assembly([seat()]), n=3, model="cimle", seed=5)
    for x, y in zip(a.suggestions, b.suggestions):
        assert np.array_equal(x.verts, y.verts) and np.array_equal(x.faces, y.faces)
    c = session.suggest(Assembly([seat()]), n=3, model="cimle", seed=6)
    assert any(not np.array_equal(x.latent, y.latent) for x, y in zip(a.suggestions,
                                                                      c.suggestions))


@pytest.mark.parametrize("scale", [0.01, 50.0])
def test_frame_round_trip_under_translation_and_scale(session, scale):
    offset = np.array([100.0, -5.0, 3.0])
    ref = session.suggest(Assembly([seat()]), n=4, model="cimle", seed=1)
    moved_asm = Assembly([seat(scale, offset)])
    moved = session.suggest(moved_asm, n=4, model="cimle", seed=1)
    assert moved_asm.frame is not None  # stored for the next call
    assert len(moved.suggestions) == len(ref.suggestions) == 4
    for r, m in zip(ref.suggestions, moved.suggestions):
        assert r.label == m.label
        np.testing.assert_allclose(m.verts, r.verts * scale + offset,
                                   rtol=1e-6, atol=1e-6 * scale)


def test_meshes_watertight_and_inside_their_placed_box(session):
    rnd = session.suggest(Assembly([seat()]), n=4, model="cddpm", seed=2)
    frame = rnd.frame
    for s in rnd.suggestions:
        assert is_watertight(s.faces)
        model_pts = frame.to_model(s.verts)
        lo, hi = s.translation - s.scale / 2, s.translation + s.scale / 2
        tol = s.scale / 32  # half a voxel of the 64^3 part grid, and rounding
        assert (model_pts >= lo - tol).all() and (model_pts <= hi + tol).all()
        assert s.label in session.labels


def test_replace_never_returns_the_removed_latent(session):
    asm = Assembly([seat()])
    first = session.suggest(asm, n=1, model="cimle", seed=3).suggestions[0]
    asm = asm.with_part(first.as_part())
    removed_latent, _ = session._encode_part(asm.parts[1])
    rnd = session.replace(asm, 1, n=4, model="cimle", seed=3)
    dim = len(removed_latent)
    for s in rnd.suggestions:
        assert np.linalg.norm(s.latent - removed_latent) / np.sqrt(dim) >= \
            session.filters.min_latent_distance


def test_reroll_differs_from_the_others(session):
    rnd = session.suggest(Assembly([seat()]), n=3, model="cimle", seed=4)
    before = [s.latent.copy() for s in rnd.suggestions]
    new = session.reroll(rnd, 1)
    assert np.array_equal(rnd.suggestions[0].latent, before[0])
    assert np.array_equal(rnd.suggestions[2].latent, before[2])
    assert all(not np.array_equal(new.latent, b) for b in before)


def test_bad_input_has_clear_errors(session):
    with pytest.raises(AssemblyError, match="empty"):
        session.suggest(Assembly([]), n=4)
    flat = seat()
    flat.verts[:, 2] = 0.0
    with pytest.raises(AssemblyError, match="seat"):
        session.suggest(Assembly([flat]), n=4)
    bad = seat()
    bad.verts[0, 0] = np.nan
    with pytest.raises(AssemblyError, match="NaN"):
        session.suggest(Assembly([bad]), n=4)
    with pytest.raises(AssemblyError, match="times larger"):
        session.suggest(Assembly([seat(), seat(1000.0)]), n=4)
    for n in (0, -1, 65):
        with pytest.raises(AssemblyError, match="between 1 and 64"):
            session.suggest(Assembly([seat()]), n=n)
    with pytest.raises(AssemblyError, match="unknown suggestion model"):
        session.suggest(Assembly([seat()]), n=2, model="vae")
    with pytest.raises(CategoryError, match="no weights for category 'boat'"):
        Session("boat")


def test_initial_parts_and_synthesis(session):
    parts = session.initial_parts(3, seed=0, label="seat")
    assert [p.label for p in parts] == ["seat"] * 3
    shapes = session.synthesize(iterations=2, branching=2, seed=0)
    # Each round branches into up to 2 shapes: a round asked for a label hands back only parts
    # of it, fewer when the model offers fewer (with the shipped chair, one second-round branch
    # finds a single legs candidate in 104), so the tree has 3 or 4 leaves, all different.
    assert 3 <= len(shapes) <= 4
    assert all(len(s.parts) == 3 for s in shapes)
    assert len({s.path for s in shapes}) == len(shapes)
    assert {s.path[0] for s in shapes} == {0, 1}  # the first round branched in two
    # the label plan: every training chair has a seat, a back and legs, so a 3-part chair is
    # those (without it, a round could add arms to a chair with no legs)
    assert session.manifest["dataset"]["label_frequency"]["legs"] == 1.0
    assert all(sorted(p.label for p in s.parts) == ["back", "legs", "seat"] for s in shapes)


def test_initial_parts_move_to_real_parts_by_the_priors_bank_pull(session):
    """A bundle whose prior has ``bank_pull`` draws initial parts that share of the way to the
    nearest real part of their label in the bundle's part bank (at 1, onto one); the shipped
    chair (0) draws them as before."""
    import dataclasses

    bank, prior = session.models.part_bank, session.prior
    assert prior.config.bank_pull == 0.0

    def distances() -> np.ndarray:
        parts = session.initial_parts(4, seed=3, resolution=64)
        labels = [session.labels.index(p.label) for p in parts]
        return bank.distance(np.stack([p.latent for p in parts]), np.array(labels))

    old = prior.config
    try:
        drawn = distances()
        prior.config = dataclasses.replace(old, bank_pull=1.0)
        onto = distances()
        prior.config = dataclasses.replace(old, bank_pull=0.5)
        half = distances()
    finally:
        prior.config = old
    assert (drawn > 0.02).all() and (onto < 1e-3).all()
    assert (half <= 0.5 * drawn + 0.01).all()


def test_initial_parts_like_no_real_part_are_drawn_again_with_the_priors_redraw(session):
    """With the prior's ``redraw_unlike``, an initial part the part bank finds like no real
    part of its label (judged on its reconstruction, as candidates are) is drawn again: every
    part then passes, labels stay as asked, and the parts that passed at once are kept as they
    were. The shipped chair's kernel prior (bandwidth 0.25) draws seats like real ones; widened
    to bandwidth 2, some of its draws are unlike any real seat, and those are redrawn."""
    import dataclasses

    from diverse_parts.engine import pipeline

    bank, prior, ae = session.models.part_bank, session.prior, session.models.autoencoder
    assert prior.config.redraw_unlike == 0

    def draw() -> tuple[list, np.ndarray]:
        parts = session.initial_parts(8, seed=1, label="seat")
        z = torch.as_tensor(np.stack([p.latent for p in parts]))
        code = pipeline.reconstruction_code(ae, torch.sigmoid(ae.decode(z)))
        return parts, bank.plausible(code, np.zeros(len(parts), dtype=int))

    old = prior.config
    try:
        _, ok_shipped = draw()
        prior.config = dataclasses.replace(old, bandwidth=2.0)
        drawn, ok_drawn = draw()
        prior.config = dataclasses.replace(old, bandwidth=2.0, redraw_unlike=8)
        redrawn, ok_redrawn = draw()
    finally:
        prior.config = old
    assert ok_shipped.all()
    assert 0 < (~ok_drawn).sum() < 8 and ok_redrawn.all()
    assert all(p.label == "seat" for p in redrawn)
    for a, b, ok in zip(drawn, redrawn, ok_drawn):
        assert np.array_equal(a.latent, b.latent) == bool(ok)
    with pytest.raises(ValueError, match="redraw_unlike"):
        dataclasses.replace(old, redraw_unlike=-1)


def test_a_shape_left_with_a_part_off_is_grown_again(session):
    """The 100th chair of a seed-0 batch (cIMLE with its legs pulled 0.75 of the way to real
    ones, from the kernel prior's start; found by searching the batch's seeds, as the shipped
    model grows few such chairs): its first growth leaves the legs off the rest. Synthesis
    grows the shape again from a derived seed and hands back a whole chair; asked for no
    retries, it hands back the broken one."""
    from diverse_parts.api import shape_seed

    seed = shape_seed(0, 99)
    broken = session.synthesize(iterations=3, seed=seed, model="cimle", retries=0)[0]
    assert broken.attempt == 0 and broken.parts_off() == ["legs"]
    assert broken.faults() == ["legs off the rest"]
    whole = session.synthesize(iterations=3, seed=seed, model="cimle")[0]
    assert whole.attempt >= 1 and whole.parts_off() == [] and whole.faults() == []
    assert {p.label for p in whole.parts} >= {"seat", "back", "legs"}
    assert all(p.scores["gap_voxels"] <= 1 for p in whole.parts[1:])
    with pytest.raises(AssemblyError, match="retries"):
        session.synthesize(iterations=1, seed=seed, retries=-1)


def test_synthesis_keeps_one_of_the_suggestions_a_round_shows_at_random(session):
    """``choose_from`` 4: each round shows 4 suggestions and the automated choice keeps one at
    random (the paper's randomized selection). The part added is one of those the same round,
    played by hand, shows, and over six seeds not always its first; ``choose_from`` 1 keeps
    the first pick of a one-suggestion round, as synthesis always did."""
    from diverse_parts.engine.assembly import Frame
    from diverse_parts.engine.session import round_seed

    def by_hand(start, seed: int, n: int, label: str):
        asm = Assembly([start.as_part()], Frame((0.0, 0.0, 0.0), 1.0))
        return session.suggest(asm, n=n, model="cddpm", seed=round_seed(seed, 0, 0),
                               label=(label,)).suggestions

    picked = []
    for seed in range(6):
        start = session.initial_parts(1, seed=seed, label="seat")[0]
        leaf = session.synthesize(iterations=1, seed=seed, model="cddpm", retries=0,
                                  start=start, choose_from=4)[0]
        added = leaf.parts[1]
        shown = by_hand(start, seed, 4, added.label)
        same = [i for i, s in enumerate(shown) if np.array_equal(s.latent, added.latent)]
        assert len(same) == 1 and np.array_equal(shown[same[0]].verts, added.verts)
        picked.append(same[0])
    assert len(set(picked)) > 1, picked
    first = session.synthesize(iterations=1, seed=0, model="cddpm", retries=0,
                               start=session.initial_parts(1, seed=0, label="seat")[0])[0]
    again = session.synthesize(iterations=1, seed=0, model="cddpm", retries=0, choose_from=1,
                               start=session.initial_parts(1, seed=0, label="seat")[0])[0]
    one = by_hand(first.parts[0], 0, 1, first.parts[1].label)
    assert np.array_equal(first.parts[1].latent, one[0].latent)
    assert np.array_equal(again.parts[1].verts, first.parts[1].verts)
    with pytest.raises(AssemblyError, match="choose_from"):
        session.synthesize(iterations=1, seed=0, choose_from=0)


def test_a_round_can_ask_for_any_of_several_labels(session):
    rnd = session.suggest(Assembly([seat()]), n=6, seed=3, label=("back", "legs"))
    assert rnd.label == ("back", "legs")
    assert {s.label for s in rnd.suggestions} <= {"back", "legs"}
    assert {s.label for s in session.suggest(Assembly([seat()]), n=3, seed=3,
                                             label="arms").suggestions} == {"arms"}
    with pytest.raises(AssemblyError, match="unknown part label 'wings'"):
        session.suggest(Assembly([seat()]), n=2, label=["back", "wings"])


def test_rounds_place_with_the_shipped_refiner(session):
    """The chair bundle ships a placement refiner and rounds use it on the candidates they mesh:
    a bounded correction of the head's (s, t), undone where it would break a filter rule that
    the head's placement kept."""
    import torch

    from diverse_parts.engine import pipeline
    from diverse_parts.engine.models.pcn import prepare_volume
    from diverse_parts.engine.selection import FilterConfig

    models = session.models
    assert models.refiner is not None and models.assembly_aware
    cond = pipeline.condition_on(models, Assembly([seat()]))
    z = pipeline.sample_candidates(models, "cimle", cond.y, 8, torch.Generator().manual_seed(0))
    coarse = prepare_volume(cond.grid)
    *_, s0, t0, _, vox = pipeline.name_and_place(models, z, cond.y, coarse)
    asm32 = coarse[0, 0].numpy() >= 0.5
    refined = pipeline.RefinedPlacements(models, vox, s0, t0, cond.grid, asm32, FilterConfig(),
                                         list(range(8)), batch=4)
    got = [refined(i) for i in range(8)]
    s1 = torch.tensor([g[0] for g in got])
    t1 = torch.tensor(np.stack([g[1] for g in got]), dtype=torch.float32)
    assert refined.kept + refined.rejected == 8 and refined.kept > 0
    moved = (t1 - t0).abs().amax(1) > 0
    assert int(moved.sum()) == refined.kept
    cfg = models.refiner.cfg
    reach = cfg.steps * cfg.max_step
    assert torch.all((s1 / s0).log().abs() <= reach + 1e-5)
    assert torch.all((t1 - t0).abs() <= reach * s1.max() * np.exp(reach) + 1e-5)
    before = refined._rules(list(range(8)), vox, s0, t0)
    after = refined._rules(list(range(8)), vox, s1, t1.float())
    assert not (before & ~after).any()  # no rule the head kept is broken by a kept correction
    rnd = session.suggest(Assembly([seat()]), n=4, model="cimle", seed=0)
    assert rnd.filter_stats["refined"] + rnd.filter_stats["refine_undone"] >= 4


def fuselage() -> PartMesh:
    v, f = cube(size=1.0)
    return PartMesh(v * (0.12, 0.9, 0.12), f, name="fuselage")  # long in y: nose to -Y


def test_rounds_draw_placements_with_the_shipped_sampler(session):
    """The airplane bundle ships a placement sampler (the chair's does not: RESULTS, session
    12): with a round's generator each candidate's placement is one draw around the head's
    (the same for the same seed), without one it is the head's; the draws stay near the head's,
    at the spread real parts show (a few hundredths of the shape)."""
    import torch

    from diverse_parts.engine import pipeline
    from diverse_parts.engine.models.pcn import prepare_volume

    assert session.models.placement_sampler is None
    plane = Session("airplane")
    models = plane.models
    assert models.placement_sampler is not None
    cond = pipeline.condition_on(models, Assembly([fuselage()]))
    z = pipeline.sample_candidates(models, "cimle", cond.y, 16, torch.Generator().manual_seed(0))
    coarse = prepare_volume(cond.grid)
    head = pipeline.name_and_place(models, z, cond.y, coarse)
    a = pipeline.name_and_place(models, z, cond.y, coarse, torch.Generator().manual_seed(3))
    b = pipeline.name_and_place(models, z, cond.y, coarse, torch.Generator().manual_seed(3))
    c = pipeline.name_and_place(models, z, cond.y, coarse, torch.Generator().manual_seed(4))
    assert torch.equal(a[2], b[2]) and torch.equal(a[3], b[3])
    assert not torch.equal(a[3], head[3]) and not torch.equal(a[3], c[3])
    assert np.array_equal(a[0], head[0])  # labels do not depend on placement
    dt = (a[3] - head[3]).abs()
    assert float(dt.max()) < 0.15 and float(dt.mean()) < 0.05
    assert float((a[2] / head[2]).log().abs().max()) < 0.5
    # the same seed gives the same round; without the sampler, the head's placements
    r1 = plane.suggest(Assembly([fuselage()]), n=2, model="cimle", seed=2)
    r2 = plane.suggest(Assembly([fuselage()]), n=2, model="cimle", seed=2)
    assert all(np.array_equal(x.verts, y.verts) for x, y in zip(r1.suggestions, r2.suggestions))
    fixed = Session("airplane", vary_placement=False)
    assert fixed.models.placement_sampler is None
    # what a `generate` record names: the switch, since the bundle has draws to switch off
    assert plane.shape_options() == {} and fixed.shape_options() == {"vary_placement": False}
    r3 = fixed.suggest(Assembly([fuselage()]), n=2, model="cimle", seed=2)
    assert any(not np.allclose(x.translation, y.translation)
               for x, y in zip(r1.suggestions, r3.suggestions))


def test_an_asked_label_is_never_swapped_for_another(session):
    """A round asked for a label hands back only parts of that label: a rare one draws more
    candidate batches (MDN names ~1 in 16 seat-conditioned candidates arms), and a label the
    model never offers is a clear error, not a back or legs in its place."""
    from diverse_parts.engine.pipeline import NoPartError

    rnd = session.suggest(Assembly([seat()]), n=8, model="mdn", seed=0, label="arms")
    assert rnd.suggestions and {s.label for s in rnd.suggestions} == {"arms"}
    assert rnd.filter_stats["candidates"] > 8 * 4  # the first batch alone held too few arms
    with pytest.raises(NoPartError, match="offered no back part"):
        session.suggest(Assembly([seat()]), n=4, model="cgan", seed=0, label="back")


def test_parts_go_to_their_side_of_the_seat(session):
    """The chair bundle's manifest records that arms and backs sit above the seat and legs
    below it in every training chair; a round ranks a candidate on the wrong side with those
    that break a placement rule: cIMLE and cDDPM rounds show none, and MDN's (which names
    leg-like parts arms) shows its wrong-side arms only after any on the right side."""
    above = session.models.label_above
    assert "seat" in above["arms"] and "seat" in above["back"] and "legs" in above["seat"]
    for label, model in (("arms", "cimle"), ("legs", "cddpm"), ("back", "cimle"),
                         ("arms", "mdn")):
        rnd = session.suggest(Assembly([seat()]), n=4, model=model, seed=1, label=label)
        seat_z = rnd.cond.present_heights["seat"][0]
        wrong = [s.scores["misordered"] for s in rnd.suggestions]
        assert wrong == sorted(wrong)
        assert model == "mdn" or not any(wrong)
        for s, w in zip(rnd.suggestions, wrong):
            assert (s.translation[2] > seat_z) == ((label != "legs") != w)


def test_candidates_are_sharpened_by_the_psns_factor(session):
    """A round's candidates are the PSN's samples pushed towards 0 and 1 by its config's
    sharpen factor (1: as sampled), so fewer code entries sit between the corners."""
    import torch

    from diverse_parts.engine import pipeline
    from diverse_parts.engine.models.psn import sharpen_codes

    models = session.models
    cond = pipeline.condition_on(models, Assembly([seat()]))
    psn = models.psns["cimle"]
    raw = psn.sample(cond.y, 32, torch.Generator().manual_seed(0))[0].clamp(0, 1)
    old, old_pull = psn.config.sharpen, psn.config.bank_pull_by_label
    psn.config.bank_pull_by_label = {}  # the shipped chair cIMLE pulls its legs; sharpen alone
    try:
        for k in (1.0, 2.5):
            psn.config.sharpen = k
            z = pipeline.sample_candidates(models, "cimle", cond.y, 32, torch.Generator().manual_seed(0))
            assert torch.allclose(z, sharpen_codes(raw, k))
        mid = lambda x: float(((x > 0.1) & (x < 0.9)).float().mean())  # noqa: E731
        assert mid(z) < mid(raw)
    finally:
        psn.config.sharpen, psn.config.bank_pull_by_label = old, old_pull


def test_candidates_move_towards_the_nearest_real_part_by_the_bank_pull(session):
    """With ``bank_pull`` a, each (sharpened) candidate moves the share a of the way to the
    nearest bank code of the label the classifier gives it; 0 leaves it as sampled. So its
    distance to that label's real parts shrinks at least by the factor 1 - a."""
    import torch

    from diverse_parts.engine import pipeline

    models = session.models
    bank = models.part_bank
    cond = pipeline.condition_on(models, Assembly([seat()]))
    psn = models.psns["cddpm"]
    old = psn.config.bank_pull
    try:
        draw = lambda: pipeline.sample_candidates(  # noqa: E731
            models, "cddpm", cond.y, 32, torch.Generator().manual_seed(0))
        psn.config.bank_pull = 0.0
        raw = draw()
        labels = models.classifier(raw).argmax(1).numpy()
        d_raw, near = bank.nearest(raw, labels)
        psn.config.bank_pull = 0.5
        pulled = draw()
        assert torch.allclose(pulled, raw + 0.5 * (near - raw), atol=1e-6)
        d_pulled = bank.distance(pulled, labels)
        assert (d_pulled <= 0.5 * d_raw + 1e-6).all() and d_pulled.mean() < d_raw.mean()
        # a label given its own share: its codes move by that share, the others by bank_pull
        common = np.bincount(labels).argmax()
        psn.config.bank_pull_by_label = {models.labels[common]: 0.0}
        mixed = draw()
        own = torch.as_tensor(labels == common)
        assert own.any() and (~own).any()
        assert torch.allclose(mixed[own], raw[own], atol=1e-6)
        assert torch.allclose(mixed[~own], pulled[~own], atol=1e-6)
    finally:
        psn.config.bank_pull = old
        psn.config.bank_pull_by_label = {}
