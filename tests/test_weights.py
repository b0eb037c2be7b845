"""Weights: fp16 safetensors + JSON round trip, sha256 verification, no pickle."""
import pickle

import pytest
import torch

from diverse_parts.engine import weights
from diverse_parts.engine.models.config import AutoencoderConfig, ImplicitConfig, LocalizerConfig
from diverse_parts.engine.models.implicit import ImplicitDecoder
from diverse_parts.engine.models.pcn import Localizer, PartAutoencoder
from diverse_parts.engine.weights import WeightsError

torch.set_num_threads(2)


def _bundle(tmp_path):
    torch.manual_seed(0)
    ae_cfg = AutoencoderConfig(res=16, channels=(4, 8, 8, 16), latent_dim=16)
    ae = PartAutoencoder(ae_cfg)
    ae.train()
    ae(torch.rand(4, 1, 16, 16, 16))  # move BN running stats off their defaults
    ae.eval()
    loc_cfg = LocalizerConfig(res=16, channels=(4, 4, 8, 8), hidden=(16,), latent_dim=16,
                              assembly_aware=True)
    loc = Localizer(loc_cfg)
    torch.nn.init.normal_(loc.fc[-1].weight)
    dec_cfg = ImplicitConfig(latent_dim=16, hidden=(16, 8))
    dec = ImplicitDecoder(dec_cfg)
    weights.save_module(tmp_path, "pcn", ae, ae_cfg)
    weights.save_module(tmp_path, "localizer", loc.eval(), loc_cfg)
    weights.save_module(tmp_path, "decoder", dec, dec_cfg)
    weights.write_manifest(tmp_path, {"category": "toy", "metrics": {"pcn_iou": 0.5}})
    return {"pcn": ae, "localizer": loc, "decoder": dec}


def test_round_trip_exact(tmp_path):
    orig = _bundle(tmp_path)
    b = weights.load_bundle(tmp_path)
    mods = b["modules"]
    assert set(mods) == {"pcn", "localizer", "decoder"}
    assert b["manifest"]["metrics"]["pcn_iou"] == 0.5
    for name, m in orig.items():
        sd, sd2 = m.state_dict(), mods[name].state_dict()
        for k in sd:
            if sd[k].is_floating_point():
                assert torch.equal(sd[k].half(), sd2[k].half()), k
            else:
                assert torch.equal(sd[k], sd2[k]), k
    # outputs equal those of the original model rounded to fp16, and across reloads
    ref = PartAutoencoder(orig["pcn"].cfg)
    ref.load_state_dict({k: (v.half().float() if v.is_floating_point() else v)
                         for k, v in orig["pcn"].state_dict().items()})
    x = torch.rand(2, 1, 16, 16, 16)
    with torch.no_grad():
        out = mods["pcn"](x)[0]
        assert torch.equal(out, ref.eval()(x)[0])
        again = weights.load_bundle(tmp_path)["modules"]
        assert torch.equal(out, again["pcn"](x)[0])
        p, z = torch.rand(2, 9, 3) - 0.5, torch.rand(2, 16)
        assert torch.equal(mods["decoder"](p, z), again["decoder"](p, z))
        y = torch.rand(2, 16)
        assert torch.equal(mods["localizer"](x, y)[1], again["localizer"](x, y)[1])
    single = weights.load_module(tmp_path, "localizer", Localizer, LocalizerConfig)
    assert single.cfg.assembly_aware


def test_saving_the_same_weights_gives_the_same_bytes(tmp_path):
    """A module saved again writes the same file, so a re-exported bundle keeps its sha256
    table and fingerprint (with two metadata keys, safetensors wrote them in either order)."""
    torch.manual_seed(0)
    cfg = ImplicitConfig(latent_dim=16, hidden=(16, 8))
    dec = ImplicitDecoder(cfg)
    hashes, contents = set(), set()
    for i in range(12):
        hashes.add(weights.save_module(tmp_path / str(i), "decoder", dec, cfg)["sha256"])
        contents.add((tmp_path / str(i) / "decoder.safetensors").read_bytes())
    assert len(hashes) == 1 and len(contents) == 1


def test_tampered_file_refused(tmp_path):
    _bundle(tmp_path)
    f = tmp_path / "decoder.safetensors"
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0x01
    f.write_bytes(bytes(data))
    with pytest.raises(WeightsError, match="decoder.safetensors.*sha256"):
        weights.load_bundle(tmp_path)
    with pytest.raises(WeightsError, match="decoder.safetensors"):
        weights.load_module(tmp_path, "decoder")


def test_tampered_config_refused(tmp_path):
    _bundle(tmp_path)
    f = tmp_path / "pcn.json"
    f.write_text(f.read_text().replace('"latent_dim": 16', '"latent_dim": 17'))
    with pytest.raises(WeightsError, match="pcn.json"):
        weights.load_bundle(tmp_path)


def test_missing_file_refused(tmp_path):
    _bundle(tmp_path)
    (tmp_path / "localizer.safetensors").unlink()
    with pytest.raises(WeightsError, match="localizer.safetensors.*missing"):
        weights.load_bundle(tmp_path)
    (tmp_path / "manifest.json").unlink()
    with pytest.raises(WeightsError, match="manifest.json.*missing"):
        weights.load_bundle(tmp_path)


def test_loading_uses_no_pickle(tmp_path, monkeypatch):
    _bundle(tmp_path)

    def boom(*a, **k):
        raise AssertionError("pickle used while loading weights")

    monkeypatch.setattr(pickle, "load", boom)
    monkeypatch.setattr(pickle, "loads", boom)
    monkeypatch.setattr(pickle, "Unpickler", boom)
    monkeypatch.setattr(torch, "load", boom)
    b = weights.load_bundle(tmp_path)
    assert len(b["modules"]) == 3
    assert not list(tmp_path.glob("*.pt")) and not list(tmp_path.glob("*.pkl"))


def test_shipped_bundles_fit_45_mb_together_and_hold_nothing_only_training_reads():
    from pathlib import Path

    from safetensors import safe_open

    root = Path(weights.__file__).resolve().parents[1] / "weights"
    bundles = sorted(p.parent for p in root.glob("*/manifest.json"))
    assert {b.name for b in bundles} >= {"chair", "airplane", "guitar"}
    total = sum(f.stat().st_size for b in bundles for f in b.iterdir() if f.is_file())
    assert total <= 45_000_000, f"{total / 1e6:.2f} MB"  # issue 4: at most 45 MB together
    for b in bundles:
        for name, m in weights.load_bundle(b)["modules"].items():
            with safe_open(str(b / f"{name}.safetensors"), "pt") as f:
                assert not set(weights.training_only_keys(m)) & set(f.keys()), (b.name, name)
