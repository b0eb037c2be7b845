"""``python -m weights_tools train``: train one category's models stage by stage.

    python -m weights_tools train --category chair --data data/chair --out runs/chair \
        --stage pcn|refiner|sampler|decoder|psn|prior|placement|all --psn mdn,cgan,cimle,cddpm --device cpu \
        --epochs-scale 1 --seed 0

Stages write their final weights to ``<out>/weights`` (engine.weights format), resumable
checkpoints to ``<out>/ckpt``, epoch logs to ``<out>/logs/*.jsonl``, test metrics to
``<out>/metrics.json`` and wall-clock seconds per stage to ``<out>/timings.json``. Re-running
a stage resumes from its checkpoint. ``export`` then builds the bundle from ``<out>``.
"""
from __future__ import annotations

import argparse
import json
import random
import time
from pathlib import Path

import numpy as np
import torch

# what --stage all runs, in this order; the refiner (train_refiner) learns to correct the
# pcn stage's assembly-aware head, so it follows that stage (and must re-run after "placement"),
# as must the placement sampler (train_sampler), which reads that head's features; the part
# bank (train_bank) trains nothing: it holds the pcn's codes of the training split's parts
STAGES = ("pcn", "refiner", "sampler", "decoder", "psn", "bank", "prior")
# Optional: more localiser-only epochs at a lower rate on a trained pcn stage (train_pcn's
# refine_placement); it leaves the autoencoder alone, so later stages need not re-run.
# "reconstruction" (refine_reconstruction): more epochs for the PCN's voxel decoder alone; the
# encoder, hence every latent, stays, so only the decoder stage may want a --warm-start after.
# "sharpen" (train_psn.sharpen_psns): calibrate saved PSNs' sharpen factor on this data without
# training them (the psn stage calibrates what it trains).
EXTRA_STAGES = ("placement", "reconstruction", "sharpen")


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def with_total(t: dict) -> dict:
    """Stage timings with ``total`` set to the sum of the stages."""
    return {**t, "total": round(sum(v for k, v in t.items() if k != "total"), 2)}


def _record_timing(out: Path, stage: str, seconds: float, add: bool = False) -> None:
    """Wall-clock seconds of ``stage`` in ``timings.json`` (``add``: on top of what the stage
    already took, as a warm-started stage goes on from earlier training)."""
    p = out / "timings.json"
    t = json.loads(p.read_text()) if p.is_file() else {}
    t[stage] = round(seconds + (t.get(stage, 0.0) if add else 0.0), 2)
    p.write_text(json.dumps(with_total(t), indent=2, sort_keys=True))


def adds_to_earlier_time(out: Path, stage: str, warm_start: float | None) -> bool:
    """Whether this run of ``stage`` goes on from earlier training of the same model, so that
    its time adds to the recorded one: a warm-started refiner or decoder, or a reconstruction
    schedule on a PCN that has had one (read before the stage runs)."""
    if stage in ("refiner", "decoder"):
        return warm_start is not None
    if stage in ("reconstruction", "placement"):
        p = Path(out) / "weights" / ("pcn.json" if stage == "reconstruction" else "localizer.json")
        return p.is_file() and stage in (json.loads(p.read_text()).get("extra") or {})
    return False


def dataset_summary(ds, path: str) -> dict:
    meta = dict(getattr(ds, "meta", {}) or {})
    keep = ("category", "labels", "resolution", "seed", "source", "hash", "label_counts",
            "part_count_histogram")
    out = {k: meta[k] for k in keep if k in meta}
    split = meta.get("split", {})
    out["n_train_shapes"] = len(split.get("train", []))
    out["n_test_shapes"] = len(split.get("test", []))
    if split.get("train") and hasattr(ds, "parts_of_shape"):
        out.update(dataset_figures(ds))
    out["path"] = str(path)
    return out


def label_frequency(ds) -> dict[str, float]:
    """Fraction of the training shapes that have each label (every chair a seat, some arms):
    what automated synthesis grows a shape's label set from. Training split only."""
    labels = list(ds.meta["labels"])
    shapes = ds.train_shapes
    have = np.zeros(len(labels))
    for sh in shapes:
        have[sorted({int(ds.label[p]) for p in ds.parts_of_shape(int(sh))})] += 1
    return {lb: round(float(h / max(len(shapes), 1)), 4) for lb, h in zip(labels, have)}


