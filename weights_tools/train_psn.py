"""Train the part suggestion networks and the label classifier on frozen PCN codes.

Every assembly volume and every part is encoded ONCE with the frozen PCN encoder (cached in
``run_dir/cache/psn_codes.safetensors``); the PSNs are then small MLPs trained on (y, z) tensors.
Models are saved with ``diverse_parts.engine.weights.save_module`` to ``run_dir/weights``
(``psn_<kind>``, ``label_classifier``); a kind already saved is skipped unless ``overwrite``.
Losses go to ``run_dir/logs/psn_<kind>.jsonl`` (one JSON line per epoch).
"""
from __future__ import annotations

import hashlib
import json
import math
import time
from pathlib import Path
from typing import Callable, Iterable

import numpy as np
import torch
from tqdm import tqdm

from diverse_parts.engine import weights
from diverse_parts.engine.models.classifier import ClassifierConfig, LabelClassifier
from diverse_parts.engine.models.psn import KINDS, PSNBase, make_config, make_psn, sharpen_codes

from .pairs import Pairs, _get, assembly_volumes, make_pairs, part_grids, split_shape_indices

Encode = Callable[[torch.Tensor], torch.Tensor]  # vol32 [B, 1, 32, 32, 32] -> z [B, 128]

EVAL_K = 8          # suggestions per test assembly for min-of-k / diversity metrics
EVAL_PAIRS = 512    # test pairs used for the sampling metrics (cDDPM sampling is the slow one)


# ----------------------------------------------------------------------------- encoding
def load_encoder(run_dir: Path, device: str = "cpu", names: tuple[str, ...] = ("pcn", "pcn_ae")) -> Encode:
    """The frozen PCN part encoder of a run (the first of ``names`` saved in
    ``run_dir/weights``), as ``encode(vol32) -> z``."""
    wdir = Path(run_dir) / "weights"
    name = next((n for n in names if (wdir / f"{n}.json").is_file()), None)
    if name is None:
        raise FileNotFoundError(f"no PCN encoder ({', '.join(names)}) in {wdir}: train the pcn stage first")
    ae = weights.load_module(wdir, name, device=device).eval()

    @torch.no_grad()
    def encode(vol: torch.Tensor) -> torch.Tensor:
        return ae.encode(vol.to(device))

    encode.cache_key = json.loads((wdir / f"{name}.json").read_text())["sha256"]
    return encode


def _batches(n: int, size: int) -> Iterable[np.ndarray]:
    for s in range(0, n, size):
        yield np.arange(s, min(n, s + size))


@torch.no_grad()
def encode_grids(encode: Encode, grids_of: Callable[[np.ndarray], np.ndarray], n: int,
                 batch: int = 64, desc: str = "encode") -> torch.Tensor:
    """Encode n 64^3 bool grids (fetched batch by batch: they do not all fit in memory)."""
    from diverse_parts.engine.models.pcn import prepare_volume

    out = []
    for idx in tqdm(list(_batches(n, batch)), desc=desc, leave=False):
        out.append(encode(prepare_volume(grids_of(idx))).float().cpu())
    return torch.cat(out) if out else torch.zeros(0, 128)


def encode_dataset(dataset, encode: Encode, seed: int, cache: Path | None = None,
                   max_pairs_per_shape: int | None = None) -> dict:
    """Codes of every part (z) and of every train/test pair's assembly (y)."""
    train, test = (make_pairs(dataset, s, seed, max_pairs_per_shape) for s in ("train", "test"))
    # the codes depend on the encoder too: cache only those of an encoder that names itself
    enc_key = getattr(encode, "cache_key", None)
    cache = cache if enc_key else None
    key = f"{getattr(dataset, 'meta', {}).get('hash', '')}:{seed}:{max_pairs_per_shape}:{enc_key}"
    if cache is not None and cache.is_file():
        from safetensors import safe_open
        from safetensors.torch import load_file

        with safe_open(str(cache), "pt") as f:
            ok = (f.metadata() or {}).get("key") == key
        if ok:
            t = load_file(str(cache))
            return {"train": train, "test": test, "z_parts": t["z_parts"], "y_train": t["y_train"],
                    "y_test": t["y_test"]}
    n_parts = len(_get(dataset, "parts", "label"))
    z_parts = encode_grids(encode, lambda i: part_grids(dataset, i), n_parts, desc="encode parts")
    y_train = encode_grids(encode, lambda i: assembly_volumes(dataset, train, i), len(train),
                           desc="encode train assemblies")
    y_test = encode_grids(encode, lambda i: assembly_volumes(dataset, test, i), len(test),
                          desc="encode test assemblies")
    if cache is not None:
        from safetensors.torch import save_file

        cache.parent.mkdir(parents=True, exist_ok=True)
        save_file({"z_parts": z_parts.contiguous(), "y_train": y_train.contiguous(),
                   "y_test": y_test.contiguous()}, str(cache), metadata={"key": key})
    return {"train": train, "test": test, "z_parts": z_parts, "y_train": y_train, "y_test": y_test}


