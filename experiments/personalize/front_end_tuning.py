"""Fine-tuning the top of the speech_embedding front end on word identities.

Why: Google's ``speech_embedding`` was trained to make keyword models from little data,
but not on these speakers' words, and a new word learnt from 10 takes is confused with
the words that sound most like it ("stop" with "up", "dog" and "down"). Training its top
convolutions to keep every training word apart (a linear word classifier on the
time-max of the embedding, cross-entropy) is meant to make such words lie further
apart for any head trained afterwards. The lower convolutions stay frozen and their
outputs are computed once per placement, so a pass costs only the top layers: seconds
per epoch on this 2-core machine instead of the minutes end-to-end fine-tuning costs.

The classifier is a training device only: it is dropped afterwards, and a product
would still regress trajectories from the (tuned) embedding. Measured as a probe
(``personalize_frontend_top_probe.py``, the personalisation card's stage 9); the shipped
front end is not tuned.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Sequence

import numpy as np
import torch
from layer_taps import LAST_CONV, layer_outputs, layers_from
from torch.nn import functional
from traj_cnn.errors import TrajCnnError
from traj_cnn.runtime.speech_embedding import EMBEDDING_SIZE, EmbeddingNet, SpeechEmbedding


@dataclasses.dataclass
class TopTuneConfig:
    """How the top is tuned. ``first``: the first trained convolution (the lower ones
    stay frozen)."""

    first: int = 15
    epochs: int = 8
    learning_rate: float = 1e-4
    batch_size: int = 64
    seed: int = 0

    def validate(self) -> None:
        """Refuse settings that cannot train (one message listing every problem)."""
        problems = []
        if not 1 <= self.first <= LAST_CONV:
            problems.append(f"first must lie in 1..{LAST_CONV}, got {self.first}")
        if self.epochs < 1 or self.batch_size < 1:
            problems.append("epochs and batch_size must be >= 1")
        if not self.learning_rate > 0:
            problems.append("learning_rate must be > 0")
        if problems:
            raise TrajCnnError("top tuning: " + "; ".join(problems))


def lower_outputs(front_end: SpeechEmbedding, spans: Sequence[np.ndarray], first: int,
                  batch: int = 64) -> np.ndarray:
    """Convolution ``first - 1``'s outputs of audio spans (clips, channels, time, mel)."""
    out = []
    with torch.inference_mode():
        for start in range(0, len(spans), batch):
            waves = torch.from_numpy(np.stack(spans[start:start + batch]).astype(np.float32))
            out.append(layer_outputs(front_end.embedding, front_end.mel(waves),
                                     [first - 1])[0].numpy())
    return np.concatenate(out)


def top_embeddings(net: EmbeddingNet, lower: np.ndarray, first: int, batch: int = 256
                   ) -> np.ndarray:
    """Embedding sequences (clips, 96, time) from cached ``lower_outputs``."""
    out = []
    with torch.inference_mode():
        for start in range(0, len(lower), batch):
            x = torch.from_numpy(np.ascontiguousarray(lower[start:start + batch],
                                                      dtype=np.float32))
            out.append(layers_from(net, x, first)[:, :, :, 0].numpy())
    return np.concatenate(out)


def tune_top(net: EmbeddingNet, lower: np.ndarray, labels: np.ndarray, classes: int,
             config: TopTuneConfig) -> tuple[EmbeddingNet, list[float]]:
    """A copy of ``net`` whose convolutions ``config.first``.. are trained to tell the
    ``labels`` (0..classes-1, one per row of ``lower``) apart; and the mean loss per epoch.

    The classifier reads the time-max embedding standardised by the untuned network's
    statistics on these rows: the raw embedding spans tens of units, which would
    saturate a freshly initialised classifier.
    """
    config.validate()
    labels = np.asarray(labels, dtype=np.int64)
    if len(labels) != len(lower) or len(labels) == 0:
        raise TrajCnnError(f"top tuning needs one label per row, got {len(labels)} labels "
                           f"for {len(lower)} rows")
    if labels.min() < 0 or labels.max() >= classes:
        raise TrajCnnError(f"labels must lie in 0..{classes - 1}")
    with torch.random.fork_rng():  # seeded here without moving the caller's generator
        torch.manual_seed(config.seed)
        return _tune_top(net, lower, labels, classes, config)


def _tune_top(net: EmbeddingNet, lower: np.ndarray, labels: np.ndarray, classes: int,
              config: TopTuneConfig) -> tuple[EmbeddingNet, list[float]]:
    """``tune_top``'s training, under its seeded generator."""
    start = torch.from_numpy(top_embeddings(net, lower, config.first).max(2))
    centre, spread = start.mean(0), start.std(0) + 1e-3
    tuned = copy.deepcopy(net)
    tuned.requires_grad_(False)
    for conv in tuned.convs[config.first:]:
        conv.requires_grad_(True)
    classifier = torch.nn.Linear(EMBEDDING_SIZE, classes)
    trainable = [p for p in tuned.parameters() if p.requires_grad]
    optimiser = torch.optim.Adam(trainable + list(classifier.parameters()),
                                 lr=config.learning_rate)
    generator = torch.Generator().manual_seed(config.seed)
    target = torch.from_numpy(labels)
    losses = []
    tuned.train()
    for _ in range(config.epochs):
        order = torch.randperm(len(lower), generator=generator)
        total = 0.0
        for begin in range(0, len(order), config.batch_size):
            rows = order[begin:begin + config.batch_size]
            x = torch.from_numpy(np.ascontiguousarray(lower[rows.numpy()], dtype=np.float32))
            pooled = layers_from(tuned, x, config.first)[:, :, :, 0].amax(2)
            loss = functional.cross_entropy(classifier((pooled - centre) / spread),
                                            target[rows])
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            total += loss.item() * len(rows)
        losses.append(total / len(order))
    tuned.eval()
    tuned.requires_grad_(False)
    return tuned, losses
