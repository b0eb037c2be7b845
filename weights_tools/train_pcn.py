"""Training stages ``pcn`` (autoencoder + both localisers) and ``decoder`` (implicit decoder).

Run directory layout (shared with the PSN stage)::

    runs/<cat>/weights/<name>.safetensors|.json   final fp16 weights (engine.weights.save_module)
    runs/<cat>/ckpt/<stage>.pt                     resumable state dicts (torch.save, loaded with
                                                   weights_only=True; never exported)
    runs/<cat>/logs/<stage>.jsonl                  one JSON record per epoch / evaluation
    runs/<cat>/metrics.json                        {stage: test metrics}
    runs/<cat>/timings.json                        {stage: seconds}, written by train.py

Teacher forcing: for the first ``teacher_forcing_frac`` of the epochs the localisers see the
ground-truth part volume — early reconstructions are blobs that carry no placement cue, so the
localisers would otherwise learn only the mean placement. Afterwards they see the (detached)
decoded volume, which is what they get at suggestion time (a volume decoded from a PSN latent).
The last ``loc_only_frac`` of the epochs freezes the autoencoder and trains only the localisers
on its final reconstructions (the paper's "STN only" phase). The optional ``placement`` stage
(``refine_placement``) continues that phase at a lower learning rate.
"""
from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from diverse_parts.engine import frames, weights
from diverse_parts.engine.extract import evaluate_coarse_to_fine
from diverse_parts.engine.pipeline import reconstruction_hint
from diverse_parts.engine.models.config import (AutoencoderConfig, DecoderTrainConfig,
                                                ImplicitConfig, LocalizerConfig, PCNTrainConfig)
from diverse_parts.engine.models.implicit import ImplicitDecoder
from diverse_parts.engine.models.pcn import (Localizer, PartAutoencoder, binarize, iou,
                                             pcn_losses, prepare_volume, recon_loss)

try:
    from tqdm import tqdm
except ImportError:  # pragma: no cover
    def tqdm(it, **_):
        return it

RES = 32  # convolutional resolution


# ----------------------------------------------------------------------------- data access
def _get(ds, group: str, name: str):
    """Array ``name``: an attribute of the dataset or an item of ``ds.<group>`` (parts/shapes)."""
    if hasattr(ds, name):
        v = getattr(ds, name)
        return v() if callable(v) else v
    g = getattr(ds, group, None)
    if g is not None:
        return getattr(g, name) if hasattr(g, name) else g[name]
    raise AttributeError(f"dataset has no {name!r} (nor {group}.{name})")


def _grid_res(ds) -> int:
    meta = getattr(ds, "meta", {}) or {}
    return int(meta.get("resolution", meta.get("R", 64)))


def _unpack(chunk: np.ndarray, res: int) -> np.ndarray:
    """Packed uint8 [k, res^3/8] or bool [k, res, res, res] -> bool [k, res, res, res]."""
    a = np.asarray(chunk)
    if a.dtype == np.uint8 and a.ndim == 2:
        return np.unpackbits(a, axis=1, count=res ** 3).reshape(-1, res, res, res).astype(bool)
    return a.reshape(-1, res, res, res).astype(bool)


def _packed(chunk: np.ndarray, res: int) -> np.ndarray:
    a = np.asarray(chunk)
    if a.dtype == np.uint8 and a.ndim == 2:
        return a
    return np.packbits(a.reshape(a.shape[0], -1), axis=1)


def split_shapes(ds, split: str) -> np.ndarray:
    ids = list(ds.meta["split"][split])
    if all(isinstance(i, (int, np.integer)) for i in ids):
        return np.asarray(ids, dtype=np.int64)
    names = getattr(ds, "names", None)
    names = names if names is not None else _get(ds, "shapes", "name")
    pos = {str(n): i for i, n in enumerate(names)}
    return np.asarray([pos[str(i)] for i in ids], dtype=np.int64)


@dataclass
class PartData:
    """Everything the PCN/decoder stages need, prepared once (32^3 volumes as float16)."""
    part32: torch.Tensor        # [P, 1, 32, 32, 32] normalised part, pooled occupancy
    placed32: torch.Tensor      # [P, 1, 32, 32, 32] part placed in the shape grid
    others32: torch.Tensor      # [P, 1, 32, 32, 32] union of the OTHER parts of its shape
    scale: torch.Tensor         # [P]
    translation: torch.Tensor   # [P, 3]
    part64: np.ndarray          # uint8 [P, 64^3/8] packed normalised part grids
    train: np.ndarray           # int64 part indices of the train split
    test: np.ndarray            # int64 part indices of the test split
    res64: int
    part_ptr: np.ndarray | None = None  # [S+1] parts of shape i: part_ptr[i]:part_ptr[i+1]
    shape_of: np.ndarray | None = None  # [P] shape index of each part
    placed64: np.ndarray | None = None  # uint8 [P, 64^3/8] packed placed grids (placement IoU)


def _grid_reader(ds, name: str):
    """``read(a, b) -> bool [b-a, R, R, R]`` for "part_grid"/"placed_grid": through the loader's
    ``part_grids(idx)``/``placed_grids(idx)`` when it has them, else from the packed array."""
    method = getattr(ds, {"part_grid": "part_grids", "placed_grid": "placed_grids"}[name], None)
    res = _grid_res(ds)
    if callable(method):
        return lambda a, b: np.asarray(method(np.arange(a, b))).reshape(-1, res, res, res)
    raw = _get(ds, "parts", name)
    return lambda a, b: _unpack(raw[a:b], res)


