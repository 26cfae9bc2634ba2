"""Trajectory heads on the embedding map, and the one place models are built from config.

``TemporalConvHead``: the embedding's 96 values have no spatial order (they are a
learned code, not a frequency axis), so the head convolves over time only: two 3-wide
1D convolutions of ``channels``, ReLU, dropout, max over time, then five sigmoid outputs
(0 open .. 1 closed). The paper's idea stays: speech feature straight to the five finger
positions, trained on the trajectory error. An optional auxiliary word classifier on
the same pooled features (``aux_classes``) may add a cross-entropy term while training;
it never runs in the node, which only reads the trajectory.

``build_model`` rebuilds either this head or the paper's Table I network
(:class:`traj_cnn.runtime.model.TrajCNN`) from a checkpoint's ``model_config``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import nn
from torch.nn import functional

from traj_cnn.errors import TrajCnnError
from traj_cnn.runtime.model import N_OUTPUTS, TrajCNN

ARCHITECTURES = ("table1", "temporal_conv")


class TemporalConvHead(nn.Module):
    """(batch, 96, frames) -> (batch, 5) in [0, 1]; see the module docstring."""

    def __init__(self, in_shape: tuple[int, int], channels: int = 128, dropout: float = 0.2,
                 aux_classes: int = 0) -> None:
        super().__init__()
        if channels < 1 or not 0.0 <= dropout < 1.0 or aux_classes < 0:
            raise TrajCnnError("temporal_conv needs channels >= 1, dropout in [0, 1) and "
                               "aux_classes >= 0")
        self.in_shape = (int(in_shape[0]), int(in_shape[1]))
        self.channels = channels
        self.dropout_rate = dropout
        self.aux_classes = aux_classes
        self.conv1 = nn.Conv1d(self.in_shape[0], channels, 3, padding=1)
        self.conv2 = nn.Conv1d(channels, channels, 3, padding=1)
        self.dropout = nn.Dropout(dropout)
        self.output = nn.Linear(channels, N_OUTPUTS)
        self.aux = nn.Linear(channels, aux_classes) if aux_classes else None

    def pooled(self, features: torch.Tensor) -> torch.Tensor:
        """The time-pooled hidden code (batch, channels)."""
        x = functional.relu(self.conv1(features))
        x = functional.relu(self.conv2(self.dropout(x)))
        return self.dropout(x.amax(dim=2))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """Trajectories (batch, 5), sigmoid outputs."""
        return torch.sigmoid(self.output(self.pooled(features)))

    def forward_with_aux(self, features: torch.Tensor) -> tuple[torch.Tensor,
                                                                 torch.Tensor | None]:
        """Trajectories and the auxiliary word logits (None without the classifier)."""
        hidden = self.pooled(features)
        logits = self.aux(hidden) if self.aux is not None else None
        return torch.sigmoid(self.output(hidden)), logits

    def trainable_parameter_count(self) -> int:
        """Trainable scalars (the auxiliary classifier included)."""
        return sum(p.numel() for p in self.parameters() if p.requires_grad)

    def config(self) -> dict[str, Any]:
        """Constructor arguments plus the architecture name, for checkpoints."""
        return {"architecture": "temporal_conv", "in_shape": list(self.in_shape),
                "channels": self.channels, "dropout": self.dropout_rate,
                "aux_classes": self.aux_classes}

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> TemporalConvHead:
        """Inverse of ``config``."""
        arguments = {k: v for k, v in config.items() if k != "architecture"}
        arguments["in_shape"] = tuple(arguments["in_shape"])
        return cls(**arguments)


def build_model(config: Mapping[str, Any]) -> nn.Module:
    """The network a checkpoint's ``model_config`` describes (Table I when unnamed)."""
    architecture = config.get("architecture", "table1")
    if architecture == "temporal_conv":
        return TemporalConvHead.from_config(config)
    if architecture == "table1":
        return TrajCNN.from_config({k: v for k, v in config.items() if k != "architecture"})
    raise TrajCnnError(f"unknown architecture {architecture!r}; this code knows "
                       f"{', '.join(ARCHITECTURES)}")
