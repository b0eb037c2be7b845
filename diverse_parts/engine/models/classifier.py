"""Semantic label classifier on part latents: z [B, 128] -> label logits.

Used to name suggested parts (and to measure semantic diversity of suggestions).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from .config import ConfigBase


@dataclass
class ClassifierConfig(ConfigBase):
    latent_dim: int = 128
    num_labels: int = 4
    hidden: int = 256
    dropout: float = 0.1
    lr: float = 1e-3
    epochs: int = 200
    batch_size: int = 128
    weight_decay: float = 1e-4
    labels: tuple = ()   # label names, index order (documentation for the shipped weights)


class LabelClassifier(nn.Module):
    def __init__(self, config: ClassifierConfig | None = None):
        super().__init__()
        c = self.config = config or ClassifierConfig()
        self.net = nn.Sequential(
            nn.Linear(c.latent_dim, c.hidden), nn.LeakyReLU(0.2), nn.Dropout(c.dropout),
            nn.Linear(c.hidden, c.hidden), nn.LeakyReLU(0.2), nn.Dropout(c.dropout),
            nn.Linear(c.hidden, c.num_labels),
        )

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        # latents are sigmoid outputs in (0, 1): centre them so the first layer sees zero mean
        return self.net(2 * z - 1)

    def loss(self, z: torch.Tensor, label: torch.Tensor) -> dict[str, torch.Tensor]:
        logits = self(z)
        return {"loss": nn.functional.cross_entropy(logits, label),
                "acc": (logits.argmax(-1) == label).float().mean().detach()}

    @torch.no_grad()
    def predict(self, z: torch.Tensor) -> torch.Tensor:
        return self(z).argmax(-1)