def prepare_data(ds, chunk: int = 64) -> PartData:
    res = _grid_res(ds)
    read_part = _grid_reader(ds, "part_grid")
    read_placed = _grid_reader(ds, "placed_grid")
    part_ptr = np.asarray(_get(ds, "shapes", "part_ptr"), dtype=np.int64)
    n_parts = int(part_ptr[-1])
    part32 = torch.empty(n_parts, 1, RES, RES, RES, dtype=torch.float16)
    placed32 = torch.empty_like(part32)
    others32 = torch.empty_like(part32)
    part64, placed64 = [], []
    for a in range(0, n_parts, chunk):
        b = min(a + chunk, n_parts)
        g = read_part(a, b)
        part32[a:b] = prepare_volume(g, RES).half()
        part64.append(_packed(g, res))
    for si in range(len(part_ptr) - 1):  # per shape: placed grids and unions of the others
        a, b = int(part_ptr[si]), int(part_ptr[si + 1])
        g = read_placed(a, b)
        placed32[a:b] = prepare_volume(g, RES).half()
        placed64.append(_packed(g, res))
        for j in range(b - a):
            others = np.zeros_like(g[0])
            for k in range(b - a):
                if k != j:
                    others |= g[k]
            others32[a + j] = prepare_volume(others[None], RES)[0].half()

    def parts_of(shapes):
        return np.concatenate([np.arange(part_ptr[s], part_ptr[s + 1]) for s in shapes]
                              ).astype(np.int64)

    return PartData(part32, placed32, others32,
                    torch.as_tensor(np.asarray(_get(ds, "parts", "scale"), np.float32)),
                    torch.as_tensor(np.asarray(_get(ds, "parts", "translation"), np.float32)),
                    np.concatenate(part64), parts_of(split_shapes(ds, "train")),
                    parts_of(split_shapes(ds, "test")), res, part_ptr,
                    np.repeat(np.arange(len(part_ptr) - 1), np.diff(part_ptr)),
                    np.concatenate(placed64))


def assembly_volumes(data: PartData, idx: np.ndarray, rng: np.random.Generator,
                     partial: float = 0.5) -> torch.Tensor:
    """Assembly volumes the assembly-aware head is conditioned on, for parts ``idx``.

    With probability ``partial`` a random non-empty subset of the other parts (suggestion time
    sees partial assemblies), else all of them (the placement metric's setting). The union of
    pooled volumes is their voxel-wise maximum.
    """
    if data.part_ptr is None or partial <= 0:
        return data.others32[idx].float()
    out = []
    for i in idx:
        a, b = (int(v) for v in data.part_ptr[data.shape_of[i]:data.shape_of[i] + 2])
        others = [k for k in range(a, b) if k != i]
        if len(others) > 1 and rng.random() < partial:
            keep = rng.random(len(others)) < 0.5
            if not keep.any():
                keep[rng.integers(len(others))] = True
            out.append(data.placed32[[k for k, f in zip(others, keep) if f]].float().amax(0))
        else:
            out.append(data.others32[i].float())
    return torch.stack(out)


def assembly64(data: PartData, i: int, rng: np.random.Generator | None = None,
               partial: float = 0.0) -> np.ndarray:
    """Bool 64^3 union of the other parts of part ``i``'s shape (a random non-empty subset of
    them with probability ``partial``)."""
    a, b = (int(v) for v in data.part_ptr[data.shape_of[i]:data.shape_of[i] + 2])
    others = [k for k in range(a, b) if k != i]
    if rng is not None and len(others) > 1 and rng.random() < partial:
        keep = rng.random(len(others)) < 0.5
        if not keep.any():
            keep[rng.integers(len(others))] = True
        others = [k for k, f in zip(others, keep) if f]
    grids = _unpack(data.placed64[others], data.res64)
    return grids.any(0) if len(others) else np.zeros((data.res64,) * 3, bool)


def assembly_batch(data: PartData, idx: np.ndarray) -> torch.Tensor:
    """Float ``[B, 1, 64, 64, 64]`` full assemblies of the other parts of parts ``idx``."""
    return torch.from_numpy(np.stack([assembly64(data, int(i)) for i in idx])
                            )[:, None].float()


# ----------------------------------------------------------------------------- helpers
class JsonlLog:
    def __init__(self, path: Path):
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path

    def write(self, **rec) -> None:
        with open(self.path, "a") as f:
            f.write(json.dumps(rec) + "\n")


def _update_metrics(run_dir: Path, stage: str, metrics: dict) -> None:
    p = run_dir / "metrics.json"
    allm = json.loads(p.read_text()) if p.is_file() else {}
    allm[stage] = metrics
    p.write_text(json.dumps(allm, indent=2, sort_keys=True))


