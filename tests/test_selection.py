"""Diverse selection: filters fire on what they should, duplicates are removed."""
import numpy as np
import pytest

from diverse_parts.engine.selection import (CandidateScores, FilterConfig, misordered,
                                            overlap_limits, placement_scores, select_diverse)


def scores(m, overlap=None, contact=None, volume=None):
    return CandidateScores(overlap=np.zeros(m) if overlap is None else np.asarray(overlap),
                           contact=np.ones(m, bool) if contact is None else np.asarray(contact),
                           volume=np.full(m, 100) if volume is None else np.asarray(volume))


def test_planted_duplicate_is_removed():
    rng = np.random.default_rng(0)
    z = rng.random((6, 128))
    z[3] = z[1] + 1e-4  # a near-copy of candidate 1
    chosen, stats = select_diverse(z, 5, scores(6), FilterConfig())
    assert stats.duplicate == 1
    assert not {1, 3} <= set(chosen)
    assert len(chosen) == 5 and stats.fallback == 0


def test_overlap_floating_and_empty_filters():
    z = np.random.default_rng(1).random((5, 128))
    sc = scores(5, overlap=[0.0, 0.9, 0.0, 0.0, 0.0], contact=[1, 1, 0, 1, 1],
                volume=[10, 10, 10, 0, 10])
    chosen, stats = select_diverse(z, 2, sc, FilterConfig())
    assert (stats.overlap, stats.floating, stats.empty) == (1, 1, 1)
    assert set(chosen) == {0, 4}


def test_fallback_never_returns_empty_parts():
    z = np.random.default_rng(2).random((4, 128))
    sc = scores(4, overlap=[0.9, 0.9, 0.9, 0.0], volume=[10, 10, 10, 0])
    chosen, stats = select_diverse(z, 3, sc, FilterConfig())
    assert 3 not in chosen and len(chosen) == 3 and stats.fallback == 3


def test_farthest_point_prefers_distinct_and_respects_existing():
    z = np.array([[0.0] * 4, [0.01] * 4, [1.0] * 4, [0.5] * 4])
    chosen, _ = select_diverse(z, 2, scores(4), FilterConfig(min_latent_distance=0.001))
    assert chosen == [0, 2]
    chosen, _ = select_diverse(z, 1, scores(4), FilterConfig(min_latent_distance=0.001),
                               existing=np.array([[0.0] * 4, [1.0] * 4]))
    assert chosen == [3]


def test_meshing_order_looks_for_an_unshown_label_while_one_passes():
    from types import SimpleNamespace

    from diverse_parts.engine.pipeline import label_spread_order

    names = ["back", "back", "legs", "back", "arms", "arms"]
    ranking = [0, 1, 3, 2, 4, 5]           # candidate 5 is past ``passing`` (fails a filter)
    shown: list = []
    order = []
    for rank, i in label_spread_order(ranking, 5, names, shown, n=4):
        order.append(i)
        if i != 2:                          # legs come out held back / empty: not shown
            shown.append(SimpleNamespace(label=names[i]))
        if len(shown) == 4:
            break
    # first as ranked; then the unshown legs (held), then arms; then the ranking again
    assert order == [0, 2, 4, 1, 3]
    # nothing moves before a suggestion is in, and with n = 1 the order is the ranking's
    assert [i for _, i in label_spread_order(ranking, 5, names, [], n=1)] == ranking


def test_held_parts_come_before_implausible_and_failing_ones():
    """Ranks 0-1 pass and are like real parts, 2-3 pass but are like none, 4-6 fail a rule
    (candidate 5, rank 4, on the wrong side of the assembly): the held parts' turn (None) comes
    once the plausible ones are meshed, and the wrong-side one is meshed last of all."""
    from diverse_parts.engine.pipeline import meshing_order

    ranking = [6, 2, 0, 1, 5, 3, 4]
    wrong = np.zeros(7, bool)
    wrong[5] = True
    wrong[0] = True  # passing: wrong side matters only for the failing ones
    got = list(meshing_order(ranking, 2, 4, wrong, ["legs"] * 7, [], n=1))
    assert got == [(0, 6), (1, 2), None, (2, 0), (3, 1), (5, 3), (6, 4), (4, 5)]
    # with nothing like no real part (no bank), the held parts wait for every failing one
    got = list(meshing_order(ranking, 4, 4, wrong, ["legs"] * 7, [], n=1))
    assert got == [(0, 6), (1, 2), (2, 0), (3, 1), None, (5, 3), (6, 4), (4, 5)]


