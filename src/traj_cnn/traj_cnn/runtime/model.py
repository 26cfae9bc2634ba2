"""The paper's CNN (Table I): a 2D speech feature in, five finger positions out.

Why it is kept: it is the paper's network, the reproduction beside the default model,
and its trunk is shared with the keyword-classifier peer. :class:`TrajCNN` has the layers
as the authors' released Keras code has them (171,725 trainable weights);
:func:`geometry_for` adapts them to inputs with fewer rows (log-mel, MFCC).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import nn
from torch.nn import functional

from traj_cnn.errors import TrajCnnError

TABLE_ONE_INPUT = (129, 71)
_TABLE_ONE_SIZES = {  # per axis (rows, frames): conv1 kernel, pool1, conv2 kernel
    "conv1_kernel": (10, 7),
    "pool1": (7, 5),
    "conv2_kernel": (7, 5),
}
_FINAL_MAP = (2, 3)  # rows x frames before flattening, as in Table I
N_OUTPUTS = 5


@dataclasses.dataclass(frozen=True)
class LayerGeometry:
    """Kernel and pool sizes (rows, frames) of the four spatial layers."""

    conv1_kernel: tuple[int, int]
    pool1: tuple[int, int]
    conv2_kernel: tuple[int, int]
    pool2: tuple[int, int]


def geometry_for(in_shape: tuple[int, int]) -> LayerGeometry:
    """Table I's layer sizes adapted to an input of ``in_shape``.

    Other inputs (log-mel, MFCC) have fewer rows. ``geometry_for`` scales the kernel and
    pool sizes of an axis shorter than Table I's by the length ratio and picks the last
    pool so the map before the dense layers is always Table I's 2 x 3; for 129 x 71 it
    gives Table I exactly. The geometry is stored with the model, so a checkpoint rebuilds
    the same layers.
    """
    sizes: dict[str, list[int]] = {"conv1_kernel": [], "pool1": [], "conv2_kernel": [],
                                   "pool2": []}
    for axis, length in enumerate(in_shape):
        scale = min(1.0, length / TABLE_ONE_INPUT[axis])
        k1, p1, k2 = (max(1, math.floor(_TABLE_ONE_SIZES[name][axis] * scale + 0.5))
                      for name in ("conv1_kernel", "pool1", "conv2_kernel"))
        after_conv2 = (length - k1 + 1) // p1 - k2 + 1
        if after_conv2 < _FINAL_MAP[axis]:
            raise TrajCnnError(
                f"a {in_shape[0]} x {in_shape[1]} feature is too small for the network "
                f"(axis {axis} has {length}); use more mel bands or cepstral coefficients"
            )
        for name, value in zip(("conv1_kernel", "pool1", "conv2_kernel", "pool2"),
                               (k1, p1, k2, after_conv2 // _FINAL_MAP[axis]), strict=True):
            sizes[name].append(value)
    return LayerGeometry(**{name: (values[0], values[1]) for name, values in sizes.items()})


def add_table1_trunk(module: nn.Module, geometry: LayerGeometry, conv1_channels: int,
                     conv2_channels: int) -> None:
    """Give ``module`` Table I's conv1 -> pool1 -> norm1 -> conv2 -> pool2 -> norm2.

    As attributes with these names, in this order, so checkpoints keep their keys and a
    seed draws the same initial weights. The keyword-classifier peer uses the same trunk.
    Batch norm: Keras's epsilon (1e-3) but PyTorch's running-average momentum (0.1,
    Keras 0.01 in PyTorch terms): with Keras's, a few hundred steps on a small set leave
    the eval-mode statistics far from the batch ones and validation outputs collapse to
    the relaxed hand.
    """
    module.conv1 = nn.Conv2d(1, conv1_channels, geometry.conv1_kernel)
    module.pool1 = nn.MaxPool2d(geometry.pool1)
    module.norm1 = nn.BatchNorm2d(conv1_channels, eps=1e-3, momentum=0.1)
    module.conv2 = nn.Conv2d(conv1_channels, conv2_channels, geometry.conv2_kernel)
    module.pool2 = nn.MaxPool2d(geometry.pool2)
    module.norm2 = nn.BatchNorm2d(conv2_channels, eps=1e-3, momentum=0.1)


def table1_trunk(module: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """(batch, 1, rows, frames) through :func:`add_table1_trunk`'s layers, flattened."""
    x = module.norm1(module.pool1(functional.relu(module.conv1(x))))
    return torch.flatten(module.norm2(module.pool2(functional.relu(module.conv2(x)))), 1)


def glorot_uniform(layers: Sequence[nn.Module]) -> None:
    """Keras defaults, as the paper used: Glorot-uniform kernels, zero biases."""
    for layer in layers:
        nn.init.xavier_uniform_(layer.weight)
        if layer.bias is not None:
            nn.init.zeros_(layer.bias)