def _save_ckpt(path: Path, state: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    tmp.replace(path)


def _load_ckpt(path: Path, config: dict, quiet: bool = False) -> dict | None:
    """The checkpoint at ``path`` if it was made with ``config`` (``quiet``: a probe, which
    says nothing when it was not)."""
    if not path.is_file():
        return None
    state = torch.load(path, weights_only=True, map_location="cpu")
    if state.get("config") != json.dumps(config, sort_keys=True):
        if not quiet:
            print(f"[resume] {path} was made with another config: starting afresh")
        return None
    return state


def _head_configs(loc_cfg: LocalizerConfig) -> tuple[LocalizerConfig, LocalizerConfig]:
    """(geometry-only head, assembly-aware head with its own conv stack on the assembly)."""
    geo = LocalizerConfig.from_dict({**loc_cfg.to_dict(), "assembly_aware": False})
    aw = LocalizerConfig.from_dict({**loc_cfg.to_dict(), "assembly_aware": True,
                                    "assembly_convs": True})
    return geo, aw


def _resume(state: dict | None, modules: dict, opts: dict, stage: str, epochs: int) -> int:
    """Load a checkpoint's modules and optimisers (same keys as saved); returns the epoch to
    start at (0 without a checkpoint)."""
    if state is None:
        return 0
    for k, m in modules.items():
        m.load_state_dict(state[k])
    for k, o in opts.items():
        o.load_state_dict(state["opt_" + k])
    start = int(state["epoch"])
    print(f"[{stage}] resuming at epoch {start}/{epochs}")
    return start


def _batches(idx: np.ndarray, bs: int, seed: int, epoch: int) -> list[np.ndarray]:
    rng = np.random.default_rng([seed, epoch])
    perm = idx[rng.permutation(len(idx))]
    return [perm[i:i + bs] for i in range(0, len(perm), bs)]


# ----------------------------------------------------------------------------- PCN stage
@torch.no_grad()
def decoder_occupancy(dec, z: torch.Tensor, rec: torch.Tensor, res: int,
                      placement: tuple[torch.Tensor, torch.Tensor] | None = None,
                      dense: bool = False, chunk: int = 65536, stats: dict | None = None
                      ) -> torch.Tensor:
    """Bool ``[B, 1, res, res, res]``: the implicit decoder's part (latents ``z``, PCN
    reconstructions ``rec [B, 1, 32, 32, 32]``) at a ``res``^3 grid's voxel centres, in the
    part's own box or, with ``placement`` = (s [B], t [B, 3]), placed in the shape box (the
    part a suggestion's mesh is, at the placement it is shown at; nothing outside the part's
    box).

    By default the field is read coarse to fine as the add-on meshes it
    (``extract.evaluate_coarse_to_fine``, hinted by the reconstruction): a tenth to a fifth of
    the points, and on the shipped decoders the same voxels as reading every centre
    (``dense``; tested, and ``python -m weights_tools decoder-read``). ``stats``: gets
    ``points_evaluated`` (decoder points read) added to it."""
    pts = frames.grid_centres(res, device=z.device)
    terms = dec.latent_terms(z)
    prior = dec.prior_volume(rec) if dec.cfg.voxel_prior else None
    out = torch.zeros(len(z), res ** 3, dtype=torch.bool, device=z.device)
    # the reconstruction where the part is, for the coarse-to-fine read's hint (unused when dense)
    hint_vol = rec if dense or rec is None or placement is None else frames.place_volume(
        rec.float(), placement[0], placement[1], res)
    for b in range(len(z)):
        tb = [zt[b:b + 1] for zt in terms]
        pb = None if prior is None else prior[b:b + 1]

        def logits(x: torch.Tensor) -> torch.Tensor:
            """Decoder logits at shape-box points ``x [m, 3]`` (-inf outside the part's box)."""
            q = x if placement is None else frames.unplace_points(
                x[None], placement[0][b:b + 1], placement[1][b:b + 1])[0]
            val = torch.full((len(q),), -torch.inf, device=z.device)
            m = (q.abs() <= 0.5).all(-1).nonzero()[:, 0]
            for c in range(0, len(m), chunk):
                mc = m[c:c + chunk]
                val[mc] = dec.forward_terms(q[None, mc], tb, prior=pb)[0]
            return val

        if dense:
            out[b] = logits(pts) >= 0
            read = len(pts)
        else:
            values, st = evaluate_coarse_to_fine(
                lambda x: torch.sigmoid(logits(torch.from_numpy(
                    np.ascontiguousarray(x, dtype=np.float32)).to(z.device))).cpu().numpy(),
                res, hint=None if hint_vol is None else reconstruction_hint(hint_vol[b:b + 1]))
            out[b] = torch.from_numpy(values.reshape(-1) >= 0.5).to(z.device)
            read = st["points_evaluated"]
        if stats is not None:
            stats["points_evaluated"] = stats.get("points_evaluated", 0) + int(read)
    return out.reshape(len(z), 1, res, res, res)


def placed_decoder_occupancy(dec, z: torch.Tensor, rec: torch.Tensor, s: torch.Tensor,
                             t: torch.Tensor, res: int, dense: bool = False) -> torch.Tensor:
    """``decoder_occupancy`` placed by (s, t) in the shape box."""
    return decoder_occupancy(dec, z, rec, res, placement=(s, t), dense=dense)


@torch.no_grad()
def evaluate_placement(ae, loc_aware, loc_geo, data: PartData, idx: np.ndarray, device,
                       bs: int = 32, refiner=None, decoder=None,
                       labels: Sequence[str] | None = None) -> dict:
    """Placement metrics on test parts (fractions), each part placed given the rest of its shape.

    As at suggestion time the heads see the PCN's reconstruction, and the placed-part IoU is
    that reconstruction resampled by the predicted (s, t) against the ground-truth placed part,
    at the dataset's 64^3 (``placed_iou``) and at the 32^3 conv resolution (``placed_iou_32``).
    At 32^3 even the ground-truth part at its ground-truth placement scores only ~0.65 (thin
    parts are 1-2 voxels), so 32^3 mostly measures resampling; ``placed_iou_ceiling`` (GT part,
    GT placement, 64^3) and ``placed_iou_gt_placement`` (reconstruction, GT placement) say how
    much of the gap is placement. ``geometry_only_*``: the paper's head, from the part alone.
    With a ``refiner`` the assembly-aware figures are after its corrections (against the 64^3
    assembly of the other parts), and ``unrefined_*`` keep the head's own.

    With the implicit ``decoder`` (the evaluation's models section, once it is trained) the
    part is what a suggestion shows instead: the decoder's surface at the placement
    (``placed_decoder_occupancy``), so ``placed_iou`` and ``placed_iou_gt_placement`` are
    that, and the reconstruction's figures move to ``placed_iou_voxel`` and
    ``placed_iou_gt_placement_voxel``. Only for the assembly-aware head as placed (refined):
    decoding a part costs about what meshing it does; the other heads' ``*placed_iou`` stay
    voxel figures.

    ``labels`` (each part's label name, indexed like the dataset's parts): also ``by_label``,
    the shipped head's figures per label (which parts the rest of their shape places badly).
    """
    ae.eval()
    loc_aware.eval()
    loc_geo.eval()
    acc = {k: ([], [], [], [], [], []) for k in ("", "geometry_only_")
           + (("unrefined_",) if refiner is not None else ())}
    if refiner is not None:
        refiner.eval()
    if decoder is not None:
        decoder.eval()
    pcn, ceiling, gt_place, gt_place_dec = [], [], [], []
    r64 = data.res64
    for a in range(0, len(idx), bs):
        i = idx[a:a + bs]
        vol = data.part32[i].float().to(device)
        gt32 = binarize(data.placed32[i].float().to(device))
        gt64 = torch.from_numpy(_unpack(data.placed64[i], r64)[:, None]).to(device)
        s, t = data.scale[i].to(device), data.translation[i].to(device)
        logits, z = ae(vol)
        rec = torch.sigmoid(logits)
        pcn.append(iou(binarize(rec), binarize(vol)).cpu())
        others = data.others32[i].float().to(device)
        y = ae.encode(others)
        preds = {"": loc_aware(rec, y, others), "geometry_only_": loc_geo(rec)}
        if refiner is not None:
            preds["unrefined_"] = preds[""]
            preds[""] = refiner.refine(rec, assembly_batch(data, i).to(device), *preds[""])
        for key, (s_hat, t_hat) in preds.items():
            acc[key][0].append(torch.linalg.vector_norm(t_hat - t, dim=1).cpu())
            acc[key][5].append((t_hat - t).abs().cpu())
            acc[key][1].append(((s_hat - s).abs() / s).cpu())
            acc[key][2].append(iou(binarize(frames.place_volume(rec, s_hat, t_hat, r64)),
                                   gt64).cpu())
            acc[key][3].append(iou(binarize(frames.place_volume(rec, s_hat, t_hat, RES)),
                                   gt32).cpu())
            if decoder is not None and key == "":  # the head that ships
                acc[key][4].append(iou(placed_decoder_occupancy(decoder, z, rec, s_hat, t_hat,
                                                                r64), gt64).cpu())
        part64 = torch.from_numpy(_unpack(data.part64[i], r64)[:, None]).float().to(device)
        ceiling.append(iou(binarize(frames.place_volume(part64, s, t, r64)), gt64).cpu())
        gt_place.append(iou(binarize(frames.place_volume(rec, s, t, r64)), gt64).cpu())
        if decoder is not None:
            gt_place_dec.append(iou(placed_decoder_occupancy(decoder, z, rec, s, t, r64),
                                    gt64).cpu())
    out = {"pcn_iou": float(torch.cat(pcn).mean()), "n_test_parts": int(len(idx)),
           "placed_iou_ceiling": float(torch.cat(ceiling).mean()),
           "placed_iou_gt_placement": float(torch.cat(gt_place).mean())}
    voxel = "_voxel" if decoder is not None else ""
    if decoder is not None:
        out["placed_iou_gt_placement_voxel"] = out["placed_iou_gt_placement"]
        out["placed_iou_gt_placement"] = float(torch.cat(gt_place_dec).mean())
    if labels is not None:
        te, _, pi, _, pid, txyz = acc[""]
        out["by_label"] = placement_by_label(
            [labels[int(p)] for p in idx], torch.cat(pid or pi),
            torch.cat(gt_place_dec or gt_place), torch.cat(te), torch.cat(txyz))
    for key, (te, se, pi, pi32, pid, _) in acc.items():
        out[f"{key}placement_translation_error"] = float(torch.cat(te).mean())
        out[f"{key}placement_scale_error"] = float(torch.cat(se).median())
        out[f"{key}placed_iou{voxel if pid else ''}"] = float(torch.cat(pi).mean())
        out[f"{key}placed_iou_32"] = float(torch.cat(pi32).mean())
        if pid:
            out[f"{key}placed_iou"] = float(torch.cat(pid).mean())
    return out


def placement_by_label(names: Sequence[str], placed: torch.Tensor, gt_placement: torch.Tensor,
                       t_err: torch.Tensor, t_err_xyz: torch.Tensor) -> dict:
    """Per label: parts, mean placed IoU, mean IoU at the true placement, mean translation
    error and its mean absolute x, y, z components (shape units)."""
    out = {}
    for name in sorted(set(names)):
        m = torch.tensor([n == name for n in names])
        out[name] = {"parts": int(m.sum()), "placed_iou": float(placed[m].mean()),
                     "placed_iou_gt_placement": float(gt_placement[m].mean()),
                     "translation_error": float(t_err[m].mean()),
                     "translation_error_xyz": [float(v) for v in t_err_xyz[m].mean(0)]}
    return out


def evaluate_pcn(ae, loc_aware, loc_geo, data: PartData, idx: np.ndarray, device,
                 bs: int = 32) -> dict:
    """Test metrics of the PCN stage: reconstruction IoU and both heads' placement."""
    return evaluate_placement(ae, loc_aware, loc_geo, data, idx, device, bs)


def _pcn_step(ae, loc_geo, loc_aw, opts: dict, data: PartData, i: np.ndarray,
              subset_rng: np.random.Generator, device, tcfg: PCNTrainConfig, joint: bool,
              teacher: bool) -> dict:
    """One optimisation step on batch ``i``; ``joint=False`` trains the localisers only."""
    vol = data.part32[i].float().to(device)
    placed_gt = data.placed32[i].float().to(device)
    s, t = data.scale[i].to(device), data.translation[i].to(device)
    # y in eval mode (running BN stats), exactly as it is computed at suggestion time;
    # detached: the localisation loss does not reshape the shared encoder.
    ae.eval()
    with torch.no_grad():
        asm = assembly_volumes(data, i, subset_rng).to(device)
        y = ae.encode(asm)
    ae.train(joint)
    loc_geo.train()
    loc_aw.train()
    with torch.set_grad_enabled(joint):
        logits, _ = ae(vol)
    loc_in = vol if teacher else torch.sigmoid(logits).detach()
    lg = pcn_losses(logits, vol, placed_gt, *loc_geo(loc_in), s, t, tcfg.recon_loss,
                    tcfg.iou_weight)
    la = pcn_losses(logits, vol, placed_gt, *loc_aw(loc_in, y, asm), s, t,
                    tcfg.recon_loss, tcfg.iou_weight)
    loss = lg["recon"] + sum(lg[k] + la[k] for k in ("placed", "scale", "translation"))
    for o in opts.values():
        o.zero_grad(set_to_none=True)
    loss.backward()
    if joint:
        opts["ae"].step()
    opts["geo"].step()
    opts["aw"].step()
    return {"loss": loss.item(), "recon": lg["recon"].item(),
            "geo_t": lg["translation"].item(), "aw_t": la["translation"].item(),
            "geo_s": lg["scale"].item(), "aw_s": la["scale"].item()}


def train_pcn(run_dir: str | Path, data: PartData, device: str = "cpu", seed: int = 0,
              epochs_scale: float = 1.0, ae_cfg: AutoencoderConfig | None = None,
              loc_cfg: LocalizerConfig | None = None, tcfg: PCNTrainConfig | None = None,
              eval_every: int = 5, progress: bool = True) -> dict:
    """Train the autoencoder and both localisers; save weights; return test metrics."""
    run_dir = Path(run_dir)
    ae_cfg = ae_cfg or AutoencoderConfig(res=RES)
    loc_cfg = loc_cfg or LocalizerConfig(res=RES, latent_dim=ae_cfg.latent_dim)
    tcfg = tcfg or PCNTrainConfig()
    epochs = max(1, int(round(tcfg.epochs * epochs_scale)))
    geo_cfg, aw_cfg = _head_configs(loc_cfg)
    torch.manual_seed(seed)
    ae = PartAutoencoder(ae_cfg).to(device)
    loc_geo = Localizer(geo_cfg).to(device)
    loc_aw = Localizer(aw_cfg).to(device)
    # Separate optimisers, each over its own module's parameters only.
    opts = {"ae": torch.optim.Adam(ae.parameters(), tcfg.lr_ae, weight_decay=tcfg.weight_decay),
            "geo": torch.optim.Adam(loc_geo.parameters(), tcfg.lr_loc),
            "aw": torch.optim.Adam(loc_aw.parameters(), tcfg.lr_loc)}
    e_joint = max(1, int(math.ceil(epochs * (1 - tcfg.loc_only_frac))))
    e_tf = int(epochs * tcfg.teacher_forcing_frac)
    full_cfg = {"ae": ae_cfg.to_dict(), "loc": loc_cfg.to_dict(), "train": tcfg.to_dict(),
                "epochs": epochs, "seed": seed, "n_train": int(len(data.train))}
    ckpt_path = run_dir / "ckpt" / "pcn.pt"
    log = JsonlLog(run_dir / "logs" / "pcn.jsonl")
    start = _resume(_load_ckpt(ckpt_path, full_cfg), {"ae": ae, "geo": loc_geo, "aw": loc_aw},
                    opts, "pcn", epochs)

    def lr_factor(e: int) -> float:  # cosine decay within each phase
        if e < e_joint:
            return 0.5 * (1 + math.cos(math.pi * e / e_joint)) * 0.95 + 0.05
        n = max(1, epochs - e_joint)
        return 0.5 * (1 + math.cos(math.pi * (e - e_joint) / n)) * 0.95 + 0.05

    for epoch in range(start, epochs):
        t0 = time.time()
        joint = epoch < e_joint
        teacher = epoch < e_tf
        f = lr_factor(epoch)
        opts["ae"].param_groups[0]["lr"] = tcfg.lr_ae * f
        for k in ("geo", "aw"):
            opts[k].param_groups[0]["lr"] = tcfg.lr_loc * f
        sums: dict[str, float] = {}
        subset_rng = np.random.default_rng([seed, epoch])
        batches = _batches(data.train, tcfg.batch_size, seed, epoch)
        bar = tqdm(batches, desc=f"pcn {epoch + 1}/{epochs}", leave=False, disable=not progress)
        for i in bar:
            if len(i) < 2:
                continue  # batch norm needs two samples
            rec = _pcn_step(ae, loc_geo, loc_aw, opts, data, i, subset_rng, device, tcfg,
                            joint, teacher)
            for k, v in rec.items():
                sums[k] = sums.get(k, 0.0) + v * len(i)
            if progress:
                bar.set_postfix(loss=f"{rec['loss']:.4f}", t=f"{rec['aw_t']:.3f}")
        n = max(1, len(data.train))
        entry = {"epoch": epoch + 1, "seconds": time.time() - t0, "joint": joint,
                 "teacher_forcing": teacher, **{k: v / n for k, v in sums.items()}}
        if eval_every and ((epoch + 1) % eval_every == 0 or epoch + 1 == epochs):
            entry["test"] = evaluate_pcn(ae, loc_aw, loc_geo, data, data.test, device)
        log.write(**entry)
        if progress:
            print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v)
                              for k, v in entry.items() if k != "test"}),
                  entry.get("test", ""), flush=True)
        _save_ckpt(ckpt_path, {"epoch": epoch + 1, "config": json.dumps(full_cfg, sort_keys=True),
                               "ae": ae.state_dict(), "geo": loc_geo.state_dict(),
                               "aw": loc_aw.state_dict(),
                               **{"opt_" + k: o.state_dict() for k, o in opts.items()}})
    metrics = evaluate_pcn(ae, loc_aw, loc_geo, data, data.test, device)
    wdir = run_dir / "weights"
    weights.save_module(wdir, "pcn", ae.cpu(), ae_cfg, {"train": full_cfg})
    weights.save_module(wdir, "localizer", loc_aw.cpu(), aw_cfg, {"train": full_cfg})
    weights.save_module(wdir, "localizer_geometry_only", loc_geo.cpu(), geo_cfg,
                        {"train": full_cfg})
    _update_metrics(run_dir, "pcn", metrics)
    return metrics


