"""Trajectory heads on the embedding map, and the one place models are built from config.

The paper's idea stays in both heads: speech feature straight to the five finger
positions, trained on the trajectory error. :class:`TemporalConvHead` regresses them;
:class:`PosteriorHead` (the default model's) gives the posterior over the vocabulary's
words times their trajectories, so it keeps the words apart as a classifier does.
:func:`build_model` rebuilds any of these or the paper's Table I network
(:class:`traj_cnn.runtime.model.TrajCNN`) from a checkpoint's ``model_config``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional

from traj_cnn.errors import TrajCnnError
from traj_cnn.runtime.model import N_OUTPUTS, TrajCNN

ARCHITECTURES = ("table1", "temporal_conv", "posterior")
MAX_RELAXED_OFFSET = 10.0  # logits; beyond this the relaxed class could never win
RELAXED_CLASS = "<relaxed>"  # the posterior head's class for every word outside the vocabulary


class _TemporalTrunk(nn.Module):
    """The heads' shared trunk: two 3-wide convolutions over time, then max over time."""

    def _build_trunk(self, in_shape: tuple[int, int], channels: int, dropout: float) -> None:
        self.in_shape = (int(in_shape[0]), int(in_shape[1]))
        self.channels = channels
        self.dropout_rate = dropout
        self.conv1 = nn.Conv1d(self.in_shape[0], channels, 3, padding=1)
        self.conv2 = nn.Conv1d(channels, channels, 3, padding=1)
        self.dropout = nn.Dropout(dropout)

    def temporal_code(self, features: torch.Tensor) -> torch.Tensor:
        """(batch, channels): the trunk's code, max over time (before the last dropout)."""
        x = functional.relu(self.conv1(features))
        x = functional.relu(self.conv2(self.dropout(x)))
        return x.amax(dim=2)


class TemporalConvHead(_TemporalTrunk):
    """(batch, 96, frames) -> (batch, 5) in [0, 1].

    The embedding's 96 values have no spatial order (they are a
    learned code, not a frequency axis), so the head convolves over time only: two 3-wide
    1D convolutions of ``channels``, ReLU, dropout, max over time, then five sigmoid outputs
    (0 open .. 1 closed). The paper's idea stays: speech feature straight to the five finger
    positions, trained on the trajectory error. An optional auxiliary word classifier on
    the same pooled features (``aux_classes``) may add a cross-entropy term while training;
    it never runs in the node, which only reads the trajectory.
    """

    def __init__(self, in_shape: tuple[int, int], channels: int = 128, dropout: float = 0.2,
                 aux_classes: int = 0) -> None:
        super().__init__()
        if channels < 1 or not 0.0 <= dropout < 1.0 or aux_classes < 0:
            raise TrajCnnError("temporal_conv needs channels >= 1, dropout in [0, 1) and "
                               "aux_classes >= 0")
        self._build_trunk(in_shape, channels, dropout)
        self.aux_classes = aux_classes
        self.output = nn.Linear(channels, N_OUTPUTS)
        self.aux = nn.Linear(channels, aux_classes) if aux_classes else None

    def pooled(self, features: torch.Tensor) -> torch.Tensor:
        """The time-pooled hidden code (batch, channels)."""
        return self.dropout(self.temporal_code(features))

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