# The selection filter drops a candidate that sinks into the assembly by more than its limit.
# One fixed limit (FilterConfig.max_overlap, 0.15) rejects what real parts do: on the airplane
# training split, 56 % of wings and 41 % of tails overlap the body by more than 0.15 (their
# roots pass through it), so automated synthesis kept only narrow wings. Each label's limit is
# therefore this quantile of its real parts' overlap with the rest of their shape.
OVERLAP_QUANTILE = 0.95


def part_overlap(ds, quantile: float = OVERLAP_QUANTILE) -> dict[str, float]:
    """Per label, the ``quantile`` of training parts' overlap with the other parts of their
    shape, scored exactly as the selection filter scores a candidate (its 32^3 pooled volume
    against the pooled union of the assembly). Training split only."""
    from diverse_parts.engine.models.pcn import prepare_volume
    from diverse_parts.engine.selection import FilterConfig, placement_scores

    cfg = FilterConfig()
    by_label: dict[str, list[float]] = {}
    for sh in ds.train_shapes:
        parts = list(ds.parts_of_shape(int(sh)))
        if len(parts) < 2:
            continue
        grids = ds.placed_grids(np.asarray(parts))
        placed = prepare_volume(grids, 32)[:, 0].numpy()
        for j, p in enumerate(parts):
            others = np.delete(grids, j, axis=0).any(0)
            asm = prepare_volume(others[None], 32)[0, 0].numpy() >= 0.5
            sc = placement_scores(placed[j:j + 1], asm, cfg)
            by_label.setdefault(ds.label_name(p), []).append(float(sc.overlap[0]))
    return {lb: round(float(np.quantile(v, quantile)), 4) for lb, v in sorted(by_label.items())}


# A label pair's vertical order is kept as a rule only where the training split shows it in
# nearly every shape that has both, and in enough of them to mean something.
ORDER_AGREEMENT = 0.99
ORDER_MIN_SHAPES = 20


def label_above(ds, agreement: float = ORDER_AGREEMENT, min_shapes: int = ORDER_MIN_SHAPES
                ) -> dict[str, list[str]]:
    """Per label, the labels whose parts its parts sit above (box centre height, z up) in at
    least ``agreement`` of the >= ``min_shapes`` training shapes that have both: a chair's arms
    above its seat, an airplane's tail above its body. Why: synthesis placed arms under a seat
    (4 of 36 cIMLE chairs with arms) though 270 of 270 training chairs have them above; the
    selection filter ranks such candidates with the ones that break a placement rule. Training
    split only."""
    labels = list(ds.meta["labels"])
    above = np.zeros((len(labels), len(labels)))
    both = np.zeros((len(labels), len(labels)))
    for sh in ds.train_shapes:
        z: dict[int, list[float]] = {}
        for p in ds.parts_of_shape(int(sh)):
            z.setdefault(int(ds.label[p]), []).append(float(ds.translation[p][2]))
        for a, za in z.items():
            for b, zb in z.items():
                if a != b:
                    both[a, b] += 1
                    above[a, b] += min(za) > max(zb)
    out = {labels[a]: [labels[b] for b in range(len(labels))
                       if both[a, b] >= min_shapes and above[a, b] >= agreement * both[a, b]]
           for a in range(len(labels))}
    return {lb: v for lb, v in out.items() if v}


def dataset_figures(ds) -> dict:
    """What suggestion rounds read from a manifest's "dataset": the training split's label
    frequencies (label plans), per-label overlap limits and vertical label order (the
    selection filter)."""
    return {"label_frequency": label_frequency(ds), "part_overlap": part_overlap(ds),
            "label_above": label_above(ds)}


def _other_dataset(path: str, ds):
    """``(PartData, summary)`` of the dataset at ``path``, which must be of ``ds``'s category
    and not ``ds`` itself (the sampler stage's ``--sampler-data``)."""
    from weights_tools import train_pcn
    from weights_tools.dataset import load_dataset

    other = load_dataset(path)
    info = {k: v for k, v in dataset_summary(other, path).items()
            if k in ("category", "seed", "hash", "path")}
    info["n_shapes"] = int(len(other.train_shapes) + len(other.test_shapes))
    meta = getattr(ds, "meta", {}) or {}
    if info.get("category") != meta.get("category"):
        raise SystemExit(f"--sampler-data {path} is not this category")
    if info.get("hash") and info["hash"] == meta.get("hash"):
        raise SystemExit("--sampler-data is the training dataset itself")
    return train_pcn.prepare_data(other), info