def _schedule(ckpt_path: Path, stage_cfg: dict, done: dict | None) -> dict:
    """The config of a schedule on top of trained weights, given the record ``done`` of the
    one that made them (None: none did): a re-run of that schedule (its checkpoint matches,
    so it resumes), or a new one on top of it (that record kept as its history)."""
    if not done:
        return stage_cfg
    rerun = {**stage_cfg, **{k: done[k] for k in ("from_sha256", "history") if k in done}}
    if _load_ckpt(ckpt_path, rerun, quiet=True):
        return rerun
    return {**stage_cfg, "history": done}


# ----------------------------------------------------------------------------- placement stage
def refine_placement(run_dir: str | Path, data: PartData, device: str = "cpu", seed: int = 0,
                     epochs: int = 10, lr_factor: float = 0.1, progress: bool = True) -> dict:
    """Localiser-only epochs on the run's trained (or unpacked) ``weights/``: the autoencoder
    as it is now and both heads, at ``lr_factor`` of the PCN learning rate, cosine to zero.
    The PCN stage's own localiser-only phase restarts at the full rate and leaves the heads
    noisy (measured on chairs at 3x epochs: translation error 0.0164 when the joint phase
    ends, 0.026 two epochs into the restart, 0.0172 at its end). The autoencoder is untouched,
    so the decoder and PSN stages need not be re-run; the refiner and the sampler read the
    head, so they should.

    Why the weights and not the pcn checkpoint: a reconstruction stage changes the voxel
    decoder whose output the heads place, and only the weights hold that decoder."""
    run_dir = Path(run_dir)
    wdir = run_dir / "weights"
    if not (wdir / "pcn.safetensors").is_file() or not (wdir / "localizer.safetensors").is_file():
        raise SystemExit(f"{wdir}: run the pcn stage first (or unpack a bundle there)")
    rec = json.loads((wdir / "pcn.json").read_text())
    loc_rec = json.loads((wdir / "localizer.json").read_text())
    full_cfg = (rec.get("extra") or {}).get("train") or (loc_rec.get("extra") or {})["train"]
    tcfg = PCNTrainConfig.from_dict(full_cfg["train"])
    torch.manual_seed(seed)
    ae = weights.load_module(wdir, "pcn", PartAutoencoder, AutoencoderConfig, device=device)
    loc_aw = weights.load_module(wdir, "localizer", Localizer, LocalizerConfig, device=device)
    loc_geo = weights.load_module(wdir, "localizer_geometry_only", Localizer, LocalizerConfig,
                                  device=device)
    opts = {"geo": torch.optim.Adam(loc_geo.parameters(), tcfg.lr_loc * lr_factor),
            "aw": torch.optim.Adam(loc_aw.parameters(), tcfg.lr_loc * lr_factor)}
    stage_cfg = {"pcn_sha256": rec["sha256"], "from_sha256": loc_rec["sha256"],
                 "epochs": epochs, "lr_factor": lr_factor, "seed": seed}
    ckpt_path = run_dir / "ckpt" / "placement.pt"
    stage_cfg = _schedule(ckpt_path, stage_cfg, (loc_rec.get("extra") or {}).get("placement"))
    start = _resume(_load_ckpt(ckpt_path, stage_cfg), {"geo": loc_geo, "aw": loc_aw}, opts,
                    "placement", epochs)
    log = JsonlLog(run_dir / "logs" / "placement.jsonl")
    if start == 0:
        log.write(epoch=0, test=evaluate_pcn(ae, loc_aw, loc_geo, data, data.test, device))
    for epoch in range(start, epochs):
        t0 = time.time()
        f = 0.5 * (1 + math.cos(math.pi * epoch / epochs))
        for o in opts.values():
            o.param_groups[0]["lr"] = tcfg.lr_loc * lr_factor * f
        sums: dict[str, float] = {}
        subset_rng = np.random.default_rng([seed, 1000 + epoch])
        batches = _batches(data.train, tcfg.batch_size, seed, 1000 + epoch)
        bar = tqdm(batches, desc=f"placement {epoch + 1}/{epochs}", leave=False,
                   disable=not progress)
        for i in bar:
            if len(i) < 2:
                continue
            rec = _pcn_step(ae, loc_geo, loc_aw, opts, data, i, subset_rng, device, tcfg,
                            False, False)
            for k, v in rec.items():
                sums[k] = sums.get(k, 0.0) + v * len(i)
        entry = {"epoch": epoch + 1, "seconds": time.time() - t0,
                 **{k: v / max(1, len(data.train)) for k, v in sums.items()}}
        log.write(**entry)
        if progress:
            print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v)
                              for k, v in entry.items()}), flush=True)
        _save_ckpt(ckpt_path, {"epoch": epoch + 1, "config": json.dumps(stage_cfg, sort_keys=True),
                               "geo": loc_geo.state_dict(), "aw": loc_aw.state_dict(),
                               **{"opt_" + k: o.state_dict() for k, o in opts.items()}})
    metrics = evaluate_pcn(ae, loc_aw, loc_geo, data, data.test, device)
    log.write(epoch=epochs, test=metrics)
    extra = {"train": full_cfg, "placement": stage_cfg}
    weights.save_module(wdir, "localizer", loc_aw.cpu(), loc_aw.cfg, extra)
    weights.save_module(wdir, "localizer_geometry_only", loc_geo.cpu(), loc_geo.cfg, extra)
    _update_metrics(run_dir, "pcn", metrics)
    return metrics


