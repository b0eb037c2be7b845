"""``python -m weights_tools export --run runs/chair --out diverse_parts/weights/chair``.

(``--dataset-figures data/chair --out diverse_parts/weights/chair`` adds the dataset figures a
shipped bundle's manifest lacks, see ``add_dataset_figures``; ``--set psn_cimle.bank_pull=0.5
--out diverse_parts/weights/airplane`` sets a sampling setting, see ``set_fields``; ``--strip
--out diverse_parts/weights/chair`` leaves out what only training reads, see ``strip_bundle``.)

Copies every model a run holds in ``<run>/weights`` (pcn, localizer, localizer_geometry_only,
decoder, psn_*, classifier, ...), each verified (sha256, rebuilt from its config) and copied
as the fp16 safetensors + JSON written by ``engine.weights.save_module``, and writes
``manifest.json`` with configs, the dataset summary and hash, training times, test metrics (under "metrics") and the sha256 of every file.
"""
from __future__ import annotations

import argparse
import contextlib
import json
from pathlib import Path

from diverse_parts.engine import weights

REQUIRED = ("pcn", "localizer", "localizer_geometry_only", "decoder")
MAX_BYTES = 15 * 1024 * 1024


def _run_json(run: Path, name: str) -> dict:
    p = run / name
    return json.loads(p.read_text()) if p.is_file() else {}


@contextlib.contextmanager
def _put_back_on_failure(paths: list[Path]):
    """Every file of ``paths`` as it was (or absent) if the block fails: a bundle over the size
    limit or a model that does not load never leaves the bundle half-changed."""
    before = {p: p.read_bytes() if p.is_file() else None for p in paths}
    try:
        yield
    except BaseException:
        for p, data in before.items():
            if data is None:
                p.unlink(missing_ok=True)
            else:
                p.write_bytes(data)
        raise


def _write_checked_manifest(out: Path, info: dict) -> dict:
    """Write ``out``'s manifest from ``info`` (its derived keys, "models", "files" and "bytes",
    made anew), refuse a bundle over ``MAX_BYTES`` and check that it loads as the add-on will
    load it; the manifest gains ``bytes``."""
    info = {k: v for k, v in info.items() if k not in ("models", "files", "bytes")}
    man = weights.write_manifest(out, info)
    total = sum((out / f).stat().st_size for f in man["files"]) + (out / weights.MANIFEST
                                                                     ).stat().st_size
    if total > MAX_BYTES:
        raise weights.WeightsError(f"{out}: bundle is {total / 2**20:.1f} MiB, over "
                                   f"{MAX_BYTES / 2**20:.0f} MiB")
    weights.load_bundle(out)  # the bundle must load as the add-on will load it
    man["bytes"] = total
    return man


def export(run: str | Path, out: str | Path, category: str | None = None,
           require: tuple = REQUIRED) -> dict:
    run, out = Path(run), Path(out)
    src = run / "weights"
    names = sorted(p.stem for p in src.glob("*.safetensors")) if src.is_dir() else []
    missing = [n for n in require if n not in names]
    if missing:
        raise weights.WeightsError(f"{src}: missing trained models {missing}")
    out.mkdir(parents=True, exist_ok=True)
    for p in out.iterdir():  # stale files from an earlier export would enter the manifest
        if p.is_file() and (p.suffix in (".safetensors", ".json")):
            p.unlink()
    for n in names:
        weights.copy_verified(src, out, n)

    metrics = {}
    for stage_metrics in _run_json(run, "metrics.json").values():
        metrics.update(stage_metrics)
    dataset = _run_json(run, "dataset.json")
    # Ship the placement head that places test parts better (the evaluation's placed IoU).
    aware, geo = metrics.get("placed_iou"), metrics.get("geometry_only_placed_iou")
    head = "geometry_only" if (aware is not None and geo is not None and geo > aware) \
        else "assembly_aware"
    info = {"format": 1, "category": category or dataset.get("category"), "dataset": dataset,
            "dataset_hash": dataset.get("hash"), "labels": dataset.get("labels"),
            "placement_head": head, "training_seconds": _run_json(run, "timings.json"),
            "metrics": metrics}
    return _write_checked_manifest(out, info)


