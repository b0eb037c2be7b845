"""reroll-check: one label's part of real shapes rerolled by a PSN, scored as the evaluation
scores the training set (shipped chair weights, a small fresh procedural dataset)."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from weights_tools import evaluate as E
from weights_tools import metrics as M
from weights_tools import reroll_check as RC
from weights_tools.dataset import load_dataset, preprocess

ROOT = Path(__file__).resolve().parents[1]
WEIGHTS = ROOT / "diverse_parts" / "weights" / "chair"


def test_code_spread_is_the_rms_distance_to_the_mean():
    assert RC.code_spread(np.array([[0.0, 0.0], [2.0, 0.0]])) == 1.0
    assert RC.code_spread(np.array([[1.0, 2.0, 3.0]] * 5)) == 0.0
    assert RC.code_spread(np.zeros((1, 3))) == 0.0


def test_reroll_check_rerolls_one_label_and_scores_like_the_training_draws(tmp_path):
    from weights_tools.procedural import generate_many

    data = tmp_path / "chair"
    preprocess(generate_many("chair", 10, seed=4), "chair", data, source="procedural",
               resolution=64, samples=256, seed=4, progress=False)
    bundle = tmp_path / "weights" / "chair"
    shutil.copytree(WEIGHTS, bundle)
    out = tmp_path / "reroll.json"
    rc = RC.main(["--category", "chair", "--weights", str(bundle), "--data", str(data),
                  "--psn", "cimle", "--label", "back", "--shapes", "3", "--n", "2",
                  "--draw", "3", "--decoded", "--json", str(out), "--quiet"])
    assert rc == 0
    r = json.loads(out.read_text())
    assert set(r["rows"]) == {"real", "decoded", "back"} and r["shapes"] == 3 and r["test_shapes"] == 2

    ds = load_dataset(data)
    shapes = np.asarray(ds.train_shapes)[:3]
    with_back = [s for s in shapes if "back" in {ds.label_name(p) for p in ds.parts_of_shape(int(s))}]
    row = r["rows"]["back"]
    assert row["rerolled"] + row["failed"] == len(with_back) > 0
    # a draw as large as the pool is the pool itself: the real row is the real shapes' COV
    ref = E.test_points(ds, np.asarray(ds.test_shapes)[:2])
    real = np.stack(RC.real_points(ds, shapes))
    d = M.chamfer_matrix(real, ref)
    # the mean of equal draws can differ from one of them in the last bit only
    assert r["rows"]["real"]["draws"]["cov_pct"]["mean"] == pytest.approx(100 * M.coverage(d), rel=1e-12)
    assert r["rows"]["real"]["draws"]["mmd_e3"]["mean"] == pytest.approx(1e3 * M.mmd(d), rel=1e-12)
    assert r["rows"]["real"]["draws"]["pool"] == 3

    # the decoded row: the same shapes, every part re-made by the implicit decoder in place
    session = E.open_session("chair", bundle)
    dec = np.stack(RC.decoded_points(session, ds, shapes, progress=False))
    assert dec.shape == real.shape and not np.array_equal(dec, real)
    dd = M.chamfer_matrix(dec, ref)
    assert r["rows"]["decoded"]["draws"]["mmd_e3"]["mean"] == pytest.approx(1e3 * M.mmd(dd), rel=1e-12)
    # a decoded chair stays near its real self: nearer than to any other training chair
    self_cd = M.chamfer_matrix(dec, real)
    assert (np.argmin(self_cd, axis=1) == np.arange(len(shapes))).all()

    # the rerolled shapes are the real ones but for the back; a shape without one is as it was
    pts, info = RC.reroll_label(session, ds, shapes, "back", "cimle",
                                progress=False)
    assert info["rerolled"] == row["rerolled"] and info["failed"] == 0
    for k, s in enumerate(shapes):
        assert np.array_equal(pts[k], real[k]) == (s not in with_back)
    if info["rerolled"] >= 2:
        assert info["code_spread"]["real"] > 0 and info["code_spread"]["suggested"] > 0
    # --psn own: the round is handed each back's own code, so the suggestions' codes are the
    # real ones; placed by the round, the shapes still differ from the real ones
    own_pts, own_info = RC.reroll_label(session, ds, shapes, "back", RC.OWN, progress=False)
    assert own_info["rerolled"] == len(with_back) and RC.OWN not in session.models.psns
    assert own_info["code_spread"]["suggested"] == pytest.approx(
        own_info["code_spread"]["real"], rel=1e-6)
    for k, s in enumerate(shapes):
        assert np.array_equal(own_pts[k], real[k]) == (s not in with_back)
    assert "| back rerolled |" in RC.table(r) and "| real |" in RC.table(r)
    assert "| real, every part decoded |" in RC.table(r)
    with pytest.raises(SystemExit, match="unknown label"):
        RC.main(["--category", "chair", "--weights", str(bundle), "--data", str(data),
                 "--label", "wheels", "--shapes", "1", "--quiet"])