# ----------------------------------------------------------------------------- reconstruction stage
def refine_reconstruction(run_dir: str | Path, data: PartData, device: str = "cpu",
                          seed: int = 0, epochs: int = 20, lr_factor: float = 0.3,
                          progress: bool = True) -> dict:
    """More epochs for the PCN's voxel decoder alone, encoder frozen, from the run's trained
    ``weights/pcn`` (a trained or an unpacked run), at ``lr_factor`` of the PCN learning rate,
    cosine to zero; batch norm keeps its running statistics (eval mode), so what trains is what
    is evaluated.

    Why: the joint phase ends while the decoder still improves, and the encoder must stay as
    it is: every latent the PSNs, the prior and the classifier learned would change with it.
    With the encoder frozen they stay valid. The localisers, the refiner and the implicit
    decoder's voxel prior see the new reconstruction, so this returns their re-measured
    placement figures (``evaluate_placement``) and the decoder stage may follow
    (``--warm-start``)."""
    run_dir = Path(run_dir)
    wdir = run_dir / "weights"
    if not (wdir / "pcn.safetensors").is_file():
        raise SystemExit(f"{wdir}/pcn.safetensors: run the pcn stage first")
    rec = json.loads((wdir / "pcn.json").read_text())
    ae = weights.load_module(wdir, "pcn", PartAutoencoder, AutoencoderConfig, device=device)
    tcfg = PCNTrainConfig.from_dict((rec.get("extra") or {}).get("train", {}).get("train", {}))
    trained = [p for m in (ae.dec_fc, ae.decoder) for p in m.parameters()]
    for p in ae.encoder.parameters():
        p.requires_grad_(False)
    for p in ae.enc_fc.parameters():
        p.requires_grad_(False)
    opt = torch.optim.Adam(trained, tcfg.lr_ae * lr_factor)
    stage_cfg = {"from_sha256": rec["sha256"], "epochs": epochs, "lr_factor": lr_factor,
                 "seed": seed, "recon_loss": tcfg.recon_loss, "iou_weight": tcfg.iou_weight}
    ckpt_path = run_dir / "ckpt" / "reconstruction.pt"
    stage_cfg = _schedule(ckpt_path, stage_cfg, (rec.get("extra") or {}).get("reconstruction"))
    start = _resume(_load_ckpt(ckpt_path, stage_cfg), {"ae": ae}, {"ae": opt},
                    "reconstruction", epochs)
    ae.eval()  # batch norm on its running statistics throughout
    with torch.no_grad():  # the frozen encoder's latents, once
        z_all = torch.cat([ae.encode(data.part32[a:a + 128].float().to(device))
                           for a in range(0, data.part32.shape[0], 128)])
    log = JsonlLog(run_dir / "logs" / "reconstruction.jsonl")
    if start == 0:
        log.write(epoch=0, test_pcn_iou=_recon_iou(ae, z_all, data, data.test))
    for epoch in range(start, epochs):
        t0 = time.time()
        opt.param_groups[0]["lr"] = tcfg.lr_ae * lr_factor * 0.5 * (
            1 + math.cos(math.pi * epoch / epochs))
        tot = 0.0
        batches = _batches(data.train, tcfg.batch_size, seed, 2000 + epoch)
        for i in tqdm(batches, desc=f"reconstruction {epoch + 1}/{epochs}", leave=False,
                      disable=not progress):
            vol = data.part32[i].float().to(device)
            logits = ae.decode(z_all[i])
            loss = recon_loss(logits, vol, tcfg.recon_loss, tcfg.iou_weight).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            tot += loss.item() * len(i)
        entry = {"epoch": epoch + 1, "seconds": time.time() - t0,
                 "recon": tot / max(1, len(data.train)),
                 "test_pcn_iou": _recon_iou(ae, z_all, data, data.test)}
        log.write(**entry)
        if progress:
            print(json.dumps(entry), flush=True)
        _save_ckpt(ckpt_path, {"epoch": epoch + 1, "config": json.dumps(stage_cfg, sort_keys=True),
                               "ae": ae.state_dict(), "opt_ae": opt.state_dict()})
    extra = {**(rec.get("extra") or {}), "reconstruction": stage_cfg}
    weights.save_module(wdir, "pcn", ae.cpu(), ae.cfg, extra)
    ae.to(device)
    heads = [weights.load_module(wdir, n, device=device)
             for n in ("localizer", "localizer_geometry_only")]
    refiner = (weights.load_module(wdir, "refiner", device=device)
               if (wdir / "refiner.safetensors").is_file() else None)
    metrics = evaluate_placement(ae, *heads, data, data.test, device, refiner=refiner)
    log.write(epoch=epochs, test=metrics)
    _update_metrics(run_dir, "pcn", metrics)
    return metrics