def test_placement_scores_measure_overlap_and_contact():
    asm = np.zeros((8, 8, 8), bool)
    asm[:4] = True
    placed = np.zeros((3, 8, 8, 8))
    placed[0, 2:6] = 1.0   # half inside the assembly
    placed[1, 4:6] = 1.0   # touching
    placed[2, 7:] = 1.0    # away from it
    sc = placement_scores(placed, asm, FilterConfig())
    assert np.allclose(sc.overlap, [0.5, 0.0, 0.0])
    assert list(sc.contact) == [True, True, False]


def test_a_candidate_within_the_snaps_reach_is_not_floating():
    """A gap of two voxels at 32^3 is four at 64^3, which the mesh snap closes: such a
    candidate touches for the filters while the snap is on, and floats with the snap off."""
    asm = np.zeros((12, 12, 12), bool)
    asm[:4] = True
    placed = np.zeros((2, 12, 12, 12))
    placed[0, 6:8] = 1.0   # gap of two voxels (4, 5)
    placed[1, 7:9] = 1.0   # gap of three
    assert FilterConfig().contact_reach() == 3
    assert list(placement_scores(placed, asm, FilterConfig()).contact) == [True, False]
    off = FilterConfig(snap_voxels=0)
    assert off.contact_reach() == 1
    assert list(placement_scores(placed, asm, off).contact) == [False, False]


def test_fallback_prefers_the_wanted_label_over_placement():
    rng = np.random.default_rng(1)
    z = rng.random((6, 8))
    # candidates 0-2 have the wanted label but float; 3-5 touch the assembly with another label
    sc = scores(6, contact=[False, False, False, True, True, True])
    allowed = np.array([True, True, True, False, False, False])
    chosen, stats = select_diverse(z, 2, sc, FilterConfig(), allowed=allowed)
    assert stats.kept == 0 and stats.fallback == 2
    assert set(chosen) <= {0, 1, 2}


def test_a_label_whose_real_parts_overlap_gets_its_own_limit():
    """Wings pass through a fuselage: a bundle's learned limit for them lets a wing overlapping
    by 0.3 through, while the same overlap still drops a part of a label without one, and a
    learned limit below the fixed one never makes the filter stricter."""
    cfg = FilterConfig()
    limits = overlap_limits(["wings", "tail", "body"], {"wings": 0.42, "body": 0.05}, cfg)
    assert np.allclose(limits, [0.42, cfg.max_overlap, cfg.max_overlap])
    z = np.random.default_rng(3).random((3, 16))
    sc = scores(3, overlap=[0.3, 0.3, 0.1])
    sc.limit = limits
    chosen, stats = select_diverse(z, 3, sc, cfg)
    assert stats.overlap == 1 and stats.kept == 2 and chosen[-1] == 1  # the tail: fallback
    sc.limit = None  # without learned limits both 0.3 overlaps fail
    _, stats = select_diverse(z, 3, sc, cfg)
    assert stats.overlap == 2


class _TwoBoxes:
    """Dataset double: one training shape, a body box and a wing box half inside it."""
    labels = ("body", "wings")
    train_shapes = np.array([0])

    def __init__(self):
        g = np.zeros((2, 64, 64, 64), bool)
        g[0, 24:40, 16:48, 24:40] = True   # body
        g[1, 8:40, 28:36, 28:32] = True    # wing: x 8..40, half of it (24..40) in the body
        self.grids = g

    def parts_of_shape(self, i):
        return range(0, 2)

    def placed_grids(self, idx):
        return self.grids[np.asarray(idx)]

    def label_name(self, p):
        return self.labels[p]


