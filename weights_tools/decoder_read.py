"""``python -m weights_tools decoder-read``: does the add-on's coarse-to-fine read of the implicit
decoder give the voxels that reading every 64^3 centre gives, on a bundle's test parts?

The add-on meshes each suggestion from the field read coarse to fine (``extract``), and the
evaluation scores the decoder the same way; this command checks that shortcut against the
dense read, part by part, and times both. Session 18 found the old read losing up to a quarter
of a chair leg's voxels, so run it on every new decoder.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch


def compare_reads(session, ds, parts: int = 40) -> dict:
    """Dense and coarse-to-fine reads of ``parts`` test parts (evenly spread over the test
    split): IoU of each against the ground-truth 64^3 part, the voxels where they differ, the
    share of the dense points the coarse-to-fine read evaluates, and the seconds of each."""
    from .train_pcn import _part_latents, _unpack, _voxel_priors, decoder_occupancy, prepare_data

    data = prepare_data(ds)
    ae, dec = session.models.autoencoder, session.models.decoder
    idx = data.test[np.linspace(0, len(data.test) - 1, min(parts, len(data.test))).astype(int)]
    z = _part_latents(ae, data, "cpu")
    rec = _voxel_priors(ae, z, "cpu")
    ious = {"dense": [], "coarse_to_fine": []}
    seconds = {"dense": 0.0, "coarse_to_fine": 0.0}
    diff, stats = [], {}
    for p in idx:
        gt = torch.from_numpy(_unpack(data.part64[p:p + 1], data.res64).reshape(-1))
        got = {}
        for name in ious:
            t0 = time.perf_counter()
            got[name] = decoder_occupancy(dec, z[p:p + 1], rec[p:p + 1].float(), data.res64,
                                          dense=name == "dense",
                                          stats=stats if name != "dense" else None).reshape(-1)
            seconds[name] += time.perf_counter() - t0
            ious[name].append(float((got[name] & gt).sum() / max(int((got[name] | gt).sum()), 1)))
        diff.append(int((got["dense"] != got["coarse_to_fine"]).sum()))
    return {"category": session.category, "parts": int(len(idx)),
            "iou": {k: float(np.mean(v)) for k, v in ious.items()},
            "voxels_differing": int(sum(diff)), "parts_differing": int(sum(d > 0 for d in diff)),
            "max_voxels_differing": int(max(diff)),
            "points_fraction": stats["points_evaluated"] / (len(idx) * data.res64 ** 3),
            "seconds": seconds}


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="python -m weights_tools decoder-read",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--category", required=True)
    p.add_argument("--weights", required=True, help="the bundle (category folder)")
    p.add_argument("--data", required=True, help="the dataset the bundle was trained on")
    p.add_argument("--parts", type=int, default=40, help="test parts to read (default 40)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", help="also write the figures here")
    a = p.parse_args(argv)
    if a.parts < 1:
        p.error("--parts must be >= 1")
    torch.set_num_threads(a.threads)
    from .dataset import DatasetError, load_dataset
    from .evaluate import open_session

    try:
        ds = load_dataset(a.data)
        session = open_session(a.category, a.weights)
    except (DatasetError, OSError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    with torch.no_grad():
        out = compare_reads(session, ds, a.parts)
    print(json.dumps(out, indent=1))
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1))
    return 0