# ----------------------------------------------------------------------------- fitting
def _cosine(opt: torch.optim.Optimizer, total: int, floor: float = 0.1):
    # cosine decay to 10 % of the base lr: a fixed schedule, independent of the epoch count
    return torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * min(1.0, s / max(1, total)))))


def fit(model: torch.nn.Module, y: torch.Tensor, z: torch.Tensor, epochs: int, batch_size: int,
        lr: float, seed: int = 0, log_path: Path | None = None, desc: str = "",
        weight_decay: float = 0.0, eval_fn: Callable[[], dict] | None = None,
        eval_every: int = 0, pair_weights: torch.Tensor | None = None) -> list[dict]:
    """Train any PSN (or the classifier, with ``z`` = integer labels) on cached tensors.

    Handles each kind: the cGAN alternates its two optimisers through ``train_step``; the
    cDDPM optimises only its online denoiser and updates its EMA after each step; every other
    model minimises ``loss(y, z)["loss"]``. ``pair_weights`` [N]: each epoch draws its N pairs
    with replacement in proportion to them (``density_weights``), instead of a permutation.
    Returns the per-epoch log records.
    """
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    if isinstance(model, PSNBase):
        model.set_condition_stats(y)
    model.train()
    n = y.shape[0]
    steps_per_epoch = max(1, math.ceil(n / batch_size))
    total = epochs * steps_per_epoch
    is_gan = hasattr(model, "train_step")
    if is_gan:
        opts = list(model.make_optimizers())
        scheds = [_cosine(o, total) for o in opts]
    else:
        params = model.trainable_parameters() if hasattr(model, "trainable_parameters") else model.parameters()
        opts = [torch.optim.Adam(params, lr=lr, weight_decay=weight_decay)]
        scheds = [_cosine(opts[0], total)]
    log_f = None
    if log_path is not None:
        log_path.parent.mkdir(parents=True, exist_ok=True)
        log_f = open(log_path, "w")
    records = []
    try:
        bar = tqdm(range(epochs), desc=desc, leave=False)
        for ep in bar:
            perm = (torch.randperm(n, generator=g) if pair_weights is None else
                    torch.multinomial(pair_weights, n, replacement=True, generator=g))
            sums: dict[str, float] = {}
            for s in range(steps_per_epoch):
                idx = perm[s * batch_size:(s + 1) * batch_size]
                yb, zb = y[idx], z[idx]
                if is_gan:
                    out = model.train_step(yb, zb, *opts)
                else:
                    res = model.loss(yb, zb)
                    opts[0].zero_grad(set_to_none=True)
                    res["loss"].backward()
                    opts[0].step()
                    if hasattr(model, "update_ema"):
                        model.update_ema()
                    out = {k: float(v.detach()) for k, v in res.items()}
                for sc in scheds:
                    sc.step()
                for k, v in out.items():
                    sums[k] = sums.get(k, 0.0) + v
            rec = {"epoch": ep, **{k: v / steps_per_epoch for k, v in sums.items()}}
            if eval_fn is not None and eval_every and ((ep + 1) % eval_every == 0 or ep == epochs - 1):
                model.eval()
                rec.update({f"test_{k}": v for k, v in eval_fn().items()})
                model.train()
            records.append(rec)
            bar.set_postfix(loss=f"{rec['loss']:.4f}")
            if log_f is not None:
                log_f.write(json.dumps(rec) + "\n")
                log_f.flush()
    finally:
        if log_f is not None:
            log_f.close()
    model.eval()
    return records