def run_stages(out: Path, ds, stages: list[str], psn_kinds: list[str], device: str, seed: int,
               epochs_scale: float, data_path: str = "", warm_start: float | None = None,
               sampler_data: str | None = None, prior_components: int | None = None,
               prior_temperature: float | None = None, prior_rows: int = 0,
               prior_bandwidth: float = 0.0,
               psn_configs: dict[str, dict] | None = None) -> dict:
    """Run ``stages`` in order on a loaded dataset; returns {stage: metrics}.
    ``psn_configs`` overrides PSN config fields per kind (``parse_psn_configs``)."""
    from weights_tools import train_pcn

    out.mkdir(parents=True, exist_ok=True)
    (out / "dataset.json").write_text(json.dumps(dataset_summary(ds, data_path), indent=2))
    results = {}
    data = None
    for stage in stages:
        seed_everything(seed)
        t0 = time.time()
        add_time = adds_to_earlier_time(out, stage, warm_start)
        if stage in ("pcn", "decoder", "placement", "refiner", "reconstruction", "sampler",
                     "bank") and data is None:
            t1 = time.time()
            data = train_pcn.prepare_data(ds)
            print(f"[data] {data.part32.shape[0]} parts ({len(data.train)} train, "
                  f"{len(data.test)} test) prepared in {time.time() - t1:.1f} s")
        if stage == "pcn":
            results[stage] = train_pcn.train_pcn(out, data, device, seed, epochs_scale)
        elif stage == "placement":
            results[stage] = train_pcn.refine_placement(
                out, data, device, seed, epochs=max(1, round(10 * epochs_scale)),
                **({} if warm_start is None else {"lr_factor": warm_start}))
        elif stage == "reconstruction":
            results[stage] = train_pcn.refine_reconstruction(
                out, data, device, seed, epochs=max(1, round(20 * epochs_scale)))
        elif stage == "refiner":
            from weights_tools.train_refiner import train_refiner

            results[stage] = train_refiner(out, data, device, seed, epochs_scale,
                                           warm_start=warm_start)
        elif stage == "sampler":
            from weights_tools.train_sampler import train_sampler

            fit, info = _other_dataset(sampler_data, ds) if sampler_data else (None, None)
            results[stage] = train_sampler(out, data, device, seed, epochs_scale,
                                           fit_data=fit, fit_info=info)
        elif stage == "decoder":
            try:
                samples = (train_pcn._get(ds, "parts", "sample_points"),
                           train_pcn._get(ds, "parts", "sample_occ"))
            except (AttributeError, KeyError):
                samples = None
            results[stage] = train_pcn.train_decoder(out, data, samples, device, seed,
                                                     epochs_scale, warm_start=warm_start)
        elif stage == "psn":
            try:  # written separately; imported only when the stage runs
                from weights_tools.train_psn import train_psn
            except ModuleNotFoundError as e:
                raise SystemExit(f"psn stage unavailable: {e}") from None
            results[stage] = train_psn(out, ds, psn_kinds, device, seed, epochs_scale,
                                       configs=psn_configs)
            # Flat numbers for the manifest's "metrics"; per-PSN sampling metrics under psn_<kind>.
            flat = {k: v for k, v in results[stage].items() if not isinstance(v, dict)}
            flat.update({f"psn_{k}": v for k, v in results[stage].items()
                         if isinstance(v, dict) and k != "classifier"})
            train_pcn._update_metrics(out, "psn", flat)
        elif stage == "sharpen":
            from weights_tools.train_psn import sharpen_psns

            results[stage] = sharpen_psns(out, ds, psn_kinds, seed)
        elif stage == "bank":
            from weights_tools.train_bank import train_bank

            results[stage] = train_bank(out, data, ds, device)
        elif stage == "prior":
            from weights_tools.train_prior import COMPONENTS, train_prior

            results[stage] = train_prior(
                out, ds, device,
                components=COMPONENTS if prior_components is None else prior_components,
                temperature=prior_temperature, rows=prior_rows, bandwidth=prior_bandwidth)
        else:
            raise ValueError(f"unknown stage {stage}")
        _record_timing(out, stage, time.time() - t0, add=add_time)
        print(f"[{stage}] done in {time.time() - t0:.1f} s: {results[stage]}")
    return results


def parse_setting(item: str, flag: str, form: str, example: str) -> tuple[str, str, object]:
    """``"NAME.FIELD=VALUE"`` -> (NAME, FIELD, VALUE), the value read as JSON (a number,
    true/false) or else kept as text; a malformed item exits naming ``flag``, the ``form``
    expected and an ``example``."""
    key, eq, text = item.partition("=")
    name, dot, field = key.partition(".")
    if not (eq and dot and field):
        raise SystemExit(f"{flag} {item!r}: expected {form}, e.g. {example}")
    try:
        return name, field, json.loads(text)
    except json.JSONDecodeError:
        return name, field, text


