"""Part suggestion networks (PSNs): conditional generators over the 128-d part latent.

Common interface, shared by every kind ("mdn", "cgan", "cimle", "cddpm"):

- ``loss(y [B, C], z [B, D]) -> dict[str, Tensor]`` with key ``"loss"`` (the quantity an optimiser
  minimises; the cGAN also reports its generator/discriminator parts and trains through
  ``train_step``).
- ``sample(y [B, C], n, generator) -> [B, n, D]``: n suggestions per condition, batched over all
  ``B * n`` (no Python loop over suggestions), deterministic for a given ``torch.Generator``.
- ``set_condition_stats(y)``: the condition is standardised with a per-dimension mean/std kept as
  buffers, so training and sampling normalise identically and the statistics ship with the
  weights (the published cDDPM normalised at training only).

``y`` is the PCN encoder's code of the assembly volume and ``z`` the code of the complementing
part; both are sigmoid outputs in (0, 1).
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass, field, fields
from typing import Any

import torch
from torch import nn

from .config import ConfigBase, check_share

KINDS: tuple[str, ...] = ("mdn", "cgan", "cimle", "cddpm")

# kind -> (module, config class, model class); modules are imported lazily so psn.py has no
# import cycle with the per-kind modules (which import PSNBase from here).
_REGISTRY: dict[str, tuple[str, str, str]] = {
    "mdn": ("psn_mdn", "MDNConfig", "MDN"),
    "cgan": ("psn_cgan", "CGANConfig", "CGAN"),
    "cimle": ("psn_cimle", "CIMLEConfig", "CIMLE"),
    "cddpm": ("psn_cddpm", "CDDPMConfig", "CDDPM"),
}


@dataclass
class PSNConfig(ConfigBase):
    """Fields every PSN config has (the per-kind configs extend it)."""

    latent_dim: int = 128   # D: part latent
    cond_dim: int = 128     # C: assembly code
    lr: float = 1e-4
    epochs: int = 300       # training epochs over ref_pairs pairs at epochs_scale = 1
    # epochs are defined for a pair set of this size; train_psn scales them by
    # min(1, ref_pairs / pairs) so a larger pair set keeps the same optimiser-step budget
    ref_pairs: int = 1500
    batch_size: int = 128
    weight_decay: float = 0.0
    # sampled codes are pushed towards 0 and 1 by this factor in logit space (1: as sampled):
    # the encoder's codes are near-binary, a PSN's samples hedge between the corners
    sharpen: float = 1.0
    # after sharpening, each code moves this share of the way to the nearest real part code of
    # its label (the bundle's part bank; 0: as sampled): samples lie off the real parts
    bank_pull: float = 0.0
    # label name -> its own pull, in place of bank_pull for the codes classified as it: where
    # real parts decode worse than samples (the autoencoder drops some chair pedestals' thin
    # star bases), that label may need less
    bank_pull_by_label: dict = field(default_factory=dict)
    # training draws each pair with probability proportional to its target part's distance to
    # the density_k-th nearest training part of its label, raised to this power (0: every pair
    # alike): a PSN under-draws the parts in the sparse regions of its label's codes (the
    # chair's stretcher legs), so those are learned more often
    density_weight: float = 0.0
    density_k: int = 5
    # label name -> its own power, in place of density_weight for that label's pairs: weighting
    # every label at 4 fixed the chair's legs but drew basic arms for 69 % of its arms (33 %
    # in the data), so the weighting can be kept to the label that needs it
    density_weight_by_label: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        # refused when set (--psn-config, export --set), not when the first suggestion is drawn
        pulls = {"bank_pull": self.bank_pull}
        if not isinstance(self.bank_pull_by_label, dict):
            raise ValueError("bank_pull_by_label must map label names to shares, e.g. "
                             '{"legs": 0}')
        pulls.update({f"bank_pull_by_label[{k!r}]": v for k, v in self.bank_pull_by_label.items()})
        for name, v in pulls.items():
            check_share(name, v)
        if not self.density_weight >= 0 or self.density_k < 1:
            raise ValueError("density_weight must be >= 0 and density_k >= 1, not "
                             f"{self.density_weight!r} and {self.density_k!r}")
        if not isinstance(self.density_weight_by_label, dict) or not all(
                isinstance(v, (int, float)) and v >= 0
                for v in self.density_weight_by_label.values()):
            raise ValueError("density_weight_by_label must map label names to powers >= 0, "
                             'e.g. {"legs": 4}, not ' f"{self.density_weight_by_label!r}")

    def density_power(self, label: str) -> float:
        """The pair-weighting power of ``label``'s pairs."""
        return float(self.density_weight_by_label.get(label, self.density_weight))


