"""The ``bank`` stage: the part code bank selection judges candidates against.

``python -m weights_tools train --stage bank --category chair --data data/chair --out runs/chair``
writes ``<run>/weights/part_bank`` (``engine/models/part_bank.py``): the codes of the training
split's parts as the run's PCN reconstructs them (each reconstruction encoded again, as
``pipeline.reconstruction_code`` encodes a candidate's), and per label the distance that the
training parts stay within ``percentile`` % of the time, each measured to the nearest other
training part (leave-one-out), and per label and axis the floor of a placed part's box: half
the 1st percentile of the real training parts' boxes at their scales
(``part_bank.grid_extent``). The test split only checks it afterwards (how many test parts
fall within): the evaluation scores bundles on those parts, so no shipped number is fitted to
them. Nothing trains: it reads the pcn stage, so it must run again after that one and after
``reconstruction`` (not after ``placement`` or the PSNs).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from diverse_parts.engine import weights
from diverse_parts.engine.models.part_bank import PERCENTILE, PartCodeBank, grid_extent
from diverse_parts.engine.pipeline import reconstruction_code

from .train_pcn import PartData, _get, _update_metrics
from .train_refiner import reconstructions


@torch.no_grad()
def reconstruction_codes(ae, data: PartData, idx: np.ndarray, device: str = "cpu",
                         bs: int = 64) -> np.ndarray:
    """Codes of parts ``idx`` as a candidate's are taken: encode, decode, encode again."""
    recs = reconstructions(ae, data, idx, device, bs)
    return torch.cat([reconstruction_code(ae, recs[a:a + bs].float().to(device)).cpu()
                      for a in range(0, len(idx), bs)]).numpy()


def real_extents(data: PartData, idx: np.ndarray) -> np.ndarray:
    """[len(idx), 3] the real parts' boxes at their scales (their 32^3 grids: any occupancy),
    which the bank's floors are taken from (``PartCodeBank.fit``'s ``extents``)."""
    return grid_extent(data.part32[idx, 0].float().numpy() > 0, data.scale[idx].numpy())


def train_bank(run_dir: str | Path, data: PartData, ds, device: str = "cpu",
               percentile: float = PERCENTILE) -> dict:
    """Build and save ``<run>/weights/part_bank``; returns each label's threshold and the
    fraction of test parts within it (near the percentile when the training parts' spread is
    the test parts' too)."""
    run_dir = Path(run_dir)
    ae = weights.load_module(run_dir / "weights", "pcn", device=device)
    labels = np.asarray(_get(ds, "parts", "label"), dtype=np.int64)
    names = tuple((getattr(ds, "meta", {}) or {}).get("labels") or ())
    names = names or tuple(str(i) for i in range(int(labels.max()) + 1))
    train = reconstruction_codes(ae, data, data.train, device)
    test = reconstruction_codes(ae, data, data.test, device)
    bank = PartCodeBank.fit(train, labels[data.train], names, percentile=percentile,
                            extents=real_extents(data, data.train))
    within = bank.plausible(test, labels[data.test])
    under = bank.undersized(real_extents(data, data.test), labels[data.test])
    metrics = {"part_bank_threshold": dict(zip(names, bank.config.threshold)),
               "part_bank_test_within": round(float(within.mean()), 4),
               "part_bank_min_extent": {n: list(e) for n, e in zip(names, bank.config.min_extent)},
               "part_bank_test_undersized": round(float(under.mean()), 4) if len(under) else 0.0,
               "part_bank_codes": int(bank.config.count)}
    weights.save_module(run_dir / "weights", "part_bank", bank, bank.config,
                        extra={"train": {"percentile": percentile, "parts": len(data.train),
                                         "thresholds_from": "leave-one-out"}})
    _update_metrics(run_dir, "bank", metrics)
    return metrics
