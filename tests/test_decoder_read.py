"""``python -m weights_tools decoder-read`` on the shipped chair bundle and fresh procedural
chairs: the add-on's coarse-to-fine read of the decoder gives the dense read's voxels, for a
fraction of its points."""
from __future__ import annotations

import json

from weights_tools import decoder_read
from weights_tools.__main__ import COMMANDS
from weights_tools.dataset import preprocess
from weights_tools.procedural import generate_many

from tests.test_evaluate import WEIGHTS


def test_coarse_to_fine_read_matches_the_dense_read(tmp_path):
    data = tmp_path / "chair"
    preprocess(generate_many("chair", 8, seed=5), "chair", data, source="procedural",
               resolution=64, samples=256, seed=5, progress=False)
    out = tmp_path / "read.json"
    assert "decoder-read" in COMMANDS
    assert decoder_read.main(["--category", "chair", "--weights", str(WEIGHTS), "--data",
                              str(data), "--parts", "3", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["parts"] == 3 and r["iou"]["dense"] > 0.3
    assert r["voxels_differing"] <= 2 * r["parts"]
    assert abs(r["iou"]["dense"] - r["iou"]["coarse_to_fine"]) < 1e-3
    assert 0 < r["points_fraction"] < 0.5
    assert decoder_read.main(["--category", "chair", "--weights", str(WEIGHTS), "--data",
                              str(tmp_path / "missing")]) == 1
