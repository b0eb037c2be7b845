"""Safe weight files: fp16 safetensors + JSON only (never pickle), verified by sha256.

Layout of a weights directory (a run's ``weights/`` or an exported bundle)::

    <name>.safetensors   state dict; floating tensors stored as fp16, integer buffers kept
                         (in a bundle, without what the model names ``training_only``)
    <name>.json          {"module": "models.pcn", "class": "PartAutoencoder",
                          "config_class": "AutoencoderConfig", "config": {...},
                          "sha256": "<of the .safetensors>"}
    manifest.json        (bundles) configs, dataset summary and hash, training time, test
                         metrics under "metrics", and "files": {filename: sha256} for every file

Any model can be saved this way (PSNs, classifier, ...): it must be an ``nn.Module`` whose
constructor takes its config dataclass (a ``config.ConfigBase`` with ``to_dict``/``from_dict``)
as the only required argument, and it must live in this engine package (``models/...``), so
that ``load_bundle`` can rebuild it from the names in ``<name>.json``::

    save_module(run_dir / "weights", "psn_cimle", model, model.cfg)
    model = load_module(bundle_dir, "psn_cimle", CIMLE, CIMLEConfig)

Every failure to load (missing file, sha256 mismatch, unreadable file, config/shape mismatch)
raises ``WeightsError`` naming the file and what is wrong.
"""
from __future__ import annotations

import dataclasses
import hashlib
import importlib
import json
import os
import shutil
from pathlib import Path
from typing import Any

import torch
import torch.nn as nn
from safetensors.torch import load_file, save_file

MANIFEST = "manifest.json"
_ENGINE_PKG = __package__  # e.g. "diverse_parts.engine" (or its name inside Blender)


class WeightsError(RuntimeError):
    """A weights file is missing, corrupt, tampered with, or does not fit its model."""


def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _engine_relative(obj: type) -> str:
    mod = obj.__module__
    if not mod.startswith(_ENGINE_PKG + "."):
        raise WeightsError(f"{obj.__name__} lives in {mod}, outside {_ENGINE_PKG}: "
                           "load_bundle could not rebuild it")
    return mod[len(_ENGINE_PKG) + 1:]


def _write_json(path: Path, data: Any) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True))
    os.replace(tmp, path)


def st_metadata(name: str) -> dict:
    """The metadata written into a ``.safetensors`` file: one key, because safetensors writes
    its metadata map in a random order (a Rust HashMap), so two keys gave the same weights
    different bytes, and a bundle another fingerprint, from one save to the next."""
    return {"name": name}


def save_module(directory: str | os.PathLike, name: str, module: nn.Module, config: Any,
                extra: dict | None = None) -> dict:
    """Write ``<name>.safetensors`` (fp16) and ``<name>.json``; returns the JSON record.

    ``config`` is the module's config dataclass (saved via ``to_dict``); ``extra`` is any small
    JSON-able info (e.g. training metrics) stored in the record.
    """
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    tensors = {}
    for k, v in module.state_dict().items():
        v = v.detach().cpu()
        tensors[k] = (v.to(torch.float16) if v.is_floating_point() else v).contiguous()
    st = d / f"{name}.safetensors"
    tmp = d / f"{name}.safetensors.tmp"
    save_file(tensors, str(tmp), metadata=st_metadata(name))
    os.replace(tmp, st)
    rec = {
        "module": _engine_relative(type(module)),
        "class": type(module).__name__,
        "config_class": type(config).__name__,
        "config": config.to_dict() if hasattr(config, "to_dict") else dataclasses.asdict(config),
        "sha256": sha256_file(st),
    }
    if extra:
        rec["extra"] = extra
    _write_json(d / f"{name}.json", rec)
    return rec