class PSNBase(nn.Module):
    """Condition normalisation shared by all PSNs."""

    kind: str = ""
    # state-dict prefixes only training needs: a bundle ships without them (weights.py), and a
    # model loaded without them gets them from ``restore_training_only``
    training_only: tuple[str, ...] = ()

    def __init__(self, config: PSNConfig):
        super().__init__()
        self.config = config
        self.register_buffer("y_mean", torch.zeros(config.cond_dim))
        self.register_buffer("y_std", torch.ones(config.cond_dim))

    @torch.no_grad()
    def set_condition_stats(self, y: torch.Tensor) -> None:
        """Per-dimension mean/std of the training conditions (floored: sigmoid codes can have
        near-constant dimensions, which must not be blown up)."""
        self.y_mean.copy_(y.mean(0))
        self.y_std.copy_(y.std(0).clamp_min(1e-2))

    def norm_y(self, y: torch.Tensor) -> torch.Tensor:
        return (y - self.y_mean) / self.y_std

    def restore_training_only(self) -> None:
        """Called after loading weights that lack the ``training_only`` tensors: those keep
        their fresh initialisation unless a kind can rebuild them from what it has."""

    def loss(self, y: torch.Tensor, z: torch.Tensor) -> dict[str, torch.Tensor]:
        raise NotImplementedError

    def sample(self, y: torch.Tensor, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        raise NotImplementedError


def sharpen_codes(z: torch.Tensor, k: float) -> torch.Tensor:
    """sigmoid(k logit(z)): k > 1 moves codes towards 0 and 1, 1 leaves them as they are."""
    if k == 1.0:
        return z
    z = z.clamp(1e-4, 1 - 1e-4)
    return torch.sigmoid(k * torch.log(z / (1 - z)))


def mlp(sizes: list[int], act: type[nn.Module] = nn.LeakyReLU, final_act: nn.Module | None = None) -> nn.Sequential:
    """len(sizes) - 1 linear layers with activations between them."""
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(act(0.2) if act is nn.LeakyReLU else act())
    if final_act is not None:
        layers.append(final_act)
    return nn.Sequential(*layers)


def config_class(kind: str) -> type:
    mod, cfg, _ = _REGISTRY[kind]
    return getattr(importlib.import_module(f".{mod}", __package__), cfg)


def make_config(kind: str, **overrides: Any) -> PSNConfig:
    """Default config of a kind, with overrides (unknown keys are an error)."""
    cls = config_class(kind)
    names = {f.name for f in fields(cls)}
    bad = set(overrides) - names
    if bad:
        raise TypeError(f"{kind}: unknown config fields {sorted(bad)}")
    return cls(**overrides)


def make_psn(kind: str, config: PSNConfig | dict | None = None) -> PSNBase:
    """Build a PSN of ``kind`` from its config (a config object, a dict of fields, or None for
    defaults)."""
    if kind not in _REGISTRY:
        raise KeyError(f"unknown PSN kind {kind!r}; known: {KINDS}")
    mod, _, model = _REGISTRY[kind]
    if config is None:
        config = make_config(kind)
    elif isinstance(config, dict):
        config = config_class(kind).from_dict(config)  # tolerant of extra keys (older files)
    cls = getattr(importlib.import_module(f".{mod}", __package__), model)
    return cls(config)