def parse_psn_configs(items: list[str]) -> dict[str, dict]:
    """``["cimle.samples=16", "cddpm.lr=2e-4"]`` -> ``{"cimle": {"samples": 16}, "cddpm": {"lr":
    0.0002}}``, each value read as JSON (a number, true/false) or else kept as text; a kind or
    field the PSNs lack is an error, before anything trains."""
    from diverse_parts.engine.models.psn import KINDS, make_config

    out: dict[str, dict] = {}
    for item in items:
        kind, field, value = parse_setting(item, "--psn-config", "KIND.FIELD=VALUE",
                                          "cimle.samples=16")
        if kind not in KINDS:
            raise SystemExit(f"--psn-config {item!r}: unknown PSN kind {kind!r}; known: {', '.join(KINDS)}")
        out.setdefault(kind, {})[field] = value
    for kind, fields in out.items():
        try:
            make_config(kind, **fields)
        except (TypeError, ValueError) as e:
            raise SystemExit(f"--psn-config: {e}") from None
    return out


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="python -m weights_tools train")
    ap.add_argument("--category", required=True)
    ap.add_argument("--data", required=True, help="dataset directory (weights_tools.dataset)")
    ap.add_argument("--out", required=True, help="run directory, e.g. runs/chair")
    ap.add_argument("--stage", default="all", choices=STAGES + EXTRA_STAGES + ("all",))
    ap.add_argument("--psn", default="mdn,cgan,cimle,cddpm")
    ap.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    ap.add_argument("--epochs-scale", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--warm-start", type=float, default=None, metavar="LR_SCALE",
                    help="refiner or decoder stage: go on training the run's trained model for "
                         "another cosine schedule, from LR_SCALE times the base learning rate; "
                         "placement stage: its rate (default 0.1 of the PCN's)")
    ap.add_argument("--sampler-data", default=None, metavar="DIR",
                    help="sampler stage: learn from this dataset's parts (same category, shapes "
                         "the placement head never saw) instead of the training split")
    ap.add_argument("--prior-components", type=int, default=None, metavar="K",
                    help="prior stage: Gaussians per label (default 1: one Gaussian, drawn at "
                         "temperature 0.8 unless --prior-temperature says otherwise, the shipped "
                         "chair's; 16: a mixture sharing one covariance, whose within-cluster "
                         "spread the shipped guitar's and airplane's kernel priors use)")
    ap.add_argument("--prior-temperature", type=float, default=None, metavar="T",
                    help="prior stage: scale of the code's noise when drawing (default 1.0 for "
                         "a mixture, 0.8 for one Gaussian)")
    ap.add_argument("--prior-rows", type=int, default=0, metavar="N",
                    help="prior stage: a kernel prior, each label's draws around up to N of its "
                         "training rows (code and placement) instead of fitted centres (default "
                         "0: fitted centres; the shipped guitar's and airplane's: 400)")
    ap.add_argument("--prior-bandwidth", type=float, default=0.0, metavar="H",
                    help="prior stage, with --prior-rows: the noise around a row, the "
                         "within-cluster spread (of --prior-components clusters) times H "
                         "(default 0: the rows' own codes and placements; the shipped guitar's: "
                         "0.25, the airplane's 0.5, set by export --set prior.bandwidth=0.5)")
    ap.add_argument("--psn-config", action="append", default=[], metavar="KIND.FIELD=VALUE",
                    help="psn stage: override a PSN config field (repeatable), e.g. "
                         "cimle.samples=32; a saved PSN with another config is trained again")
    a = ap.parse_args(argv)
    psn_configs = parse_psn_configs(a.psn_config)
    torch.set_num_threads(a.threads)
    if a.device == "cuda" and not torch.cuda.is_available():
        print("CUDA requested but not available")
        return 2
    from weights_tools.dataset import load_dataset

    ds = load_dataset(a.data)
    cat = (getattr(ds, "meta", {}) or {}).get("category")
    if cat and cat != a.category:
        print(f"dataset {a.data} is category {cat!r}, not {a.category!r}")
        return 2
    stages = list(STAGES) if a.stage == "all" else [a.stage]
    run_stages(Path(a.out), ds, stages, [k for k in a.psn.split(",") if k], a.device, a.seed,
               a.epochs_scale, a.data, warm_start=a.warm_start, sampler_data=a.sampler_data,
               prior_components=a.prior_components, prior_temperature=a.prior_temperature,
               prior_rows=a.prior_rows, prior_bandwidth=a.prior_bandwidth,
               psn_configs=psn_configs)
    return 0
