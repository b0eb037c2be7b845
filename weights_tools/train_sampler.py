"""Sampler stage: learn where a part may go around the assembly-aware head's placement.

    python -m weights_tools train --category airplane --data data/airplane --out runs/airplane \
        --stage sampler

Needs the run's trained PCN and assembly-aware head (frozen). Examples are training parts placed
by the head against all the other parts of their shape and, in further draws, against random
subsets of them (suggestion rounds see partial assemblies); the target is the residual
``(log s, t)`` of the true placement against the head's. The head's features are computed once,
so the stage takes a minute on 2 cores.

The training parts are the head's own training set, so their residuals understate how far the
head is off on parts it never saw (3-4 times on the chair: RESULTS, session 12). With
``--sampler-data DIR`` (another dataset of the same category, e.g. generated with another seed)
the examples are that dataset's parts instead, which the head has not seen.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from diverse_parts.engine import weights
from diverse_parts.engine.models.config import ConfigBase
from diverse_parts.engine.models.placement_sampler import PlacementSampler, PlacementSamplerConfig

from .train_pcn import PartData, _update_metrics, assembly_volumes
from .train_refiner import _load_heads, reconstructions


@dataclass
class SamplerTrainConfig(ConfigBase):
    epochs: int = 300        # a few thousand 192-d examples: each epoch is milliseconds
    batch_size: int = 256
    lr: float = 3e-3
    weight_decay: float = 1e-4
    draws: int = 4           # the full assembly, then draws - 1 with random subsets
    partial: float = 0.6     # in those draws: the chance a part sees a subset of the others


@torch.no_grad()
def sampler_examples(ae, aware, data: PartData, idx: np.ndarray, rng: np.random.Generator,
                     draws: int, partial: float, device, bs: int = 64
                     ) -> tuple[torch.Tensor, torch.Tensor]:
    """``(features [n, 192], residual [n, 4])`` for parts ``idx``, ``draws`` times (the first
    against the full assembly)."""
    ae.eval()
    aware.eval()
    recs = reconstructions(ae, data, idx, device, bs)
    feats, res = [], []
    for d in range(draws):
        for a in range(0, len(idx), bs):
            i = idx[a:a + bs]
            asm = assembly_volumes(data, i, rng, 0.0 if d == 0 else partial).to(device)
            y = ae.encode(asm)
            hidden, s, t = aware.features(recs[a:a + bs].float().to(device), y, asm)
            feats.append(torch.cat([hidden, y], 1).cpu())
            res.append(torch.cat([(data.scale[i].log() - s.cpu().log())[:, None],
                                  data.translation[i] - t.cpu()], 1))
    return torch.cat(feats), torch.cat(res)


def train_sampler(run_dir: str | Path, data: PartData, device: str = "cpu", seed: int = 0,
                  epochs_scale: float = 1.0, cfg: PlacementSamplerConfig | None = None,
                  tcfg: SamplerTrainConfig | None = None, progress: bool = True,
                  fit_data: PartData | None = None, fit_info: dict | None = None) -> dict:
    """Train and save ``<run>/weights/placement_sampler``; returns test metrics (mean NLL of
    the test parts' residuals against full assemblies, and that of one Gaussian fitted to the
    training residuals, for scale). ``fit_data``: learn from all of that dataset's parts
    instead of the training split (``fit_info`` describes it in the saved record)."""
    run_dir = Path(run_dir)
    tcfg = tcfg or SamplerTrainConfig()
    epochs = max(1, round(tcfg.epochs * epochs_scale))
    ae, aware = _load_heads(run_dir, device)
    t0 = time.time()
    rng = np.random.default_rng(seed)
    src = fit_data if fit_data is not None else data
    idx = np.arange(src.part32.shape[0]) if fit_data is not None else data.train
    x, r = sampler_examples(ae, aware, src, idx, rng, tcfg.draws, tcfg.partial, device)
    xt, rt = sampler_examples(ae, aware, data, data.test, rng, 1, 0.0, device)
    print(f"[sampler] {len(x)} examples from {len(idx)} "
          f"{'parts of the other dataset' if fit_data is not None else 'train parts'} in "
          f"{time.time() - t0:.1f} s", flush=True)
    cfg = cfg or PlacementSamplerConfig(in_dim=x.shape[1])
    torch.manual_seed(seed)
    model = PlacementSampler(cfg)
    model.set_normalisation(x)
    opt = torch.optim.Adam(model.parameters(), tcfg.lr, weight_decay=tcfg.weight_decay)
    g = torch.Generator().manual_seed(seed)
    loss = float("nan")
    bar = tqdm(range(epochs), desc="sampler", disable=not progress)
    for _ in bar:
        perm = torch.randperm(len(x), generator=g)
        total = 0.0
        for a in range(0, len(perm), tcfg.batch_size):
            j = perm[a:a + tcfg.batch_size]
            batch_loss = model.nll(x[j], r[j]).mean()
            opt.zero_grad(set_to_none=True)
            batch_loss.backward()
            opt.step()
            total += batch_loss.item() * len(j)
        loss = total / len(x)
        if progress:
            bar.set_postfix(nll=f"{loss:.2f}")
    model.eval()
    with torch.no_grad():
        test_nll = float(model.nll(xt, rt).mean())
        mu, sd = r.mean(0), r.std(0) + 1e-6
        gauss = float((0.5 * ((rt - mu) / sd) ** 2 + sd.log() + 0.5 * np.log(2 * np.pi)
                       ).sum(1).mean())
    metrics = {"sampler_train_nll": round(loss, 3), "sampler_test_nll": round(test_nll, 3),
               "sampler_test_nll_one_gaussian": round(gauss, 3),
               "sampler_seconds": round(time.time() - t0, 1), "sampler_examples": int(len(x))}
    weights.save_module(run_dir / "weights", "placement_sampler", model, cfg,
                        extra={"train": {"train": tcfg.to_dict(), "epochs": epochs,
                                         "seed": seed, "fit_data": fit_info},
                               "metrics": metrics})
    _update_metrics(run_dir, "sampler", metrics)
    return metrics