class TrajCNN(nn.Module):
    """Table I regressor.

    Layer by layer, for the 129 x 71 log spectrogram (Keras order and defaults: each
    convolution has its ReLU, then max-pooling, then batch normalisation)::

        input                      1 x 129 x 71
        conv 8 @ 10x7, ReLU        8 x 120 x 65        568
        max-pool 7x5               8 x  17 x 13
        batch norm                 8 x  17 x 13         16
        conv 256 @ 7x5, ReLU     256 x  11 x  9     71,936
        max-pool 5x3             256 x   2 x  3
        batch norm               256 x   2 x  3        512
        flatten                  1,536
        dense 64, ReLU              64              98,368
        dropout 0.5                 64
        dense 5, ReLU                5                 325
                                                   -------
                                                   171,725 trainable

    (The table is the one of the authors' released Keras code for the paper, whose trainable
    count is the paper's 171,725; Keras lists the 528 batch-norm running statistics apart as
    non-trainable, as PyTorch keeps them as buffers.)

    ``final_leak_slope`` > 0 makes the last activation a leaky ReLU while training only,
    so a unit pushed negative still gets a gradient (a dead final ReLU outputs the
    relaxed hand for everything); in eval mode it is always the plain ReLU of Table I.
    """

    def __init__(
        self,
        in_shape: tuple[int, int] = TABLE_ONE_INPUT,
        conv2_channels: int = 256,
        dropout: float = 0.5,
        conv1_channels: int = 8,
        dense_units: int = 64,
        final_leak_slope: float = 0.0,
    ) -> None:
        super().__init__()
        if not 0.0 <= dropout < 1.0:
            raise TrajCnnError(f"dropout must be in [0, 1), got {dropout}")
        if min(conv1_channels, conv2_channels, dense_units) < 1:
            raise TrajCnnError("layer widths must be positive")
        self.in_shape = (int(in_shape[0]), int(in_shape[1]))
        self.geometry = geometry_for(self.in_shape)
        self.conv1_channels = conv1_channels
        self.conv2_channels = conv2_channels
        self.dense_units = dense_units
        self.dropout_rate = dropout
        self.final_leak_slope = final_leak_slope
        self.features_frozen = False

        add_table1_trunk(self, self.geometry, conv1_channels, conv2_channels)
        self.dense1 = nn.Linear(conv2_channels * _FINAL_MAP[0] * _FINAL_MAP[1], dense_units)
        self.dropout = nn.Dropout(dropout)
        self.dense2 = nn.Linear(dense_units, N_OUTPUTS)
        glorot_uniform((self.conv1, self.conv2, self.dense1, self.dense2))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """(batch, rows, frames) or (batch, 1, rows, frames) -> (batch, 5), all >= 0."""
        x = features.unsqueeze(1) if features.dim() == 3 else features
        x = self.dropout(functional.relu(self.dense1(table1_trunk(self, x))))
        x = self.dense2(x)
        if self.training and self.final_leak_slope > 0:
            return functional.leaky_relu(x, self.final_leak_slope)
        return functional.relu(x)

    def freeze_all_but_last(self) -> None:
        """Fine-tuning recipe: only the last dense layer learns; batch norms stay fixed."""
        for name, parameter in self.named_parameters():
            parameter.requires_grad = name.startswith("dense2.")
        self.features_frozen = True
        self.train(self.training)

    def train(self, mode: bool = True) -> TrajCNN:
        """As nn.Module.train, but frozen batch norms keep their running statistics."""
        super().train(mode)
        if self.features_frozen:
            self.norm1.eval()
            self.norm2.eval()
        return self

    def trainable_parameter_count(self) -> int:
        """Number of trainable scalars (the paper's 171,725 at the defaults)."""
        return sum(p.numel() for p in self.parameters() if p.requires_grad)

    def layer_table(self) -> list[tuple[str, tuple[int, ...], int]]:
        """Table I as rows (layer, output shape without batch, trainable parameters)."""
        rows: list[tuple[str, tuple[int, ...], int]] = []
        x = torch.zeros(1, 1, *self.in_shape)
        rows.append(("input", tuple(x.shape[1:]), 0))
        was_training = self.training
        self.eval()
        with torch.no_grad():
            steps = [
                ("conv1+relu", lambda t: functional.relu(self.conv1(t)), self.conv1),
                ("pool1", self.pool1, None),
                ("norm1", self.norm1, self.norm1),
                ("conv2+relu", lambda t: functional.relu(self.conv2(t)), self.conv2),
                ("pool2", self.pool2, None),
                ("norm2", self.norm2, self.norm2),
                ("flatten", lambda t: torch.flatten(t, 1), None),
                ("dense1+relu", lambda t: functional.relu(self.dense1(t)), self.dense1),
                ("dropout", self.dropout, None),
                ("dense2+relu", lambda t: functional.relu(self.dense2(t)), self.dense2),
            ]
            for name, step, owner in steps:
                x = step(x)
                params = 0 if owner is None else sum(p.numel() for p in owner.parameters())
                rows.append((name, tuple(x.shape[1:]), params))
        self.train(was_training)
        return rows

    def config(self) -> dict[str, Any]:
        """Constructor arguments, stored in checkpoints to rebuild the same network."""
        return {
            "in_shape": list(self.in_shape),
            "conv2_channels": self.conv2_channels,
            "dropout": self.dropout_rate,
            "conv1_channels": self.conv1_channels,
            "dense_units": self.dense_units,
            "final_leak_slope": self.final_leak_slope,
        }

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> TrajCNN:
        """Inverse of ``config``."""
        arguments = dict(config)
        arguments["in_shape"] = tuple(arguments["in_shape"])
        return cls(**arguments)
