"""Multiply-accumulate counts of a network, layer by layer, for one input clip.

Counted with forward hooks on a batch-of-one eval-mode pass, so the shapes are the
ones the network really produces:

- ``Conv2d``: output elements x (input channels / groups) x kernel rows x kernel cols
  (a depthwise convolution is thus counted per channel, not as a full one);
- ``Linear``: input features x output features;
- everything else (ReLU, pooling, batch norm, dropout, softmax) is not a multiply-
  accumulate and counts 0; batch norm folds into the preceding convolution at export.

Biases are additions, not counted, as in the keyword-spotting papers' "ops" tables
divided by two (Hello Edge counts a MAC as two operations).
"""

from __future__ import annotations

import dataclasses

import torch
from torch import nn


@dataclasses.dataclass(frozen=True)
class LayerCost:
    """One leaf layer's output shape (without batch), trainable parameters and MACs."""

    name: str
    kind: str
    output_shape: tuple[int, ...]
    parameters: int
    macs: int


def _macs(module: nn.Module, output: torch.Tensor) -> int:
    if isinstance(module, nn.Conv2d):
        kernel = module.kernel_size[0] * module.kernel_size[1]
        return output[0].numel() * (module.in_channels // module.groups) * kernel
    if isinstance(module, nn.Linear):
        return output[0].numel() // module.out_features * module.in_features * module.out_features
    return 0


def layer_costs(model: nn.Module, in_shape: tuple[int, ...]) -> list[LayerCost]:
    """Per-layer costs of ``model`` for one input of ``in_shape`` (without batch)."""
    rows: list[LayerCost] = []
    hooks = []
    for name, module in model.named_modules():
        if list(module.children()):
            continue  # containers: their leaves are counted

        def record(layer: nn.Module, _inputs: tuple, output: torch.Tensor,
                   layer_name: str = name) -> None:
            rows.append(LayerCost(
                layer_name, type(layer).__name__, tuple(output.shape[1:]),
                sum(p.numel() for p in layer.parameters(recurse=False) if p.requires_grad),
                _macs(layer, output)))

        hooks.append(module.register_forward_hook(record))
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            model(torch.zeros(1, *in_shape))
    finally:
        for hook in hooks:
            hook.remove()
        model.train(was_training)
    return rows


def total_macs(model: nn.Module, in_shape: tuple[int, ...]) -> int:
    """Multiply-accumulates of one forward pass for one input of ``in_shape``."""
    return sum(row.macs for row in layer_costs(model, in_shape))