@torch.no_grad()
def _recon_iou(ae, z: torch.Tensor, data: PartData, idx: np.ndarray, bs: int = 64) -> float:
    return float(torch.cat([iou(binarize(torch.sigmoid(ae.decode(z[idx[a:a + bs]]))),
                                binarize(data.part32[idx[a:a + bs]].float().to(z.device)))
                            for a in range(0, len(idx), bs)]).mean())


# ----------------------------------------------------------------------------- decoder stage
def _part_latents(ae, data: PartData, device, bs: int = 128) -> torch.Tensor:
    ae.eval()
    out = []
    with torch.no_grad():
        for a in range(0, data.part32.shape[0], bs):
            out.append(ae.encode(data.part32[a:a + bs].float().to(device)).cpu())
    return torch.cat(out)


@torch.no_grad()
def _voxel_priors(ae, z: torch.Tensor, device, bs: int = 128) -> torch.Tensor:
    """The PCN's reconstruction of each latent, ``float16 [P, 1, 32, 32, 32]`` in [0, 1]."""
    ae.eval()
    return torch.cat([torch.sigmoid(ae.decode(z[a:a + bs].to(device))).half().cpu()
                      for a in range(0, z.shape[0], bs)])


def _coarse_targets(data: PartData, res: int) -> torch.Tensor:
    """Occupancy [P, res^3] (bool) at the voxel centres of a coarse res^3 grid (>= 0.5 pooled)."""
    if res == RES:
        return binarize(data.part32.float()).reshape(data.part32.shape[0], -1)
    k = RES // res
    return binarize(F.avg_pool3d(data.part32.float(), k)).reshape(data.part32.shape[0], -1)


