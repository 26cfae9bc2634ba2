"""Taps inside the speech_embedding network: any layer's output, and the top run alone.

Why: the layer probe asked where in the network a new word is best told apart, and the
front-end top tuning trained the last convolutions on cached lower-layer outputs. Both
need more than the embedding the product computes, so the taps live here, built on the
network's own per-layer step (``EmbeddingNet.layer``): what they return is what the
product's ``EmbeddingNet.sequence`` computes on the way (``test/test_layer_taps.py``).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch.nn import functional
from traj_cnn.errors import TrajCnnError
from traj_cnn.runtime.speech_embedding import EmbeddingNet

LAST_CONV = 19  # index of the last convolution, whose output is the embedding (0-based)


def layer_outputs(net: EmbeddingNet, mel: torch.Tensor,
                  layers: Sequence[int]) -> list[torch.Tensor]:
    """(batch, frames, 32) -> each listed layer's output (batch, channels, time, mel),
    after its activation and max-pool; the last layer's is the embedding sequence."""
    last = len(net.convs) - 1
    if (not layers or len(set(layers)) != len(layers)
            or any(not 0 <= layer <= last for layer in layers)):
        raise TrajCnnError(f"layers must be distinct indices 0..{last}, got {list(layers)}")
    wanted = {layer: index for index, layer in enumerate(layers)}
    outputs: list[torch.Tensor | None] = [None] * len(layers)
    x = functional.pad(mel.unsqueeze(1), (1, 1))  # the mel axis, as ZeroPadding2D
    for index in range(max(layers) + 1):
        x = net.layer(index, x)
        if index in wanted:
            outputs[wanted[index]] = x
    return outputs  # type: ignore[return-value]


def layers_from(net: EmbeddingNet, x: torch.Tensor, first: int) -> torch.Tensor:
    """Layer ``first - 1``'s output (as ``layer_outputs`` gives it) -> the embedding
    sequence (batch, 96, time, 1), running layers ``first``.. only."""
    last = len(net.convs) - 1
    if not 1 <= first <= last:
        raise TrajCnnError(f"first must lie in 1..{last}, got {first}")
    for index in range(first, last + 1):
        x = net.layer(index, x)
    return x