class PosteriorHead(_TemporalTrunk):
    """(batch, 96, frames) [and (batch, word_dim)] -> (batch, 5): posterior @ table.

    ``classes`` are the vocabulary's words then :data:`RELAXED_CLASS`; ``table`` holds
    their trajectories (the relaxed class all zeros). The word embedding, when used, is
    standardised by the stored ``word_mean``/``word_std`` (part of the weights).

    The same trunk as :class:`TemporalConvHead` gives logits over the vocabulary's words plus the
    relaxed class, and the trajectory is the posterior times the table of the words'
    trajectories, so it is trained on the trajectory error as the paper's model is, yet it
    keeps the words apart as a classifier does; optionally it also reads a second pretrained
    network's word embedding of the same audio (``word_dim`` > 0).
    """

    def __init__(self, in_shape: tuple[int, int], classes: Sequence[str],
                 table: Sequence[Sequence[float]], channels: int = 128, dropout: float = 0.2,
                 word_dim: int = 0, word_hidden: int = 128, word_crop: str = "central",
                 relaxed_offset: float = 0.0) -> None:
        super().__init__()
        table_array = np.asarray(table, dtype=np.float32)
        if (channels < 1 or not 0.0 <= dropout < 1.0 or word_dim < 0 or word_hidden < 1
                or len(classes) < 2 or table_array.shape != (len(classes), N_OUTPUTS)
                or classes[-1] != RELAXED_CLASS or len(set(classes)) != len(classes)
                or not np.all(np.isfinite(table_array)) or table_array.min() < 0
                or table_array.max() > 1 or word_crop not in ("central", "end")
                or not 0.0 <= float(relaxed_offset) <= MAX_RELAXED_OFFSET):
            raise TrajCnnError("posterior head: channels >= 1, dropout in [0, 1), distinct "
                               f"classes ending in {RELAXED_CLASS!r}, one trajectory in "
                               "[0, 1] per class, word crop 'central' or 'end', relaxed "
                               f"offset in [0, {MAX_RELAXED_OFFSET:g}]")
        self._build_trunk(in_shape, channels, dropout)
        self.classes = [str(c) for c in classes]
        self.word_dim = word_dim
        self.word_hidden = word_hidden
        self.word_crop = word_crop  # which 1.5 s of the span the word network reads
        # lowered from the relaxed logit when deciding, never when training (MODEL_CARD.md)
        self.relaxed_offset = float(relaxed_offset)
        width = channels
        if word_dim:
            self.word = nn.Linear(word_dim, word_hidden)
            self.register_buffer("word_mean", torch.zeros(word_dim))
            self.register_buffer("word_std", torch.ones(word_dim))
            width += word_hidden
        self.logits_layer = nn.Linear(width, len(self.classes))
        self.register_buffer("table", torch.from_numpy(table_array))

    @property
    def uses_word_network(self) -> bool:
        """Whether a decision needs the word network's embedding of the audio too."""
        return self.word_dim > 0

    def set_word_statistics(self, mean: np.ndarray, std: np.ndarray) -> None:
        """Store the word embedding's standardisation (fit on the training rows)."""
        self.word_mean.copy_(torch.as_tensor(np.asarray(mean, np.float32)))
        self.word_std.copy_(torch.as_tensor(np.maximum(np.asarray(std, np.float32), 1e-4)))

    def logits(self, features: torch.Tensor, word: torch.Tensor | None = None) -> torch.Tensor:
        """Class logits (batch, classes)."""
        parts = [self.temporal_code(features)]
        if self.word_dim:
            if word is None or word.shape != (features.shape[0], self.word_dim):
                raise TrajCnnError(f"this head also reads a {self.word_dim}-value word "
                                   "embedding per map")
            parts.append(functional.relu(self.word((word - self.word_mean) / self.word_std)))
        return self.logits_layer(self.dropout(torch.cat(parts, dim=1)))

    def posterior(self, logits: torch.Tensor) -> torch.Tensor:
        """The class posterior the trajectory is made of; in eval mode the relaxed logit is
        first lowered by ``relaxed_offset``, so training learns the plain posterior."""
        if self.relaxed_offset and not self.training:
            logits = logits.clone()
            logits[:, -1] -= self.relaxed_offset
        return torch.softmax(logits, dim=1)

    def trajectory_from_logits(self, logits: torch.Tensor) -> torch.Tensor:
        """posterior @ table."""
        return self.posterior(logits) @ self.table

    def forward_with_logits(self, features: torch.Tensor, word: torch.Tensor | None = None
                            ) -> tuple[torch.Tensor, torch.Tensor]:
        """Trajectories and the (unshifted) logits."""
        logits = self.logits(features, word)
        return self.trajectory_from_logits(logits), logits

    def forward(self, features: torch.Tensor, word: torch.Tensor | None = None
                ) -> torch.Tensor:
        """Trajectories (batch, 5) in [0, 1]: a convex mix of the table's rows."""
        return self.forward_with_logits(features, word)[0]

    def config(self) -> dict[str, Any]:
        """Constructor arguments plus the architecture name, for checkpoints."""
        return {"architecture": "posterior", "in_shape": list(self.in_shape),
                "classes": list(self.classes), "table": self.table.tolist(),
                "channels": self.channels, "dropout": self.dropout_rate,
                "word_dim": self.word_dim, "word_hidden": self.word_hidden,
                "word_crop": self.word_crop, "relaxed_offset": self.relaxed_offset}

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> PosteriorHead:
        """Inverse of ``config``."""
        arguments = {k: v for k, v in config.items() if k != "architecture"}
        arguments["in_shape"] = tuple(arguments["in_shape"])
        return cls(**arguments)


def build_model(config: Mapping[str, Any]) -> nn.Module:
    """The network a checkpoint's ``model_config`` describes (Table I when unnamed)."""
    architecture = config.get("architecture", "table1")
    if architecture == "temporal_conv":
        return TemporalConvHead.from_config(config)
    if architecture == "posterior":
        return PosteriorHead.from_config(config)
    if architecture == "table1":
        return TrajCNN.from_config({k: v for k, v in config.items() if k != "architecture"})
    raise TrajCnnError(f"unknown architecture {architecture!r}; this code knows "
                       f"{', '.join(ARCHITECTURES)}")