def update_record(directory: str | os.PathLike, name: str, config: dict | None = None,
                  extra: dict | None = None) -> dict:
    """Rewrite fields of ``<name>.json``'s config and extra, leaving its weights file (and so
    its sha256) as it is: for settings fixed after training, such as a PSN's sharpen factor."""
    path = Path(directory) / f"{name}.json"
    rec = _read_json(path)
    rec["config"] = {**rec.get("config", {}), **(config or {})}
    if extra is not None:
        rec["extra"] = extra
    _write_json(path, rec)
    return rec


def _read_json(path: Path) -> dict:
    if not path.is_file():
        raise WeightsError(f"{path}: missing")
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise WeightsError(f"{path}: not valid JSON ({e})") from None


def _verify(path: Path, expected: str | None) -> None:
    if not path.is_file():
        raise WeightsError(f"{path}: missing")
    if expected is not None:
        got = sha256_file(path)
        if got != expected:
            raise WeightsError(f"{path}: sha256 mismatch (expected {expected[:12]}..., "
                               f"file has {got[:12]}...): corrupt or modified")


def load_module(directory: str | os.PathLike, name: str, cls: type | None = None,
                config_cls: type | None = None, device: str | torch.device = "cpu",
                expected_sha256: str | None = None) -> nn.Module:
    """Rebuild ``<name>`` from its JSON record and safetensors, in eval mode, float32.

    ``cls``/``config_cls`` default to the classes named in the record (resolved inside the
    engine package). The safetensors file is checked against the sha256 in the record and, if
    given, ``expected_sha256`` (the manifest's).
    """
    d = Path(directory)
    rec = _read_json(d / f"{name}.json")
    st = d / f"{name}.safetensors"
    _verify(st, rec.get("sha256"))
    if expected_sha256 is not None:
        _verify(st, expected_sha256)
    if cls is None or config_cls is None:
        try:
            mod = importlib.import_module(f"{_ENGINE_PKG}.{rec['module']}")
            cls = cls or getattr(mod, rec["class"])
            config_cls = config_cls or getattr(mod, rec["config_class"], None) or getattr(
                importlib.import_module(f"{_ENGINE_PKG}.models.config"), rec["config_class"])
        except (KeyError, ImportError, AttributeError) as e:
            raise WeightsError(f"{d / (name + '.json')}: cannot resolve model class ({e})") from None
    try:
        cfg = config_cls.from_dict(rec.get("config", {}))
        model = cls(cfg)
    except Exception as e:  # noqa: BLE001 - report as a weights problem
        raise WeightsError(f"{d / (name + '.json')}: config does not build {cls.__name__} ({e})"
                           ) from None
    try:
        tensors = load_file(str(st))  # safetensors: no code execution, no pickle
    except Exception as e:  # noqa: BLE001
        raise WeightsError(f"{st}: unreadable safetensors ({e})") from None
    sd = model.state_dict()
    # a bundle's file may leave out, whole, what only training reads (export drops it)
    absent = set(sd) - set(tensors)
    if set(tensors) - set(sd) or (absent and absent != set(training_only_keys(model))):
        missing = sorted(absent)[:5]
        unexpected = sorted(set(tensors) - set(sd))[:5]
        raise WeightsError(f"{st}: tensors do not match {cls.__name__} "
                           f"(missing {missing}, unexpected {unexpected})")
    for k, v in tensors.items():
        if v.shape != sd[k].shape:
            raise WeightsError(f"{st}: tensor {k} has shape {tuple(v.shape)}, "
                               f"model expects {tuple(sd[k].shape)}")
        tensors[k] = v.to(sd[k].dtype)
    model.load_state_dict(tensors, strict=not absent)
    if absent:
        model.restore_training_only()
    return model.to(device).eval()


def training_only_keys(model: nn.Module) -> list[str]:
    """The state-dict keys under ``model.training_only``'s prefixes (a cGAN's discriminator,
    a cDDPM's online denoiser beside its EMA): sampling never reads them."""
    prefixes = tuple(getattr(model, "training_only", ()))
    if not prefixes:
        return []
    return [k for k in model.state_dict() if k.startswith(prefixes)]