def density_weights(z_parts: torch.Tensor, part_labels: np.ndarray, target_part: np.ndarray,
                    k: int, power: float | dict[int, float]) -> torch.Tensor:
    """[N] weight of each pair (target part ``target_part[i]``): the distance from its target's
    code to the k-th nearest code of another target part of the same label, to ``power``,
    scaled to mean 1 over each label's pairs, so a label is learned as often as before. A label
    with k or fewer parts weighs its pairs alike. ``power`` may map label indices to powers
    (a label it leaves out, or maps to 0, weighs its pairs alike)."""
    target_part = np.asarray(target_part, dtype=np.int64)
    labels = np.asarray(part_labels)[target_part]
    w = np.ones(len(target_part))
    for lb in np.unique(labels):
        pairs = np.flatnonzero(labels == lb)
        parts, of_pair = np.unique(target_part[pairs], return_inverse=True)
        p = float(power.get(int(lb), 0.0)) if isinstance(power, dict) else float(power)
        if len(parts) <= k or p == 0:
            continue
        z = z_parts[torch.as_tensor(parts)].double()
        d = torch.cdist(z, z)
        d.fill_diagonal_(float("inf"))
        wp = torch.kthvalue(d, k, dim=1).values.numpy()[of_pair] ** p
        w[pairs] = wp / wp.mean()
    return torch.as_tensor(w, dtype=torch.float32)


# ----------------------------------------------------------------------------- metrics
@torch.no_grad()
def draw_samples(model: PSNBase, y: torch.Tensor, k: int = EVAL_K, seed: int = 0,
                 max_pairs: int = EVAL_PAIRS, batch: int = 256) -> torch.Tensor:
    """k samples for each of the first ``max_pairs`` held-out conditions, ``(m, k, D)``, in one
    seeded draw: the metrics and the sharpen calibration read the same samples."""
    model.eval()
    g = torch.Generator().manual_seed(seed)
    m = min(max_pairs, y.shape[0])  # pairs are in a seeded random order already
    return torch.cat([model.sample(y[s:min(m, s + batch)], k, generator=g)
                      for s in range(0, m, batch)])


@torch.no_grad()
def psn_metrics(model: PSNBase, y: torch.Tensor, z: torch.Tensor, k: int = EVAL_K, seed: int = 0,
                max_pairs: int = EVAL_PAIRS, batch: int = 256,
                samples: torch.Tensor | None = None) -> dict:
    """Sampling metrics on held-out pairs: mean min-of-k Euclidean distance of k suggestions to
    the target (fidelity/coverage of the real part), mean pairwise distance among the k
    suggestions (diversity), and for the MDN the test NLL. ``samples``: ``draw_samples``'s
    output for the same arguments, when the caller has drawn them already."""
    smp = draw_samples(model, y, k, seed, max_pairs, batch) if samples is None else samples
    m, k = smp.shape[:2]
    y, z = y[:m], z[:m]
    mins = (smp - z[:, None]).norm(dim=-1).min(1).values
    d = torch.cdist(smp, smp)
    pair = d.sum((1, 2)) / (k * (k - 1))
    out = {"min_of_k_dist": float(mins.mean()), "pairwise_dist": float(pair.mean()),
           "k": k, "pairs": m}
    if hasattr(model, "log_prob"):
        out["nll"] = float(-torch.cat([model.log_prob(y[s:s + batch], z[s:s + batch])
                                       for s in range(0, m, batch)]).mean())
    return out


MID = (0.1, 0.9)  # a code dimension "between the corners" lies in this range


def mid_share(z: torch.Tensor) -> float:
    """Share of code entries in MID: the encoder's codes are near-binary, so few are."""
    return float(((z > MID[0]) & (z < MID[1])).float().mean())


# PSNConfig fields a round samples with, not trained with: a saved PSN whose only difference
# from the config asked for is one of these is kept, not trained again
SAMPLING_FIELDS = ("sharpen", "bank_pull", "bank_pull_by_label")


