"""An ensemble of widenings for a new word, merged into one head: a lever that lost.

Why it is here and not in the product: if one widening fired on some unknown words of
unseen voices by chance, the mean of independently trained ones might damp that; measured,
every member fires on the same clips, so false activations did not fall
(docs/cards/personalization.md#ensemble). ``personalize_new_word.py --ensemble N
[--bag-takes S]`` runs it through :func:`personalize_ensemble`, which trains each member
with the product's ``personalize_head`` and merges them with :func:`merge_expansions`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import torch
from traj_cnn.errors import TrajCnnError
from traj_cnn.runtime.checkpoint import Checkpoint
from traj_cnn.runtime.heads import TemporalConvHead
from traj_cnn.runtime.vocabulary import Vocabulary
from traj_cnn.training.personalization import PersonalizeConfig, ReplaySet, personalize_head


@dataclasses.dataclass
class EnsembleConfig(PersonalizeConfig):
    """The product's settings plus the ensemble's: ``ensemble`` widenings trained apart
    (their own seeds), each seeing ``bag_takes`` of the takes."""

    ensemble: int = 1
    bag_takes: float = 1.0

    def validate(self) -> None:
        """Raise TrajCnnError for values that cannot work."""
        super().validate()
        if not 1 <= self.ensemble <= 8:
            raise TrajCnnError("--ensemble must be 1 to 8 widenings")
        if not 0.0 < self.bag_takes <= 1.0:
            raise TrajCnnError("--bag-takes must be in (0, 1]")

    def product(self, **changes: Any) -> PersonalizeConfig:
        """The same settings as a plain PersonalizeConfig (one member's), with ``changes``."""
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(PersonalizeConfig)}
        return PersonalizeConfig(**{**fields, **changes})


def personalize_ensemble(checkpoint: Checkpoint, vocabulary: Vocabulary,
                         takes: Mapping[str, np.ndarray], replay: ReplaySet,
                         config: EnsembleConfig,
                         progress: Callable[[int], None] | None = None,
                         synthetic: Mapping[str, np.ndarray] | None = None
                         ) -> tuple[torch.nn.Module, dict[str, Any]]:
    """``personalize_head`` as the product runs it when ``config.ensemble`` is 1 or the
    head is not widened; else ``config.ensemble`` widenings merged (their mean)."""
    config.validate()
    if config.ensemble == 1 or config.train not in ("auto", "expand"):
        return personalize_head(checkpoint, vocabulary, takes, replay, config.product(),
                                progress, synthetic)
    members, summaries = [], []
    rng = np.random.default_rng([config.seed, 31])
    for member in range(config.ensemble):
        one = config.product(train="expand", seed=config.seed + 1000 * member)
        own = dict(takes)
        if config.bag_takes < 1.0:  # each member learns from its own share of the takes
            own = {w: m[:, np.sort(rng.permutation(m.shape[1])[
                :max(1, int(round(config.bag_takes * m.shape[1])))])]
                for w, m in takes.items()}
        model, summary = personalize_head(checkpoint, vocabulary, own, replay, one, progress,
                                          synthetic)
        members.append(model)
        summaries.append(summary)
    merged = merge_expansions(checkpoint.model, members)
    for parameter in merged.parameters():
        parameter.requires_grad = True
    summary = {**summaries[0],
               "channels": {"before": checkpoint.model.channels, "after": merged.channels},
               "final_train_rmse": float(np.mean([s["final_train_rmse"] for s in summaries])),
               "fine_tune_seconds": sum(s["fine_tune_seconds"] for s in summaries),
               "takes": {w: int(m.shape[1]) for w, m in takes.items() if m.shape[1]},
               "takes_per_member": summaries[0]["takes"],
               "ensemble": config.ensemble, "config": dataclasses.asdict(config)}
    return merged, summary


def merge_expansions(base: TemporalConvHead, members: Sequence[TemporalConvHead]
                     ) -> TemporalConvHead:
    """One head whose logits are the base's plus the *mean* of what each member's new
    channels add: every member is :func:`expand_head` of ``base`` trained apart, so its
    logits are ``base + delta_m``; the merged head holds all members' new channels side
    by side (each block reads only the input, the old code and itself) with its output
    columns divided by the member count.

    Why it was tried: if one widening fired on some unknown words of unseen voices by
    chance (which ones depending on its seed), the mean of independently trained
    widenings would keep what they agree on (the new word) and damp what one alone does.
    Measured, it does not lower the false activations: every member fires on the same
    clips (docs/cards/personalization.md#ensemble), so the product does not offer it.
    The result is an ordinary, wider temporal_conv head (one forward pass)."""
    old_c = base.channels
    extras = [m.channels - old_c for m in members]
    if not members or min(extras) < 1:
        raise TrajCnnError("merging needs widened copies of the base head")
    merged = TemporalConvHead(base.in_shape, old_c + sum(extras), base.dropout_rate,
                              base.aux_classes)
    share = 1.0 / len(members)
    with torch.no_grad():
        for parameter in merged.parameters():
            parameter.zero_()
        merged.conv1.weight[:old_c] = base.conv1.weight
        merged.conv1.bias[:old_c] = base.conv1.bias
        merged.conv2.weight[:old_c, :old_c] = base.conv2.weight
        merged.conv2.bias[:old_c] = base.conv2.bias
        merged.output.weight[:, :old_c] = base.output.weight
        merged.output.bias[:] = base.output.bias
        if base.aux is not None and merged.aux is not None:
            merged.aux.weight[:, :old_c] = base.aux.weight
            merged.aux.bias[:] = base.aux.bias
        start = old_c
        for member, extra in zip(members, extras, strict=True):
            new = slice(start, start + extra)
            own = slice(old_c, old_c + extra)
            merged.conv1.weight[new] = member.conv1.weight[own]
            merged.conv1.bias[new] = member.conv1.bias[own]
            merged.conv2.weight[new, :old_c] = member.conv2.weight[own, :old_c]
            merged.conv2.weight[new, new] = member.conv2.weight[own, own]
            merged.conv2.bias[new] = member.conv2.bias[own]
            merged.output.weight[:, new] = share * member.output.weight[:, own]
            start += extra
    merged.eval()
    return merged
