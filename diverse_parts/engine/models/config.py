"""Hyper-parameters of every model as dataclasses, saved as JSON beside the weights.

``to_dict()`` gives plain JSON types; ``from_dict()`` ignores unknown keys (so older files load
after a field is added) and turns lists back into tuples.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, TypeVar

T = TypeVar("T", bound="ConfigBase")


def check_share(name: str, v: object) -> None:
    """Refuse a share (a pull, a fraction) outside [0, 1] when a config is made, not when it is
    first used."""
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v <= 1:
        raise ValueError(f"{name} must be a share between 0 and 1, not {v!r}")


@dataclass
class ConfigBase:
    def to_dict(self) -> dict[str, Any]:
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = list(v) if isinstance(v, tuple) else v
        return out

    @classmethod
    def from_dict(cls: type[T], d: dict[str, Any]) -> T:
        names = {f.name: f for f in dataclasses.fields(cls)}
        kw = {}
        for k, v in d.items():
            if k in names:
                kw[k] = tuple(v) if isinstance(v, list) else v
        return cls(**kw)


@dataclass
class AutoencoderConfig(ConfigBase):
    """Volumetric part autoencoder at ``res``^3 (4 stride-2 convs: 32 -> 2)."""
    res: int = 32
    channels: tuple = (16, 32, 64, 128)
    latent_dim: int = 128
    leaky: float = 0.2


@dataclass
class LocalizerConfig(ConfigBase):
    """Localisation network (4 convs + FC) -> scale s in (0,1), translation t in [-0.5,0.5]^3.

    ``assembly_aware``: also feed the assembly code y (latent_dim) after the conv features.
    """
    res: int = 32
    # narrower than the autoencoder: it regresses 4 numbers, and 3-D convs dominate CPU time
    channels: tuple = (8, 16, 32, 64)
    hidden: tuple = (128, 64)
    latent_dim: int = 128
    assembly_aware: bool = False
    # assembly-aware only: a second conv stack also sees the assembly volume itself (shape
    # frame), so placement can reason about where the other parts are, not only their code.
    # False for weights trained before it existed (their configs lack the key).
    assembly_convs: bool = False
    leaky: float = 0.2


@dataclass
class ImplicitConfig(ConfigBase):
    """IM-NET style decoder; (xyz, z) re-concatenated at every hidden layer."""
    latent_dim: int = 128
    # Decoding is ~75 % of a suggestion round on a CPU; 192-192-96 costs ~57k multiply-adds
    # per point against ~100k for 256-256-128 (the voxel prior carries most of the shape).
    hidden: tuple = (192, 192, 96)
    leaky: float = 0.02
    # Also feed every layer the PCN's own 32^3 reconstruction of z, sampled trilinearly at the
    # point: the MLP then refines a field that is already about right instead of learning it
    # from z alone (which 2-core training budgets leave badly underfit). False for old weights.
    voxel_prior: bool = False
    # With the voxel prior: also sample it at the 3^3 (stencil 1) neighbouring voxel centres of
    # the point, so the MLP sees the local shape of the field and can place a boundary inside a
    # 32^3 voxel. Chair v5, same latents: 64^3 IoU 0.785 on all test parts after 50 epochs,
    # against 0.745 for the single sample after 75 (which equals the upsampled prior). 0 = off.
    prior_stencil: int = 0


@dataclass
class PCNTrainConfig(ConfigBase):
    # Measured fwd+bwd per batch of 16 (AE + both localisers), 2 CPU cores: 0.33 s when the
    # cores were nearly free, up to 3.3 s when shared with other jobs. ~1600 train parts = 100
    # batches: ~40-60 s/epoch on free cores -> 20 epochs ~15-20 min. logs/pcn.jsonl records
    # seconds per epoch; scale with --epochs-scale if the machine is slower.
    epochs: int = 20
    batch_size: int = 16
    lr_ae: float = 1e-3
    lr_loc: float = 1e-3
    # first fraction of epochs: the localiser sees the GT part volume (teacher forcing)
    teacher_forcing_frac: float = 0.3
    # last fraction: AE frozen, only the localisers train (the paper's "STN only" phase)
    loc_only_frac: float = 0.2
    # "bce+iou": BCE plus a soft-IoU term (weight iou_weight). Measured on chairs, 4 epochs:
    # test IoU 0.48 against 0.33 for BCE alone; thin parts stop collapsing to empty.
    recon_loss: str = "bce+iou"  # or "bce", "mse"
    iou_weight: float = 0.5
    weight_decay: float = 0.0


@dataclass
class DecoderTrainConfig(ConfigBase):
    # Measured ~1.4 s per batch of 32 parts x 1024 points on 2 *shared* CPU cores (FLOP count
    # suggests ~0.3 s on free cores): 50 batches/epoch -> 25 epochs ~7-30 min.
    epochs: int = 25
    batch_size: int = 32
    points_per_part: int = 1024
    lr: float = 1e-3
    # coarse-to-fine schedule: fractions of epochs spent on 16^3, then 32^3 grid points; the rest
    # on dataset near-surface/uniform samples mixed with 64^3 voxel centres
    frac_16: float = 0.1
    frac_32: float = 0.25


@dataclass
class RefinerConfig(ConfigBase):
    """Placement refiner: corrects (s, t) from a window around the placed part.

    The window is the part's own frame widened by ``window`` (1.25: a quarter of the part's size
    of context around it) sampled at ``res``^3, so small parts are seen at a finer step than
    the 32^3 shape grid. Each step moves t by at most ``max_step`` part widths per axis and s
    by at most a factor exp(+-max_step).
    """
    res: int = 32
    window: float = 1.25
    channels: tuple = (16, 32, 64, 64)  # ~0.56 M parameters: a bundle stays under 15 MiB
    hidden: tuple = (256,)
    max_step: float = 0.15
    steps: int = 2
    leaky: float = 0.2