@torch.no_grad()
def calibrate_sharpen(model: PSNBase, y: torch.Tensor, z: torch.Tensor, k: int = EVAL_K,
                      seed: int = 0, max_pairs: int = EVAL_PAIRS, batch: int = 256,
                      iters: int = 20, samples: torch.Tensor | None = None) -> dict:
    """The sharpen factor (``PSNConfig.sharpen``) at which the model's samples on held-out
    pairs have as few entries between the corners as the real codes ``z`` do.

    A PSN trained on squared error hedges an entry it is unsure of towards 0.5, and such
    entries decode to parts between the modes: thin bars melt and legs look alike. Sharpening
    in logit space undoes the hedging without moving the sample's corner. Found by bisection
    on [1, 8] (the share falls as the factor grows); 1 when the samples are as sharp already.
    ``samples``: ``draw_samples``'s output for the same arguments, if drawn already."""
    smp = draw_samples(model, y, k, seed, max_pairs, batch) if samples is None else samples
    smp = smp.clamp(0, 1)
    want, raw = mid_share(z), mid_share(smp)
    lo, hi = 1.0, 8.0
    if raw > want:
        for _ in range(iters):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if mid_share(sharpen_codes(smp, mid)) > want else (lo, mid)
    factor = round(hi if raw > want else 1.0, 3)
    return {"sharpen": factor, "mid_share_real": want, "mid_share_raw": raw,
            "mid_share_sharpened": mid_share(sharpen_codes(smp, factor))}


# ----------------------------------------------------------------------------- entry point
def _split_parts(dataset, split: str) -> np.ndarray:
    ptr = np.asarray(_get(dataset, "shapes", "part_ptr"))
    return np.concatenate([np.arange(ptr[s], ptr[s + 1]) for s in split_shape_indices(dataset, split)])


def train_classifier(codes: dict, dataset, seed: int, epochs_scale: float, log_path: Path | None,
                     config: ClassifierConfig | None = None) -> tuple[LabelClassifier, dict]:
    labels = torch.as_tensor(np.asarray(_get(dataset, "parts", "label"), dtype=np.int64))
    names = tuple((getattr(dataset, "meta", {}) or {}).get("labels", ()))
    num = max(len(names), int(labels.max()) + 1)
    cfg = config or ClassifierConfig(num_labels=num, labels=names)
    tr, te = _split_parts(dataset, "train"), _split_parts(dataset, "test")
    z = codes["z_parts"]
    clf = LabelClassifier(cfg)
    epochs = max(1, round(cfg.epochs * epochs_scale))
    t0 = time.perf_counter()
    fit(clf, z[tr], labels[tr], epochs, cfg.batch_size, cfg.lr, seed, log_path, "classifier",
        cfg.weight_decay)
    acc = float((clf.predict(z[te]) == labels[te]).float().mean()) if len(te) else float("nan")
    return clf, {"label_accuracy": acc, "train_s": time.perf_counter() - t0, "epochs": epochs,
                 "test_parts": int(len(te))}


def _sha256(*tensors: torch.Tensor) -> str:
    return hashlib.sha256(b"".join(t.cpu().numpy().tobytes() for t in tensors)).hexdigest()


def _kept(wdir: Path, name: str, codes_sha: str, config: dict | None = None) -> dict | None:
    """The record of a saved ``name`` that learned from the codes hashed ``codes_sha`` (marked
    skipped), and, when ``config`` is given, with that very config; else None. Why: an unpacked
    bundle's models, a run's whose dataset was regenerated (moved placements change every
    assembly code), or one saved under another config (a changed default, a ``--psn-config``)
    would otherwise be kept without a word."""
    if not ((wdir / f"{name}.json").is_file() and (wdir / f"{name}.safetensors").is_file()):
        return None
    rec = json.loads((wdir / f"{name}.json").read_text())
    extra = rec.get("extra", {})
    if extra.get("codes_sha256") != codes_sha:
        print(f"[psn] {name}: saved from other training codes; training it again")
        return None
    # fields the saved file lacks were added later, with their old behaviour as the default
    saved = rec.get("config", {})
    # sampling settings are set after training (calibrate_sharpen, export --set), not learned
    changed = sorted(k for k in saved if k in (config or {}) and saved[k] != config[k]
                     and k not in SAMPLING_FIELDS)
    if changed:
        print(f"[psn] {name}: saved with another config ({', '.join(changed)}); training it again")
        return None
    return {**extra, "skipped": True}


