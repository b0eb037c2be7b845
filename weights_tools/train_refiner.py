"""Refiner stage: train the placement refiner on a run's trained PCN and assembly-aware head.

    python -m weights_tools train --category chair --data data/chair --out runs/chair \
        --stage refiner

Inputs are the PCN's voxel reconstructions (what placement sees at suggestion time) placed
either where the assembly-aware head puts them or at the true placement plus noise drawn at
several widths, against the full assembly of the other parts or a random subset of them (as
suggestion rounds see partial assemblies). The target is the true placement; the loss is in
64^3 voxels: translation per axis, and the scale error as the displacement it causes at the
part's half width.
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from diverse_parts.engine import weights
from diverse_parts.engine.models.config import ConfigBase, RefinerConfig
from diverse_parts.engine.models.refine import PlacementRefiner

from .train_pcn import (JsonlLog, PartData, _batches, _load_ckpt, _save_ckpt, _update_metrics,
                        assembly64, evaluate_placement)

try:
    from tqdm import tqdm
except ImportError:  # pragma: no cover - tqdm is a pinned dependency
    def tqdm(x, **_):
        return x


@dataclass
class RefinerTrainConfig(ConfigBase):
    epochs: int = 100  # the train split is small (chair: ~1.5k parts); noise makes each epoch new
    batch_size: int = 32
    lr: float = 1e-3
    # noise around the true placement, shape units per axis (one of these widths per sample)
    t_noise: tuple = (0.004, 0.012, 0.03)
    s_noise: tuple = (0.01, 0.03, 0.06)  # log-scale
    head_share: float = 0.5   # samples placed by the head itself (full assembly)
    partial: float = 0.3      # samples against a random subset of the other parts
    beta: float = 0.5         # smooth-L1 knee, in voxels
    mirror: float = 0.5       # samples mirrored in x (the categories are left-right symmetric)


def _load_heads(run_dir: Path, device) -> tuple:
    wdir = run_dir / "weights"
    ae = weights.load_module(wdir, "pcn", device=device)
    aware = weights.load_module(wdir, "localizer", device=device)
    if not aware.cfg.assembly_aware:
        raise SystemExit(f"{wdir}/localizer is not assembly-aware: the refiner needs that head")
    return ae, aware


@torch.no_grad()
def reconstructions(ae, data: PartData, idx: np.ndarray, device, bs: int = 64) -> torch.Tensor:
    """The PCN's voxel reconstructions of parts ``idx`` (float16, part frame)."""
    ae.eval()
    out = [torch.sigmoid(ae(data.part32[idx[a:a + bs]].float().to(device))[0]).half().cpu()
           for a in range(0, len(idx), bs)]
    return torch.cat(out)


@torch.no_grad()
def head_placements(ae, aware, recs: torch.Tensor, data: PartData, idx: np.ndarray, device,
                    bs: int = 64) -> tuple[torch.Tensor, torch.Tensor]:
    """(s, t) the assembly-aware head gives parts ``idx`` against all the other parts."""
    aware.eval()
    ss, ts = [], []
    for a in range(0, len(idx), bs):
        others = data.others32[idx[a:a + bs]].float().to(device)
        s, t = aware(recs[a:a + bs].float().to(device), ae.encode(others), others)
        ss.append(s.cpu())
        ts.append(t.cpu())
    return torch.cat(ss), torch.cat(ts)


def refiner_loss(s_new: torch.Tensor, t_new: torch.Tensor, s_in: torch.Tensor,
                 s: torch.Tensor, t: torch.Tensor, res: int, beta: float) -> torch.Tensor:
    """Per-sample smooth-L1 placement error in ``res``^3 voxels (translation per axis, and the
    scale error's displacement at the part's half width)."""
    et = (t_new - t) * res
    es = (torch.log(s_new) - torch.log(s)) * 0.5 * s_in * res
    return (F.smooth_l1_loss(et, torch.zeros_like(et), beta=beta, reduction="none").sum(1)
            + F.smooth_l1_loss(es, torch.zeros_like(es), beta=beta, reduction="none"))


def _noisy(s: torch.Tensor, t: torch.Tensor, tcfg: RefinerTrainConfig, g: torch.Generator
           ) -> tuple[torch.Tensor, torch.Tensor]:
    k = torch.randint(len(tcfg.t_noise), (len(s),), generator=g)
    ts = torch.tensor(tcfg.t_noise)[k][:, None]
    sn = torch.tensor(tcfg.s_noise)[k]
    t_in = (t + ts * torch.randn(t.shape, generator=g)).clamp(-0.5, 0.5)
    s_in = s * torch.exp(sn * torch.randn(s.shape, generator=g))
    return s_in, t_in


def _warm_start(run_dir: Path, lr_scale: float) -> tuple[PlacementRefiner, dict]:
    """The run's trained refiner, to go on training from (a warm restart of the cosine
    schedule at ``lr_scale`` of the base rate), and what to record about where it started."""
    wdir = run_dir / "weights"
    if not (wdir / "refiner.safetensors").is_file():
        raise SystemExit(f"{wdir}/refiner.safetensors: nothing to warm-start from")
    rec = json.loads((wdir / "refiner.json").read_text())
    model = weights.load_module(wdir, "refiner")
    prior = (rec.get("extra") or {}).get("train", {})
    return model, {"sha256": rec["sha256"], "lr_scale": lr_scale, "history": prior}


