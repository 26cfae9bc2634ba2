"""The ensemble of widenings: merged logits are the members' mean; settings are checked."""

import pytest
import torch
from ensemble import EnsembleConfig, merge_expansions, personalize_ensemble
from test_personalization import _noise_base
from traj_cnn.errors import TrajCnnError
from traj_cnn.runtime.heads import TemporalConvHead
from traj_cnn.training.personalization import expand_head, personalize_head


@pytest.mark.parametrize("field, value", [("ensemble", 0), ("ensemble", 9),
                                          ("bag_takes", 0.0), ("bag_takes", 1.5)])
def test_an_ensemble_setting_that_cannot_work_is_refused(field, value):
    with pytest.raises(TrajCnnError):
        EnsembleConfig(**{field: value}).validate()


def test_one_member_is_the_products_personalisation():
    _, checkpoint, new, takes, replay, _ = _noise_base()
    config = EnsembleConfig(steps=10, batch_size=16)
    model, _ = personalize_ensemble(checkpoint, new, takes, replay, config)
    alone, _ = personalize_head(checkpoint, new, takes, replay, config.product())
    for mine, theirs in zip(model.parameters(), alone.parameters(), strict=True):
        assert torch.equal(mine, theirs)


def test_merged_widenings_answer_the_mean_of_their_logits():
    torch.manual_seed(0)
    base_head = TemporalConvHead((96, 16), channels=8).eval()
    members = []
    for seed in range(3):
        wide, _ = expand_head(base_head, 4, seed=seed)
        with torch.no_grad():  # stand in for training: new columns and new channels move
            wide.output.weight[:, 8:] = torch.randn(5, 4)
            wide.conv2.weight[8:, 8:] += 0.1
        members.append(wide.eval())
    merged = merge_expansions(base_head, members)
    maps = torch.randn(16, 96, 16)

    def logits(head):
        with torch.inference_mode():
            return head.output(head.pooled(maps))

    expected = logits(base_head) + sum(logits(m) - logits(base_head) for m in members) / 3
    assert merged.channels == 8 + 3 * 4
    assert torch.allclose(logits(merged), expected, atol=1e-5)
    # the old channels still read only old channels, a block reads no other block
    assert not merged.conv2.weight[:8, 8:].any()
    assert not merged.conv2.weight[8:12, 12:].any() and not merged.conv2.weight[12:16, 8:12].any()
    with pytest.raises(TrajCnnError, match="widened copies"):
        merge_expansions(base_head, [base_head])


def test_an_ensemble_of_widenings_keeps_the_base_head_and_adds_each_member():
    head, checkpoint, new, takes, replay, _ = _noise_base()
    model, summary = personalize_ensemble(
        checkpoint, new, takes, replay,
        EnsembleConfig(steps=20, batch_size=16, ensemble=2, bag_takes=0.5))
    assert model.channels == 8 + 2 * 32 and summary["ensemble"] == 2
    assert summary["takes"] == {"yes": 6}
    assert torch.equal(model.output.weight[:, :8], head.output.weight)
    assert torch.equal(model.conv1.weight[:8], head.conv1.weight)