def _resharpen(wdir: Path, name: str, kept: dict, sharpen: float | None, y: torch.Tensor,
               z: torch.Tensor, seed: int, data_hash: str | None = None) -> dict:
    """A kept PSN with its sharpen factor as asked (``sharpen``) or calibrated; saved before
    calibration existed, it is calibrated now (its weights do not change)."""
    if sharpen is None and "mid_share_real" in kept:
        return kept
    model = weights.load_module(wdir, name)
    info = {k: v for k, v in kept.items() if k != "skipped"}
    if sharpen is None:
        info.update(calibrate_sharpen(model, y, z, seed=seed), calibrated_on=data_hash)
    else:
        info = {k: v for k, v in info.items()
                if not k.startswith("mid_share") and k != "calibrated_on"}
        info["sharpen"] = float(sharpen)
    if model.config.sharpen != info["sharpen"]:
        weights.update_record(wdir, name, config={"sharpen": info["sharpen"]}, extra=info)
        print(f"[psn] {name}: kept; sharpen factor set to {info['sharpen']}")
    return {**info, "skipped": True}


def sharpen_psns(run_dir: Path, dataset, kinds: list[str], seed: int = 0,
                 encode: Encode | None = None) -> dict:
    """Calibrate the sharpen factor of the run's saved PSNs of ``kinds`` on this dataset's test
    pairs, whatever codes they learned from (an unpacked bundle's, say); weights unchanged."""
    run_dir = Path(run_dir)
    wdir = run_dir / "weights"
    if encode is None:
        encode = load_encoder(run_dir)
    codes = encode_dataset(dataset, encode, seed, run_dir / "cache" / "psn_codes.safetensors")
    y_te = codes["y_test"]
    z_te = codes["z_parts"][torch.as_tensor(codes["test"].target_part)]
    results = {}
    for kind in kinds:
        name = f"psn_{kind}"
        if not (wdir / f"{name}.json").is_file():
            raise FileNotFoundError(f"no {name} in {wdir}: train the psn stage first")
        rec = json.loads((wdir / f"{name}.json").read_text())
        info = {k: v for k, v in rec.get("extra", {}).items() if not k.startswith("mid_share")}
        results[kind] = _resharpen(wdir, name, info, None, y_te, z_te, seed,
                                   getattr(dataset, "meta", {}).get("hash"))
    return results