def train_refiner(run_dir: str | Path, data: PartData, device: str = "cpu", seed: int = 0,
                  epochs_scale: float = 1.0, cfg: RefinerConfig | None = None,
                  tcfg: RefinerTrainConfig | None = None, progress: bool = True,
                  warm_start: float | None = None) -> dict:
    """Train (or with ``warm_start``, a learning-rate scale, go on training the run's own
    refiner for another schedule) and save it to ``<run>/weights``; returns test metrics."""
    run_dir = Path(run_dir)
    tcfg = tcfg or RefinerTrainConfig()
    epochs = max(1, round(tcfg.epochs * epochs_scale))
    warm = None
    if warm_start is not None:
        start_model, warm = _warm_start(run_dir, warm_start)
        cfg = start_model.cfg  # the architecture it was trained with
    cfg = cfg or RefinerConfig()
    ae, aware = _load_heads(run_dir, device)
    t0 = time.time()
    recs = reconstructions(ae, data, data.train, device)
    s_head, t_head = head_placements(ae, aware, recs, data, data.train, device)
    pos = {int(p): k for k, p in enumerate(data.train)}
    print(f"[refiner] reconstructions and head placements of {len(data.train)} train parts "
          f"in {time.time() - t0:.1f} s", flush=True)
    torch.manual_seed(seed)
    model = PlacementRefiner(cfg)
    if warm is not None:
        model.load_state_dict({k: v.float() for k, v in start_model.state_dict().items()})
    model = model.to(device)
    lr = tcfg.lr * (warm_start if warm is not None else 1.0)
    opt = torch.optim.Adam(model.parameters(), lr)
    stage_cfg = {"refiner": cfg.to_dict(), "train": tcfg.to_dict(), "epochs": epochs,
                 "seed": seed}
    if warm is not None:
        stage_cfg["warm_start"] = warm
    ckpt_path = run_dir / "ckpt" / "refiner.pt"
    state = _load_ckpt(ckpt_path, stage_cfg)
    start = 0
    if state is not None:
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["opt"])
        start = int(state["epoch"])
        print(f"[refiner] resuming at epoch {start}/{epochs}")
    log = JsonlLog(run_dir / "logs" / "refiner.jsonl")
    res = data.res64
    steps_per_epoch = math.ceil(len(data.train) / tcfg.batch_size)
    for epoch in range(start, epochs):
        t1 = time.time()
        model.train()
        rng = np.random.default_rng([seed, 2000 + epoch])
        g = torch.Generator().manual_seed(seed * 1000 + epoch)
        total, count = 0.0, 0
        bar = tqdm(_batches(data.train, tcfg.batch_size, seed, 2000 + epoch),
                   desc=f"refiner {epoch + 1}/{epochs}", leave=False, disable=not progress)
        for b, i in enumerate(bar):
            f = 0.5 * (1 + math.cos(math.pi * (epoch + b / steps_per_epoch) / epochs))
            opt.param_groups[0]["lr"] = lr * f
            k = torch.as_tensor([pos[int(p)] for p in i])
            s, t = data.scale[i], data.translation[i]
            s_in, t_in = _noisy(s, t, tcfg, g)
            use_head = torch.rand(len(i), generator=g) < tcfg.head_share
            s_in = torch.where(use_head, s_head[k], s_in)
            t_in = torch.where(use_head[:, None], t_head[k], t_in)
            # the head's placements are against the full assembly: keep those samples full
            partial = np.where(use_head.numpy(), 0.0, tcfg.partial)
            asm = torch.stack([torch.from_numpy(assembly64(data, int(p), rng, float(q)))
                               for p, q in zip(i, partial)])[:, None].float().to(device)
            vol = recs[k].float().to(device)
            flip = torch.rand(len(i), generator=g) < tcfg.mirror
            if flip.any():  # x -> -x: part, assembly and placement together
                vol[flip] = vol[flip].flip(2)
                asm[flip] = asm[flip].flip(2)
                sign = torch.where(flip, -1.0, 1.0)
                t, t_in = t.clone(), t_in.clone()
                t[:, 0] *= sign
                t_in[:, 0] *= sign
            s_new, t_new = model.step(vol, asm, s_in.to(device), t_in.to(device))
            loss = refiner_loss(s_new, t_new, s_in.to(device), s.to(device), t.to(device), res,
                                tcfg.beta).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += loss.item() * len(i)
            count += len(i)
            if progress:
                bar.set_postfix(loss=f"{loss.item():.3f}")
        entry = {"epoch": epoch + 1, "seconds": time.time() - t1, "loss": total / max(count, 1)}
        log.write(**entry)
        if progress:
            print(json.dumps(entry), flush=True)
        _save_ckpt(ckpt_path, {"epoch": epoch + 1, "config": json.dumps(stage_cfg, sort_keys=True),
                               "model": model.state_dict(), "opt": opt.state_dict()})
    model.eval()
    wdir = run_dir / "weights"
    weights.save_module(wdir, "refiner", model.cpu(), cfg, {"train": stage_cfg})
    # measured with the saved (fp16) weights, as they ship
    model = weights.load_module(wdir, "refiner", device=device)
    geo = weights.load_module(wdir, "localizer_geometry_only", device=device)
    metrics = evaluate_placement(ae, aware, geo, data, data.test, device, refiner=model)
    log.write(epoch=epochs, test=metrics)
    _update_metrics(run_dir, "refiner", metrics)
    return metrics
