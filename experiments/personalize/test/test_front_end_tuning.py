"""Tuning the top of the speech_embedding front end on word identities."""

import numpy as np
import pytest
import torch
from front_end_tuning import (
    TopTuneConfig,
    lower_outputs,
    top_embeddings,
    tune_top,
)
from tone_corpus import tone_clip
from traj_cnn.errors import TrajCnnError
from traj_cnn.runtime.speech_embedding import load_wheel_front_end


@pytest.fixture(scope="module")
def front_end():
    return load_wheel_front_end()


def _clips(frequencies, per_word=6, seed=0):
    rng = np.random.default_rng(seed)
    waves, words = [], []
    for word, hz in frequencies.items():
        for _ in range(per_word):
            waves.append(tone_clip(hz * rng.uniform(0.97, 1.03), rng).astype(np.float64))
            words.append(word)
    return waves, words


def _separation(sequences, labels):
    """Between-word distance of the time-max embeddings over their within-word spread."""
    pooled = sequences.max(2)
    means = [pooled[labels == c].mean(0) for c in np.unique(labels)]
    spread = np.mean([pooled[labels == c].std(0).mean() for c in np.unique(labels)])
    return np.linalg.norm(means[0] - means[1]) / spread


def test_tuning_the_top_separates_the_words_and_leaves_the_rest_alone(front_end):
    waves, words = _clips({"low": 700.0, "high": 760.0})
    spans = [np.pad(w, (4000, 4000)).astype(np.float32) for w in waves]
    lower = lower_outputs(front_end, spans, 15)
    labels = np.array([0 if w == "low" else 1 for w in words])
    before = {k: v.clone() for k, v in front_end.embedding.state_dict().items()}
    config = TopTuneConfig(first=15, epochs=30, learning_rate=3e-4, batch_size=4)
    tuned, losses = tune_top(front_end.embedding, lower, labels, 2, config)
    assert losses[-1] < 0.5 * losses[0]
    assert (_separation(top_embeddings(tuned, lower, 15), labels)
            > _separation(top_embeddings(front_end.embedding, lower, 15), labels))
    for name, value in front_end.embedding.state_dict().items():  # the input net untouched
        torch.testing.assert_close(value, before[name], atol=0, rtol=0)
    for index, (old, new) in enumerate(zip(front_end.embedding.convs, tuned.convs,
                                           strict=True)):
        same = torch.equal(old.weight, new.weight)
        assert same == (index < 15), index  # only the top trained
    assert not any(p.requires_grad for p in tuned.parameters())


@pytest.mark.parametrize("config, message", [
    (TopTuneConfig(first=0), "first must lie"),
    (TopTuneConfig(first=20), "first must lie"),
    (TopTuneConfig(epochs=0), "epochs and batch_size"),
    (TopTuneConfig(learning_rate=0.0), "learning_rate"),
])
def test_bad_settings_are_refused(config, message):
    with pytest.raises(TrajCnnError, match=message):
        config.validate()


def test_bad_labels_are_refused(front_end):
    lower = np.zeros((3, 96, 12, 2), dtype=np.float32)
    with pytest.raises(TrajCnnError, match="one label per row"):
        tune_top(front_end.embedding, lower, np.array([0, 1]), 2, TopTuneConfig())
    with pytest.raises(TrajCnnError, match="labels must lie"):
        tune_top(front_end.embedding, lower, np.array([0, 1, 2]), 2, TopTuneConfig())


def test_tuning_is_seeded_by_its_config_and_leaves_the_callers_generator_alone(front_end):
    rng = np.random.default_rng(0)
    lower = rng.normal(size=(12, 96, 12, 2)).astype(np.float32)
    labels = rng.integers(0, 2, 12)
    config = TopTuneConfig(epochs=1, batch_size=4, seed=3)
    torch.manual_seed(5)
    expected = torch.rand(1)
    torch.manual_seed(5)
    first, _ = tune_top(front_end.embedding, lower, labels, 2, config)
    torch.testing.assert_close(torch.rand(1), expected, atol=0, rtol=0)
    again, _ = tune_top(front_end.embedding, lower, labels, 2, config)
    np.testing.assert_array_equal(top_embeddings(first, lower, 15),
                                  top_embeddings(again, lower, 15))