def test_part_overlap_is_what_the_filter_measures_on_real_parts():
    from weights_tools.train import part_overlap

    got = part_overlap(_TwoBoxes())
    body, wing = _TwoBoxes().grids
    assert got["wings"] == pytest.approx(0.5, abs=1e-4)
    assert got["body"] == pytest.approx((body & wing).sum() / body.sum(), abs=1e-4)


def test_a_part_on_the_wrong_side_of_the_assembly_is_misordered():
    """Arms sit above a seat and legs below it in the training split: arms under the seat, legs
    over it and arms above the back they must stay under are misordered; a label with no rule,
    or a rule about a label the assembly lacks, never is."""
    above = {"arms": ["seat"], "back": ["seat", "arms"], "seat": ["legs"]}
    present = {"seat": [0.0]}
    got = misordered(["arms", "arms", "legs", "legs", "back", "wings"],
                     [0.1, -0.1, -0.2, 0.05, -0.3, -0.4], present, above)
    assert got.tolist() == [False, True, False, True, True, False]
    # with a back present, arms must be between the seat and the back's centre
    got = misordered(["arms", "arms"], [0.1, 0.3], {"seat": [0.0], "back": [0.2]}, above)
    assert got.tolist() == [False, True]
    assert not misordered(["arms"], [-0.5], {}, above).any()  # nothing to be above yet


def test_a_misordered_candidate_is_shown_only_when_nothing_else_is_left():
    z = np.random.default_rng(4).random((4, 16))
    sc = scores(4)
    sc.misordered = np.array([True, False, False, True])
    chosen, stats = select_diverse(z, 2, sc, FilterConfig())
    assert stats.order == 2 and set(chosen) == {1, 2} and stats.fallback == 0
    # too few pass: a misordered candidate comes after one that only overlaps too much
    sc.overlap = np.array([0.0, 0.9, 0.0, 0.0])
    chosen, stats = select_diverse(z, 3, sc, FilterConfig())
    assert chosen[0] == 2 and chosen[1] == 1 and chosen[2] in (0, 3) and stats.fallback == 2


def test_a_suggestion_says_why_it_may_look_wrong():
    """``Suggestion.caveats``: one phrase per failed check, from the scores a round records;
    nothing for a part that passed, nor for an initial part (no scores)."""
    from diverse_parts.engine.pipeline import Suggestion

    def sug(**scores):
        return Suggestion(np.zeros((3, 3)), np.zeros((1, 3), int), "legs", 1.0, np.zeros(4),
                          1.0, np.zeros(3), scores)

    ok = dict(overlap=0.05, overlap_limit=0.15, contact=True, misordered=False, gap_voxels=1.0,
              detached_pieces=0, passed=True, wanted=True, plausible=True)
    assert sug().caveats() == [] and sug(**ok).caveats() == []
    assert sug(**{**ok, "plausible": False}).caveats() == ["unlike any real legs"]
    assert sug(**{**ok, "gap_voxels": 2.5}).caveats() == ["off the assembly"]
    assert sug(**{**ok, "detached_pieces": 1}).caveats() == ["off the assembly"]
    assert sug(**{**ok, "overlap": 0.23, "passed": False}).caveats() == ["23 % inside the assembly"]
    assert sug(**{**ok, "misordered": True, "passed": False}).caveats() == [
        "on the wrong side of the assembly"]
    assert sug(**{**ok, "wanted": False, "passed": False}).caveats() == [
        "the assembly already has its legs"]
    assert sug(**{**ok, "passed": False}).caveats() == ["much like another suggestion"]
    # touched only once snapped onto the assembly: shown as a fallback, but nothing is wrong
    assert sug(**{**ok, "passed": False, "contact": False}).caveats() == []