def unpack(bundle: str | Path, run: str | Path) -> dict:
    """The inverse of ``export``: a run folder holding a bundle's models (verified), dataset
    summary, training times and metrics, so that a stage (the refiner's ``--warm-start``) can
    go on from shipped weights when the original run folder is gone."""
    bundle, run = Path(bundle), Path(run)
    info = json.loads((bundle / weights.MANIFEST).read_text())
    wdir = run / "weights"
    if wdir.exists() and any(wdir.iterdir()):
        raise SystemExit(f"{wdir} is not empty: unpack into a new run folder")
    wdir.mkdir(parents=True, exist_ok=True)
    for name in sorted(info["models"]):
        weights.copy_verified(bundle, wdir, name, inference_only=False)
    (run / "dataset.json").write_text(json.dumps(info.get("dataset", {}), indent=2))
    (run / "timings.json").write_text(json.dumps(info.get("training_seconds", {}), indent=2,
                                                 sort_keys=True))
    # one "stage" holding the bundle's metrics: stages trained later override their own keys
    (run / "metrics.json").write_text(json.dumps({"bundle": info.get("metrics", {})}, indent=2))
    return info


# Placed IoU of the implicit decoder's mesh, under the names a manifest re-measured by
# ``evaluate --update-manifest`` gives them; training measures the PCN's voxel reconstruction
# under the same names (the evaluation's ``*_voxel``).
MESH_PLACED_KEYS = ("placed_iou", "placed_iou_gt_placement")


def _joined_metrics(metrics: dict, remeasured: dict | None, name: str, new: dict
                    ) -> tuple[dict, dict | None]:
    """A manifest's metrics and "metrics_remeasured" record with a stage's ``new`` figures for
    model ``name`` joined in. In a manifest the evaluation re-measured (it has
    ``placed_iou_voxel``), training's placed IoU goes in as the voxel figure it is, and a new
    pcn or decoder drops the mesh figures, which no longer describe the bundle (until the
    evaluation measures them again); keys replaced or dropped leave the record."""
    new = dict(new)
    if "placed_iou_voxel" in metrics:
        for k in MESH_PLACED_KEYS:
            if k in new:
                new[f"{k}_voxel"] = new.pop(k)
        if name in ("pcn", "decoder"):
            metrics = {k: v for k, v in metrics.items() if k not in MESH_PLACED_KEYS}
    if remeasured:
        remeasured = {**remeasured, "keys": [k for k in remeasured.get("keys", [])
                                             if k in metrics and k not in new]}
    return {**metrics, **new}, remeasured


def add_to_bundle(run: str | Path, bundle: str | Path, name: str, stage: str) -> dict:
    """Copy one model a run trained on top of a shipped bundle (``unpack``, then a stage such
    as the placement sampler) into that bundle: every other file and manifest field stays as
    it is; the stage's metrics and training time join the manifest's. A model the run trained on
    data other than the bundle's (a dataset regenerated since, with another hash) is recorded
    under "dataset" "models_from", so the manifest never claims the bundle's data for it."""
    run, bundle = Path(run), Path(bundle)
    with _put_back_on_failure([bundle / weights.MANIFEST, bundle / f"{name}.safetensors",
                               bundle / f"{name}.json"]):
        return _add_to_bundle(run, bundle, name, stage)


