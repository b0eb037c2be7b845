"""Part types of procedural data: regenerated from the generator's seed, refused for data that
is not the generator's, and the figures the evaluation reports from them."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from weights_tools import evaluate as E
from weights_tools import part_types as PT
from weights_tools.dataset import load_dataset, preprocess
from weights_tools.procedural import PART_TYPES, derive_seed, generate, generate_many

ROOT = Path(__file__).resolve().parents[1]
WEIGHTS = ROOT / "diverse_parts" / "weights" / "chair"


@pytest.fixture(scope="module")
def chairs(tmp_path_factory):
    out = tmp_path_factory.mktemp("types") / "chair"
    preprocess(generate_many("chair", 12, seed=3), "chair", out, source="procedural",
               resolution=64, samples=256, seed=3, progress=False)
    return load_dataset(out)


def test_types_are_the_generators_parameters_of_each_shape(chairs):
    types, note = PT.dataset_types(chairs)
    assert types is not None and "leg_type" in note
    assert set(types) == set(range(len(chairs)))
    for sh, t in types.items():
        params = generate("chair", derive_seed(3, PT.shape_index_of(chairs.names[sh]))).params
        labels = {chairs.label_name(p) for p in chairs.parts_of_shape(sh)}
        assert set(t) == labels  # every chair label is typed, and only the labels it has
        assert t == {lb: params[k] for lb, k in PART_TYPES["chair"].items() if lb in labels}
    assert len({t["legs"] for t in types.values()}) > 1  # a real mix, not one constant


def test_data_that_is_not_the_generators_has_no_types(tmp_path):
    shapes = generate_many("chair", 12, seed=3)
    # the same shapes recorded under another seed: regenerated shapes differ in their labels
    preprocess(shapes, "chair", tmp_path / "seed4", source="procedural", resolution=64,
               samples=64, seed=4, progress=False)
    types, note = PT.dataset_types(load_dataset(tmp_path / "seed4"))
    assert types is None and "is not the generator's (seed 4)" in note
    preprocess(shapes[:6], "chair", tmp_path / "imported", source="obj", resolution=64,
               samples=64, seed=3, progress=False)
    types, note = PT.dataset_types(load_dataset(tmp_path / "imported"))
    assert types is None and "carry no part types" in note


def test_training_parts_are_typed_as_themselves_through_their_own_codes(chairs):
    import torch

    from diverse_parts.engine import pipeline

    types, _ = PT.dataset_types(chairs)
    session = E.open_session("chair", WEIGHTS)
    index = PT.type_index(session.models, chairs, types)
    assert set(index.codes) == {"seat", "back", "legs", "arms"}
    train = {int(s) for s in chairs.train_shapes}
    for lb, codes in index.codes.items():
        idx = [p for sh in sorted(train) for p in chairs.parts_of_shape(sh)
               if chairs.label_name(p) == lb]
        assert len(codes) == len(idx) == len(index.types[lb])
        with torch.no_grad():
            z = pipeline.encode(session.models, chairs.part_grids(np.array(idx))).numpy()
        got = [index.type_of(lb, zi) for zi in z]
        assert got == [types[int(chairs.shape_index[p])][lb] for p in idx]
    assert index.type_of("cushion", z[0]) is None  # an untyped label is left out
    # held-out parts typed through their nearest training code: each label measured, and the
    # training split itself typed as it was made (every part is its own nearest)
    test_acc = PT.typing_accuracy(session.models, chairs, index, chairs.test_shapes)
    assert set(test_acc) == set(index.codes) and all(0 <= a <= 100 for a in test_acc.values())
    assert PT.typing_accuracy(session.models, chairs, index, chairs.train_shapes) == \
        {lb: 100.0 for lb in index.codes}
    # left out, each training part is typed as its nearest other one, a part of its label
    left = index.left_out_types()
    assert set(left) == train and all(set(left[sh]) == set(types[sh]) for sh in train)
    for lb, codes in index.codes.items():
        for j, sh in enumerate(index.owners[lb]):
            d = np.linalg.norm(codes - codes[j], axis=1)
            d[j] = np.inf
            assert left[sh][lb] == index.types[lb][int(d.argmin())]
    assert index.types_of([("legs", index.codes["legs"][0]), ("cushion", z[0])]) == \
        {"legs": index.types["legs"][0]}


def test_type_figures_on_hand_made_types():
    train = [{"legs": "round"}, {"legs": "support"}, {"legs": "round"}, {"legs": "support"}]
    train_nn = [{"legs": "round"}, {"legs": "round"}, {"legs": "round"}, {"legs": "support"}]
    synth = [{"legs": "round"}, {"legs": "round"}, {"legs": "round"}, {}]  # one without legs
    synth_nn = [{"legs": "round"}, {"legs": "support"}, {"legs": "round"}, {"legs": "round"}]
    f = PT.type_figures(synth, synth_nn, train, train_nn)["legs"]
    assert f["shares"] == {"round": 100.0}
    assert f["training_shares"] == {"round": 50.0, "support": 50.0}
    assert f["tv_pct"] == pytest.approx(50.0) and f["typed"] == 3
    assert f["same_type_nearest_pct"] == pytest.approx(200 / 3) and f["pairs"] == 3
    assert f["training_same_type_nearest_pct"] == pytest.approx(75.0)
    same = PT.type_figures(train, train_nn, train, train_nn)["legs"]
    assert same["tv_pct"] == 0.0  # the training set against itself
    assert same["same_type_nearest_pct"] == same["training_same_type_nearest_pct"]


def test_box_shares_are_each_parts_sides_in_the_whole_shapes_box():
    boxes = PT.mesh_boxes([("seat", np.array([[0, 0, 4], [4, 2, 5]], float)),
                           ("legs", np.array([[1, 0, 0], [3, 2, 4]], float))])
    s = PT.box_shares(boxes)
    assert np.allclose(s["seat"], [1.0, 1.0, 0.2]) and np.allclose(s["legs"], [0.5, 1.0, 0.8])
    train = [{"legs": "office"}, {"legs": "office"}, {"legs": "basic"}]
    tb = [{"legs": np.array([1.0, 1.0, 0.5])}, {"legs": np.array([0.8, 0.6, 0.5])},
          {"legs": np.array([0.9, 0.9, 0.4])}]
    synth, sb = [{"legs": "office"}], [{"legs": np.array([0.5, 0.5, 0.5])}]
    f = PT.type_figures(synth, train[:1], train, train, sb, tb)["legs"]
    assert f["training_box"] == {"basic": pytest.approx([0.9, 0.9, 0.4]),
                                 "office": pytest.approx([0.9, 0.8, 0.5])}
    assert f["box"] == {"office": pytest.approx([0.5, 0.5, 0.5])}  # no basic legs drawn
    assert "box" not in PT.type_figures(synth, train[:1], train, train)["legs"]