def copy_verified(src: str | os.PathLike, dst: str | os.PathLike, name: str,
                  inference_only: bool = True) -> bool:
    """Copy model ``name`` from directory ``src`` to ``dst``, verified (sha256, rebuilt from its
    config: catches a config that does not fit the tensors). With ``inference_only`` (into a
    bundle), without what only training reads: a cGAN's discriminator and a cDDPM's online
    denoiser were 8.9 MB of the three bundles' 45.6. The tensors kept are the same fp16 bytes.
    Returns whether any were left out (else the files are copied as they are)."""
    src, dst = Path(src), Path(dst)
    model = load_module(src, name)
    drop = set(training_only_keys(model)) if inference_only else set()
    tensors = load_file(str(src / f"{name}.safetensors")) if drop else {}
    if not drop & set(tensors):
        if src.resolve() != dst.resolve():
            for ext in (".safetensors", ".json"):
                shutil.copy2(src / f"{name}{ext}", dst / f"{name}{ext}")
        return False
    st = dst / f"{name}.safetensors"
    tmp = dst / f"{name}.safetensors.tmp"
    save_file({k: v for k, v in tensors.items() if k not in drop}, str(tmp),
              metadata=st_metadata(name))
    os.replace(tmp, st)
    rec = _read_json(src / f"{name}.json")
    rec["sha256"] = sha256_file(st)
    _write_json(dst / f"{name}.json", rec)
    return True


def write_manifest(directory: str | os.PathLike, info: dict) -> dict:
    """Write ``manifest.json``: ``info`` plus ``models`` (each record) and ``files`` (sha256 of
    every other file in the directory)."""
    d = Path(directory)
    files = {p.name: sha256_file(p) for p in sorted(d.iterdir())
             if p.is_file() and p.name != MANIFEST and not p.name.endswith(".tmp")}
    models = {}
    for p in sorted(d.glob("*.json")):
        if p.name == MANIFEST:
            continue
        rec = _read_json(p)
        if (d / f"{p.stem}.safetensors").is_file():
            models[p.stem] = {k: rec[k] for k in ("module", "class", "config_class", "config")
                              if k in rec}
    man = dict(info)
    man["models"] = models
    man["files"] = files
    _write_json(d / MANIFEST, man)
    return man


def bundle_fingerprint(manifest: dict) -> str:
    """16 hex digits naming a bundle's verified files (its manifest's sha256 table): the same
    for the same weights and settings wherever they are installed, another when any file
    changes (new weights, or a setting ``export --set`` changed)."""
    table = json.dumps(manifest.get("files") or {}, sort_keys=True).encode()
    return hashlib.sha256(table).hexdigest()[:16]


def load_bundle(directory: str | os.PathLike, device: str | torch.device = "cpu") -> dict:
    """Load every model of a bundle: ``{"modules": {name: nn.Module}, "manifest": dict}``.

    Verifies every file listed in the manifest (sha256) before building anything; refuses a
    missing, extra-tampered or corrupt file with ``WeightsError``.
    """
    d = Path(directory)
    man = _read_json(d / MANIFEST)
    files = man.get("files")
    if not isinstance(files, dict) or not files:
        raise WeightsError(f"{d / MANIFEST}: no 'files' table")
    for fname, digest in files.items():
        if "/" in fname or "\\" in fname or fname.startswith("."):
            raise WeightsError(f"{d / MANIFEST}: bad file name {fname!r}")
        _verify(d / fname, digest)
    modules = {}
    for name in man.get("models", {}):
        if f"{name}.safetensors" not in files or f"{name}.json" not in files:
            raise WeightsError(f"{d / MANIFEST}: model {name} has no verified files")
        modules[name] = load_module(d, name, device=device,
                                    expected_sha256=files[f"{name}.safetensors"])
    return {"modules": modules, "manifest": man}