def _add_to_bundle(run: Path, bundle: Path, name: str, stage: str) -> dict:
    info = json.loads((bundle / weights.MANIFEST).read_text())
    weights.load_bundle(bundle)  # only a bundle that verifies is added to
    weights.copy_verified(run / "weights", bundle, name)
    run_hash = _run_json(run, "dataset.json").get("hash")
    summary = dict(info.get("dataset") or {})
    had = summary.get("models_from", {})
    origin = {k: v for k, v in had.items() if k != name}
    if stage == "sharpen":
        # calibrated, not trained: the model keeps where it learned from (its JSON's extra
        # "calibrated_on" names the data its factor was calibrated on)
        if name in had:
            origin[name] = had[name]
    elif run_hash and run_hash != info.get("dataset_hash"):
        origin[name] = {"hash": run_hash, "stage": stage}
    if origin or "models_from" in summary:
        summary["models_from"] = origin
        info["dataset"] = summary
    # the placement and reconstruction stages re-measure the PCN, and record it as the pcn's
    metrics_key = {"placement": "pcn", "reconstruction": "pcn"}.get(stage, stage)
    info["metrics"], remeasured = _joined_metrics(
        info.get("metrics", {}), info.get("metrics_remeasured"), name,
        _run_json(run, "metrics.json").get(metrics_key, {}))
    if remeasured:
        info["metrics_remeasured"] = remeasured
    seconds = _run_json(run, "timings.json").get(stage)
    if seconds is not None:
        from .train import with_total

        t = {**info.get("training_seconds", {}), stage: seconds}
        info["training_seconds"] = with_total(t) if "total" in t else t
    return _write_checked_manifest(bundle, info)


def strip_bundle(bundle: str | Path) -> dict:
    """Leave out of a bundle exported before exports did so what only training
    reads, and rewrite its manifest; sampling is unchanged (the tensors kept are the same
    bytes). Returns the manifest, with "stripped": the models that changed."""
    bundle = Path(bundle)
    info = json.loads((bundle / weights.MANIFEST).read_text())
    weights.load_bundle(bundle)  # only a bundle that verifies is changed
    names = sorted(info.get("models", {}))
    with _put_back_on_failure([bundle / weights.MANIFEST] +
                              [bundle / f"{n}{e}" for n in names for e in (".safetensors",
                                                                           ".json")]):
        stripped = [n for n in names if weights.copy_verified(bundle, bundle, n)]
        man = _write_checked_manifest(bundle, info)
    man["stripped"] = stripped
    return man


def set_fields(bundle: str | Path, items: list[str]) -> dict:
    """Set config fields of a shipped bundle's models, ``NAME.FIELD=VALUE`` each (the value
    read as JSON, else kept as text), and rewrite its manifest: for sampling settings fixed
    after training, such as a PSN's ``bank_pull``. The weights stay as they are. A model or a
    field the bundle lacks is an error before anything is written; a bundle that no longer
    loads afterwards is put back as it was."""
    import dataclasses

    from .train import parse_setting

    bundle = Path(bundle)
    modules = weights.load_bundle(bundle)["modules"]  # only a bundle that verifies is changed
    changes: dict[str, dict] = {}
    for item in items:
        name, field, value = parse_setting(item, "--set", "NAME.FIELD=VALUE",
                                          "psn_cimle.bank_pull=0.5")
        if name not in modules:
            raise SystemExit(f"--set {item!r}: {bundle} has no model {name!r}")
        if field not in {f.name for f in dataclasses.fields(modules[name].config)}:
            raise SystemExit(f"--set {item!r}: {name}'s config has no field {field!r}")
        changes.setdefault(name, {})[field] = value
    labels = set(json.loads((bundle / weights.MANIFEST).read_text()).get("labels", ()))
    for name, cfg in changes.items():
        try:
            dataclasses.replace(modules[name].config, **cfg)
        except (TypeError, ValueError) as e:
            raise SystemExit(f"--set {name}: {e}") from None
        unknown = sorted(set(cfg.get("bank_pull_by_label", {})) - labels)
        if unknown:
            raise SystemExit(f"--set {name}.bank_pull_by_label: {bundle} has no label "
                             f"{', '.join(map(repr, unknown))}; its labels: "
                             f"{', '.join(sorted(labels))}")
    with _put_back_on_failure([bundle / weights.MANIFEST] +
                              [bundle / f"{n}.json" for n in changes]):
        for name, cfg in changes.items():
            weights.update_record(bundle, name, config=cfg)
        man = _write_checked_manifest(bundle, json.loads((bundle / weights.MANIFEST).read_text()))
    man["set"] = changes
    return man