@torch.no_grad()
def evaluate_decoder(dec, z: torch.Tensor, data: PartData, idx: np.ndarray, device,
                     priors: torch.Tensor | None = None, dense: bool = False) -> float:
    """Mean IoU of the decoder at the 64^3 voxel centres (threshold 0.5) vs the GT part grid
    (read coarse to fine unless ``dense``: ``decoder_occupancy``)."""
    dec.eval()
    ious = []
    for p in idx:
        gt = torch.from_numpy(_unpack(data.part64[p:p + 1], data.res64).reshape(1, -1))
        rec = None if priors is None else priors[p:p + 1].float().to(device)
        pred = decoder_occupancy(dec, z[p:p + 1].to(device), rec, data.res64, dense=dense)
        ious.append(iou(pred.reshape(1, -1).cpu(), gt))
    return float(torch.cat(ious).mean())


def train_decoder(run_dir: str | Path, data: PartData, samples: tuple | None = None,
                  device: str = "cpu", seed: int = 0, epochs_scale: float = 1.0,
                  cfg: ImplicitConfig | None = None, tcfg: DecoderTrainConfig | None = None,
                  eval_parts: int = 32, progress: bool = True,
                  warm_start: float | None = None) -> dict:
    """Train the implicit decoder on frozen PCN latents, coarse to fine; save; return metrics.

    ``samples``: the dataset's (sample_points float [P, K, 3], sample_occ [P, K]) or None.
    ``eval_parts``: test parts (seeded choice) for the dense 64^3 IoU; 0 = all test parts.
    ``warm_start``: go on training the run's own decoder for another cosine schedule, all of
    it on the fine (64^3) points, from this fraction of the base learning rate (after the
    reconstruction stage has changed the voxel prior it reads, or simply for more epochs).
    """
    run_dir = Path(run_dir)
    ae = weights.load_module(run_dir / "weights", "pcn", PartAutoencoder, AutoencoderConfig,
                             device=device)
    z_all = _part_latents(ae, data, device)
    tcfg = tcfg or DecoderTrainConfig()
    warm = None
    if warm_start is not None:
        wdir = run_dir / "weights"
        if not (wdir / "decoder.safetensors").is_file():
            raise SystemExit(f"{wdir}/decoder.safetensors: nothing to warm-start from")
        rec = json.loads((wdir / "decoder.json").read_text())
        start_model = weights.load_module(wdir, "decoder", ImplicitDecoder, ImplicitConfig)
        cfg = start_model.cfg  # the architecture it was trained with
        warm = {"sha256": rec["sha256"], "lr_scale": warm_start,
                "history": (rec.get("extra") or {}).get("train", {})}
    cfg = cfg or ImplicitConfig(latent_dim=ae.cfg.latent_dim, voxel_prior=True, prior_stencil=1)
    priors = _voxel_priors(ae, z_all, device) if cfg.voxel_prior else None
    epochs = max(1, int(round(tcfg.epochs * epochs_scale)))
    e16 = 0 if warm else int(epochs * tcfg.frac_16)
    e32 = 0 if warm else e16 + int(epochs * tcfg.frac_32)
    lr = tcfg.lr * (warm_start if warm else 1.0)
    torch.manual_seed(seed)
    dec = ImplicitDecoder(cfg)
    if warm:
        dec.load_state_dict(start_model.state_dict())
    dec = dec.to(device)
    opt = torch.optim.Adam(dec.parameters(), lr)
    full_cfg = {"dec": cfg.to_dict(), "train": tcfg.to_dict(), "epochs": epochs, "seed": seed,
                "n_train": int(len(data.train))}
    if warm:
        full_cfg["warm_start"] = warm
    ckpt_path = run_dir / "ckpt" / "decoder.pt"
    log = JsonlLog(run_dir / "logs" / "decoder.jsonl")
    start = 0
    state = _load_ckpt(ckpt_path, full_cfg)
    if state is not None:
        dec.load_state_dict(state["dec"])
        opt.load_state_dict(state["opt"])
        start = int(state["epoch"])
        print(f"[decoder] resuming at epoch {start}/{epochs}")
    coarse = {16: (frames.grid_centres(16), _coarse_targets(data, 16)),
              32: (frames.grid_centres(32), _coarse_targets(data, 32))}
    fine_pts = frames.grid_centres(data.res64)
    if samples is not None:
        s_pts = torch.as_tensor(np.asarray(samples[0], np.float32))
        s_occ = torch.as_tensor(np.asarray(samples[1]).astype(np.float32))
    rng = np.random.default_rng(seed)
    erng = np.random.default_rng([seed, 1])
    eval_idx = data.test if not eval_parts or eval_parts >= len(data.test) else np.sort(
        erng.choice(data.test, eval_parts, replace=False))
    m = tcfg.points_per_part
    for epoch in range(start, epochs):
        t0 = time.time()
        phase = 16 if epoch < e16 else 32 if epoch < e32 else 64
        f = 0.5 * (1 + math.cos(math.pi * epoch / epochs)) * 0.95 + 0.05
        opt.param_groups[0]["lr"] = lr * f
        rng = np.random.default_rng([seed, epoch])
        dec.train()
        tot, cnt = 0.0, 0
        batches = _batches(data.train, tcfg.batch_size, seed, epoch)
        bar = tqdm(batches, desc=f"decoder {epoch + 1}/{epochs} @{phase}", leave=False,
                   disable=not progress)
        for i in bar:
            b = len(i)
            if phase in coarse:
                cp, co = coarse[phase]
                sel = torch.from_numpy(rng.integers(0, cp.shape[0], (b, m)))
                pts = cp[sel]
                occ = co[torch.from_numpy(i)[:, None], sel].float()
            else:
                # half: 64^3 voxel centres of the GT grid; half: the dataset's near-surface and
                # uniform samples (or more voxel centres if the dataset has none)
                m_s = m // 2 if samples is not None else 0
                g = torch.from_numpy(_unpack(data.part64[i], data.res64).reshape(b, -1))
                sel = torch.from_numpy(rng.integers(0, fine_pts.shape[0], (b, m - m_s)))
                pts = fine_pts[sel]
                occ = g[torch.arange(b)[:, None], sel].float()
                if m_s:
                    k = torch.from_numpy(rng.integers(0, s_pts.shape[1], (b, m_s)))
                    ti = torch.from_numpy(i)[:, None]
                    pts = torch.cat([pts, s_pts[ti, k]], 1)
                    occ = torch.cat([occ, s_occ[ti, k]], 1)
            vox = None if priors is None else priors[torch.from_numpy(i)].float().to(device)
            logits = dec(pts.to(device), z_all[i].to(device), vox)
            loss = F.binary_cross_entropy_with_logits(logits, occ.to(device))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            tot += loss.item() * b
            cnt += b
            if progress:
                bar.set_postfix(loss=f"{loss.item():.4f}")
        entry = {"epoch": epoch + 1, "phase": phase, "seconds": time.time() - t0,
                 "loss": tot / max(1, cnt)}
        log.write(**entry)
        if progress:
            print(json.dumps(entry), flush=True)
        _save_ckpt(ckpt_path, {"epoch": epoch + 1, "config": json.dumps(full_cfg, sort_keys=True),
                               "dec": dec.state_dict(), "opt": opt.state_dict()})
    t0 = time.time()
    metrics = {"decoder_iou": evaluate_decoder(dec, z_all, data, eval_idx, device,
                                               priors=priors),
               "decoder_iou_parts": int(len(eval_idx))}
    metrics["decoder_eval_seconds"] = time.time() - t0
    log.write(test=metrics)
    weights.save_module(run_dir / "weights", "decoder", dec.cpu(), cfg, {"train": full_cfg})
    _update_metrics(run_dir, "decoder", metrics)
    return metrics
