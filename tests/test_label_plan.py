"""Label plans for automated synthesis: which labels a synthesized shape grows into."""
import collections

import numpy as np
import pytest

from diverse_parts.engine import label_plan

CHAIR = {"seat": 1.0, "back": 1.0, "legs": 1.0, "arms": 0.67}


def draws(start, size, freq, n=200):
    return collections.Counter(label_plan.label_set(start, size, freq, np.random.default_rng(k))
                               for k in range(n))


def test_labels_every_training_shape_has_come_before_optional_ones():
    # a 3-part chair is a seat, a back and legs (never arms without legs), in label order
    assert draws("seat", 3, CHAIR) == {("seat", "back", "legs"): 200}
    assert draws("seat", 4, CHAIR) == {("seat", "back", "legs", "arms"): 200}
    # size is clipped to [1, number of labels]
    assert draws("seat", 9, CHAIR, 5) == {("seat", "back", "legs", "arms"): 5}
    assert draws("back", 0, CHAIR, 5) == {("back",): 5}


def test_sets_are_drawn_by_their_training_frequencies():
    # with a and b always present, the third label is c or d in proportion p_c (1-p_d) : p_d (1-p_c)
    freq = {"a": 1.0, "b": 1.0, "c": 0.8, "d": 0.2}
    got = draws("a", 3, freq, 400)
    assert set(got) <= {("a", "b", "c"), ("a", "b", "d")}
    want = 0.8 * 0.8 / (0.8 * 0.8 + 0.2 * 0.2)  # 0.94
    assert got[("a", "b", "c")] / 400 == pytest.approx(want, abs=0.04)
    # two optional labels of equal frequency: both sets occur
    got = draws("a", 2, {"a": 1.0, "x": 0.5, "y": 0.5}, 200)
    assert set(got) == {("a", "x"), ("a", "y")} and min(got.values()) > 60
    with pytest.raises(KeyError, match="'z' has no frequency"):
        label_plan.label_set("z", 2, CHAIR, np.random.default_rng(0))


def test_missing_lists_the_planned_labels_still_to_grow():
    plan = ("seat", "back", "legs")
    assert label_plan.missing(plan, {"seat"}) == ("back", "legs")  # either may come next
    assert label_plan.missing(plan, {"legs", "seat"}) == ("back",)
    assert label_plan.missing(plan, {"seat", "back", "legs", "arms"}) == ()


def test_frequency_of_manifest():
    man = {"labels": ["seat", "back"], "dataset": {"label_frequency": {"back": 0.9, "seat": 1.0}}}
    assert label_plan.frequency_of(man) == {"seat": 1.0, "back": 0.9}  # in label order
    assert label_plan.frequency_of({"labels": ["seat"], "dataset": {}}) is None
    # frequencies of another label set (a stale manifest) are not used
    assert label_plan.frequency_of({**man, "labels": ["seat", "legs"]}) is None


def test_a_size_that_must_leave_out_a_certain_label_still_draws():
    # three labels every shape has, two asked for: one of them is left out, each as often
    got = draws("seat", 2, {"seat": 1.0, "back": 1.0, "legs": 1.0, "arms": 0.3}, 200)
    assert set(got) == {("seat", "back"), ("seat", "legs")} and min(got.values()) > 60
