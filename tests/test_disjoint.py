"""Disjoint parts (the paper's data: one part per voxel): what a part keeps of itself, what the
dataset stores, and how far its necks overlap their bodies in the shape grid."""
from __future__ import annotations

import numpy as np
import pytest

from diverse_parts.engine.meshing import is_watertight, signed_volume
from diverse_parts.engine.voxelize import voxelize
from tests.test_dataset import box
from weights_tools.dataset import load_dataset, preprocess
from weights_tools.disjoint import PartSwallowed, disjoint_parts
from weights_tools.shapes import Part, Shape


def overlap_share(a, b, res: int = 64) -> float:
    """Share of mesh ``a``'s cells (shape grid [-1, 1]^3) inside mesh ``b``."""
    ga = voxelize(*a, res, -1.0, 1.0)
    gb = voxelize(*b, res, -1.0, 1.0)
    return float((ga & gb).sum() / ga.sum())


def test_a_part_keeps_what_lies_outside_the_parts_before_it():
    body = box((-0.5, -0.5, -0.5), (0.5, 0.5, 0.5))
    neck = box((-0.1, -0.1, 0.3), (0.1, 0.1, 0.9))  # a third of it sunk into the body
    assert overlap_share(neck, body) > 0.3
    kept_body, kept_neck = disjoint_parts([body, neck], ranks=[0, 1], res=64)
    assert np.array_equal(kept_body[0], body[0])  # the first part keeps all of itself
    assert is_watertight(kept_neck[1])
    assert overlap_share(kept_neck, body) < 0.02
    # what is left is the part above the body: 0.4 of 0.6 of its height, and where it was
    assert signed_volume(*kept_neck) == pytest.approx(0.2 * 0.2 * 0.4, rel=0.08)
    lo, hi = kept_neck[0].min(0), kept_neck[0].max(0)
    assert lo[2] == pytest.approx(0.5, abs=0.02) and hi[2] == pytest.approx(0.9, abs=0.02)
    # the ranks decide, not the order of the list
    kept_neck2, kept_body2 = disjoint_parts([neck, body], ranks=[1, 0], res=64)
    assert np.array_equal(kept_neck2[0], kept_neck[0])
    assert np.array_equal(kept_body2[0], body[0])


def test_the_dataset_command_refuses_to_cut_pqnet_parts(tmp_path, capsys):
    from weights_tools.dataset_cli import main

    with pytest.raises(SystemExit) as e:
        main(["--category", "chair", "--from-pqnet", str(tmp_path), "--out",
              str(tmp_path / "d"), "--disjoint"])
    assert e.value.code == 2 and "disjoint already" in capsys.readouterr().err


def test_parts_that_only_touch_keep_their_meshes():
    seat = box((-0.5, -0.5, 0.0), (0.5, 0.5, 0.2))
    back = box((-0.5, 0.3, 0.2), (0.5, 0.5, 0.9))  # stands on the seat
    kept = disjoint_parts([seat, back], ranks=[0, 1], res=64)
    assert np.array_equal(kept[1][0], back[0]) and np.array_equal(kept[1][1], back[1])


def test_a_part_wholly_inside_another_is_an_error_and_its_shape_is_skipped(tmp_path):
    body = box((-0.5, -0.5, -0.5), (0.5, 0.5, 0.5))
    inner = box((-0.1, -0.1, -0.1), (0.1, 0.1, 0.1))
    with pytest.raises(PartSwallowed, match="part 1"):
        disjoint_parts([body, inner], ranks=[0, 1], res=64)
    swallowed = Shape("swallowed", "guitar", [Part("body", *body), Part("neck", *inner)])
    fine = Shape("fine", "guitar", [Part("body", *body),
                                    Part("neck", *box((-0.1, -0.1, 0.3), (0.1, 0.1, 0.9)))])
    s = preprocess([swallowed, fine], "guitar", tmp_path, samples=256, progress=False,
                   disjoint=True)
    assert s.n_shapes == 1 and any("swallowed" in w and "wholly inside" in w
                                   for w in s.warnings)


def test_a_disjoint_guitar_dataset_has_necks_that_stop_at_the_body(tmp_path):
    """Procedural necks are sunk into their bodies; cut, they overlap them by under 1 % of
    their cells in the 64^3 shape grid, and the shape's cells stay the same."""
    procedural = pytest.importorskip("weights_tools.procedural")
    shapes = procedural.generate_many("guitar", 3, seed=0)
    plain, cut = tmp_path / "plain", tmp_path / "cut"
    preprocess(shapes, "guitar", plain, samples=256, progress=False)
    preprocess(shapes, "guitar", cut, samples=256, progress=False, disjoint=True)
    a, b = load_dataset(plain), load_dataset(cut)
    assert b.meta["disjoint"] is True and "disjoint" not in a.meta
    assert a.meta["hash"] != b.meta["hash"]
    for d, lo, hi in ((a, 0.05, 1.0), (b, 0.0, 0.01)):
        for i in range(len(d)):
            body, neck, _ = d.parts_of_shape(i)
            g = d.placed_grids([body, neck])
            share = (g[0] & g[1]).sum() / g[1].sum()
            assert lo <= share <= hi, (d.meta.get("disjoint"), i, share)
    for i in range(len(a)):
        ua = a.placed_grids(list(a.parts_of_shape(i))).any(0)
        ub = b.placed_grids(list(b.parts_of_shape(i))).any(0)
        assert (ua ^ ub).sum() <= 0.01 * ua.sum()