def add_dataset_figures(bundle: str | Path, data: str | Path) -> dict:
    """Add to a bundle's manifest the dataset figures (``train.dataset_figures``) it lacks,
    computed on the training split of ``data``, which must be of the bundle's category; figures
    it has stay as they are. For bundles trained on a dataset no longer at hand (regenerated
    since, with another hash), when a later version reads a new figure: each added figure's
    source is recorded under "dataset" "figures_from"."""
    from .dataset import load_dataset
    from .train import dataset_figures

    bundle = Path(bundle)
    weights.load_bundle(bundle)  # only a bundle that verifies is changed
    info = json.loads((bundle / weights.MANIFEST).read_text())
    ds = load_dataset(data)
    if ds.meta.get("category") != info.get("category"):
        raise SystemExit(f"{data} holds {ds.meta.get('category')!r} shapes, the bundle "
                         f"{info.get('category')!r}")
    summary = dict(info.get("dataset") or {})
    added = {k: v for k, v in dataset_figures(ds).items() if k not in summary}
    source = {"hash": ds.meta.get("hash"), "path": str(data)}
    summary.update(added)
    summary["figures_from"] = {**summary.get("figures_from", {}), **{k: source for k in added}}
    info["dataset"] = summary
    man = _write_checked_manifest(bundle, info)
    man["added"] = sorted(added)
    return man


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="python -m weights_tools export")
    ap.add_argument("--run", default=None)
    ap.add_argument("--out", required=True)
    ap.add_argument("--category", default=None)
    ap.add_argument("--unpack", action="store_true",
                    help="the other way: make run folder --run from bundle --out")
    ap.add_argument("--add", default=None, metavar="NAME",
                    help="copy only model NAME (trained by --stage, default: its stage "
                         "'sampler' for placement_sampler) from --run into bundle --out")
    ap.add_argument("--stage", default=None, help="with --add: the stage that trained it")
    ap.add_argument("--dataset-figures", default=None, metavar="DATA",
                    help="add the dataset figures bundle --out lacks, from dataset DATA "
                         "(its training split; same category); no --run")
    ap.add_argument("--set", action="append", default=[], metavar="NAME.FIELD=VALUE",
                    help="set a config field of bundle --out's model NAME (repeatable), e.g. "
                         "psn_cimle.bank_pull=0.5; weights unchanged; no --run")
    ap.add_argument("--strip", action="store_true",
                    help="leave out of bundle --out what only training reads (a bundle "
                         "exported before exports did so); sampling unchanged; no --run")
    a = ap.parse_args(argv)
    if a.strip:
        before = sum(p.stat().st_size for p in Path(a.out).iterdir() if p.is_file())
        man = strip_bundle(a.out)
        print(f"stripped {', '.join(man['stripped']) or 'nothing'} in {a.out} "
              f"({before / 1e6:.2f} -> {man['bytes'] / 1e6:.2f} MB)")
        return 0
    if a.set:
        man = set_fields(a.out, a.set)
        print(f"set {json.dumps(man['set'])} in {a.out}")
        return 0
    if a.dataset_figures:
        man = add_dataset_figures(a.out, a.dataset_figures)
        print(f"added {', '.join(man['added']) or 'nothing'} to {a.out}'s dataset summary")
        return 0
    if not a.run:
        ap.error("--run is required (except with --dataset-figures)")
    if a.add:
        stage = a.stage or {"placement_sampler": "sampler"}.get(a.add, a.add)
        man = add_to_bundle(a.run, a.out, a.add, stage)
        print(f"added {a.add} to {a.out} ({man['bytes'] / 2**20:.2f} MiB)")
        return 0
    if a.unpack:
        info = unpack(a.out, a.run)
        print(f"unpacked {sorted(info['models'])} from {a.out} into {a.run}")
        return 0
    man = export(a.run, a.out, a.category)
    print(f"exported {sorted(man['models'])} to {a.out} ({man['bytes'] / 2**20:.2f} MiB)")
    return 0
