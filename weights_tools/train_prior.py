"""Fit the per-label latent prior (initial parts) on the train split's part codes.

One Gaussian per label drawn at temperature 0.8 by default, or with ``components`` > 1 a
mixture sharing one covariance, drawn at temperature 1 (see ``models.prior``). Session 16
measured both (docs/RESULTS.md): the chair's default model and the airplane did better with the
single Gaussian. The guitar ships a kernel prior (``rows`` 400, ``bandwidth`` 0.25 of its
16-cluster spread; session 40): its mixture drew bodies unlike real ones. The airplane ships one
too (400 rows, bandwidth 0.5; session 41: its cDDPM's COV seed mean 51.4 -> 54.4)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from diverse_parts.engine import weights
from diverse_parts.engine.models.prior import LatentPrior, PriorConfig
from weights_tools.train_psn import encode_grids, load_encoder

COMPONENTS = 1
MIXTURE_COMPONENTS = 16  # the guitar's: ~25 training rows per centre for a 400-shape split


def train_prior(run_dir: str | Path, ds, device: str = "cpu", placement: bool = True,
                components: int = COMPONENTS, temperature: float | None = None,
                rows: int = 0, bandwidth: float = 0.0) -> dict:
    """Fit the prior on the train split's codes (and, with ``placement``, their placements in
    their shapes: initial parts then sit where real ones do, at their real spread).
    ``temperature`` defaults to 1 for a mixture and to 0.8 for one Gaussian (the tempered draw
    the single Gaussian shipped with). ``rows`` > 0 fits a kernel prior around up to that many
    training rows per label, with noise ``bandwidth`` times the within-cluster spread."""
    if temperature is None:
        temperature = 1.0 if components > 1 else 0.8
    run_dir = Path(run_dir)
    encode = load_encoder(run_dir, device)
    parts = np.asarray(ds.split_parts("train"))
    z = encode_grids(encode, lambda idx: ds.part_grids(parts[idx]), len(parts), desc="prior")
    labels = torch.as_tensor(np.asarray(ds.label)[parts].astype(np.int64))
    prior = LatentPrior(PriorConfig(latent_dim=z.shape[1], num_labels=len(ds.labels),
                                    placement=placement, components=components,
                                    temperature=temperature, rows=rows, bandwidth=bandwidth))
    scale = translation = None
    if placement:
        scale = torch.as_tensor(np.asarray(ds.scale)[parts], dtype=torch.float32)
        translation = torch.as_tensor(np.asarray(ds.translation)[parts], dtype=torch.float32)
    prior.fit(z.cpu().float(), labels, scale, translation)
    weights.save_module(run_dir / "weights", "prior", prior, prior.config)
    return {"prior_parts": int(len(parts)), "prior_placement": bool(placement),
            "prior_components": int(components), "prior_temperature": float(temperature),
            "prior_rows": int(rows), "prior_bandwidth": float(bandwidth)}