def train_psn(run_dir: Path, dataset, kinds: list[str], device: str = "cpu", seed: int = 0,
              epochs_scale: float = 1.0, encode: Encode | None = None, overwrite: bool = False,
              max_pairs_per_shape: int | None = None, configs: dict[str, dict] | None = None,
              classifier: bool = True) -> dict:
    """Train the requested PSN kinds (and the label classifier) for one dataset/category.

    ``encode`` defaults to the run's frozen PCN encoder (``run_dir/weights/pcn_ae``).
    ``configs`` overrides config fields per kind (e.g. ``{"cddpm": {"epochs": 500}}``).
    Returns ``{kind: {"train_s", "epochs", "pairs", test metrics...}, "classifier": {...}}``.
    Training runs on ``device``; the cached codes and the saved weights are on the CPU.
    """
    run_dir = Path(run_dir)
    wdir, ldir = run_dir / "weights", run_dir / "logs"
    bad = [k for k in kinds if k not in KINDS]
    if bad:
        raise ValueError(f"unknown PSN kinds {bad}; known {KINDS}")
    known = getattr(dataset, "meta", {}).get("labels")
    for kind, fields in (configs or {}).items():
        # a pull for a label the data lacks would never apply: refused before anything trains
        for field_name in ("bank_pull_by_label", "density_weight_by_label"):
            odd = sorted(set(fields.get(field_name) or {}) - set(known or ()))
            if known is not None and odd:
                raise ValueError(f"{kind}.{field_name} names {', '.join(map(repr, odd))}, "
                                 f"not a label of this dataset ({', '.join(known)})")
    if encode is None:
        encode = load_encoder(run_dir, device)
    t0 = time.perf_counter()
    codes = encode_dataset(dataset, encode, seed, run_dir / "cache" / "psn_codes.safetensors",
                           max_pairs_per_shape)
    results: dict = {"encode_s": time.perf_counter() - t0, "train_pairs": len(codes["train"]),
                     "test_pairs": len(codes["test"])}
    zp = codes["z_parts"]
    dev = torch.device(device)
    y_tr = codes["y_train"].to(dev)
    z_tr = zp[torch.as_tensor(codes["train"].target_part)].to(dev)
    y_te = codes["y_test"]
    z_te = zp[torch.as_tensor(codes["test"].target_part)]
    # what the PSNs learn from: a saved one is kept only if it learned from these very codes
    codes_sha = _sha256(y_tr, z_tr)
    data_hash = getattr(dataset, "meta", {}).get("hash")  # what the factors are calibrated on
    for i, kind in enumerate(kinds):
        name = f"psn_{kind}"
        cfg = make_config(kind, **(configs or {}).get(kind, {}))
        # a sharpen factor given with --psn-config is kept; otherwise it is calibrated
        sharpen = (configs or {}).get(kind, {}).get("sharpen")
        kept = None if overwrite else _kept(wdir, name, codes_sha, cfg.to_dict())
        if kept is not None:
            # a pull given with --psn-config is set on the kept model
            pulls = {k: v for k, v in (configs or {}).get(kind, {}).items()
                     if k in ("bank_pull", "bank_pull_by_label")}
            if pulls:
                weights.update_record(wdir, name, config=pulls)
            results[kind] = _resharpen(wdir, name, kept, sharpen, y_te, z_te, seed, data_hash)
            continue
        model = make_psn(kind, cfg).to(dev)
        # fixed step budget: fewer epochs over a larger pair set (see PSNConfig.ref_pairs)
        epochs = max(1, round(cfg.epochs * epochs_scale * min(1.0, cfg.ref_pairs / max(1, y_tr.shape[0]))))
        pair_w = None
        powers = {i: cfg.density_power(lb) for i, lb in enumerate(known or ())}
        if cfg.density_weight > 0 or any(powers.values()):
            pair_w = density_weights(zp, np.asarray(_get(dataset, "parts", "label")),
                                     codes["train"].target_part, cfg.density_k,
                                     powers if known else cfg.density_weight)
        t1 = time.perf_counter()
        fit(model, y_tr, z_tr, epochs, cfg.batch_size, cfg.lr, seed + i, ldir / f"{name}.jsonl",
            kind, cfg.weight_decay, pair_weights=pair_w)
        train_s = time.perf_counter() - t1
        model = model.cpu()
        t2 = time.perf_counter()
        smp = draw_samples(model, y_te, seed=seed)
        metrics = psn_metrics(model, y_te, z_te, seed=seed, samples=smp)
        metrics["sample_s"] = time.perf_counter() - t2
        info = {"train_s": train_s, "epochs": epochs, "pairs": int(y_tr.shape[0]), **metrics,
                "codes_sha256": codes_sha}
        if sharpen is None:
            info.update(calibrate_sharpen(model, y_te, z_te, seed=seed, samples=smp),
                        calibrated_on=data_hash)
            cfg.sharpen = info["sharpen"]
        weights.save_module(wdir, name, model, cfg, extra=info)
        results[kind] = info
    if classifier:
        name = "label_classifier"
        # it learns labels from the part codes: the same rule as the PSNs'
        parts_sha = _sha256(zp, torch.as_tensor(np.asarray(_get(dataset, "parts", "label"))))
        kept = None if overwrite else _kept(wdir, name, parts_sha)
        if kept is not None:
            results["classifier"] = kept
        else:
            clf, info = train_classifier(codes, dataset, seed, epochs_scale, ldir / f"{name}.jsonl")
            info["codes_sha256"] = parts_sha
            weights.save_module(wdir, name, clf, clf.config, extra=info)
            results["classifier"] = info
        results["label_accuracy"] = results["classifier"].get("label_accuracy")
    return results
