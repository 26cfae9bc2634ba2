import json

import numpy as np
import pytest
import torch
from peers.keyword_classifier import (
    DSCNN,
    SILENCE_CLASS,
    UNKNOWN_CLASS,
    KeywordCNN,
    class_names,
    labels_from_targets,
    load_classifier,
    one_hot_targets,
    trajectories_from_probabilities,
)
from peers.keyword_training import train_classifier
from tone_corpus import write_tone_corpus
from traj_cnn.datasets.augmentation import NO_AUGMENTATION
from traj_cnn.datasets.speech_commands import SpeechCommandsFolder, load_waveforms
from traj_cnn.errors import TrajCnnError
from traj_cnn.runtime.features import FeatureConfig
from traj_cnn.runtime.model import TrajCNN
from traj_cnn.runtime.vocabulary import load_vocabulary
from traj_cnn.training.table1_training import TrainConfig

torch.set_num_threads(1)
VOCABULARY = load_vocabulary()
NAMES = class_names(VOCABULARY)


def test_classes_are_the_vocabulary_words_then_unknown_and_silence():
    assert NAMES == (*VOCABULARY.words, UNKNOWN_CLASS, SILENCE_CLASS)


def test_classifier_trunk_is_table_one_with_a_softmax_head():
    regressor = TrajCNN()
    classifier = KeywordCNN((129, 71), len(NAMES))
    for name in ("conv1", "conv2", "dense1"):
        assert getattr(classifier, name).weight.shape == getattr(regressor, name).weight.shape
    count = sum(p.numel() for p in classifier.parameters())
    assert count == 171_725 - (64 * 5 + 5) + (64 * len(NAMES) + len(NAMES))
    logits = classifier.eval()(torch.randn(3, 129, 71))
    assert logits.shape == (3, len(NAMES)) and (logits < 0).any()  # logits, no final ReLU


def test_dscnn_is_hello_edge_small_and_keeps_half_resolution_maps():
    model = DSCNN((40, 71), len(NAMES)).eval()
    assert model(torch.randn(2, 40, 71)).shape == (2, len(NAMES))
    assert model.stem(torch.zeros(1, 1, 40, 71)).shape == (1, 64, 20, 36)
    # stem 64*4*10+64, 4 x (depthwise 64*9+64, pointwise 64*64+64), 4 x 2 x 2 x 64 BN
    # (with the stem's), dense 64*10+10
    expected = (2624 + 128) + 4 * (640 + 128 + 4160 + 128) + 650
    assert sum(p.numel() for p in model.parameters()) == expected


def test_unknown_words_and_silence_get_their_classes_and_silence_rows_are_zero():
    words = ["zero", "cat", "_silence_", "off"]
    targets = one_hot_targets(words, NAMES)
    assert targets.sum(axis=1).tolist() == [1, 1, 1, 1]
    assert [NAMES[i] for i in labels_from_targets(targets, NAMES)] == [
        "zero", UNKNOWN_CLASS, SILENCE_CLASS, "off"]
    generated_silence = np.zeros((1, len(NAMES)), dtype=np.float32)
    assert NAMES[labels_from_targets(generated_silence, NAMES)[0]] == SILENCE_CLASS


def test_table_step_relaxes_the_hand_for_unknown_silence_and_low_confidence():
    probabilities = np.full((4, len(NAMES)), 0.01)
    probabilities[0, NAMES.index("two")] = 0.9
    probabilities[1, NAMES.index(UNKNOWN_CLASS)] = 0.9
    probabilities[2, NAMES.index(SILENCE_CLASS)] = 0.9
    probabilities[3, NAMES.index("zero")] = 0.4
    plain = trajectories_from_probabilities(probabilities, NAMES, VOCABULARY)
    assert plain[0].tolist() == VOCABULARY.trajectory("two").tolist()
    assert not plain[1].any() and not plain[2].any()
    assert plain[3].tolist() == [1, 1, 1, 1, 1]
    strict = trajectories_from_probabilities(probabilities, NAMES, VOCABULARY, 0.5)
    assert not strict[3].any() and strict[0].tolist() == plain[0].tolist()


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    return write_tone_corpus(tmp_path_factory.mktemp("tones"))


@pytest.mark.parametrize("architecture", ["cnn", "dscnn"])
def test_classifier_trained_on_tones_beats_chance_and_reloads_identically(
        corpus, tmp_path, architecture):
    feature = FeatureConfig("log_mel", n_mels=40)
    config = TrainConfig(data_dirs=[corpus], out_dir=tmp_path, feature=feature,
                         augment=NO_AUGMENTATION, epochs=12, batch_size=16,
                         learning_rate=3e-3, conv2_channels=32, dropout=0.1, num_threads=1,
                         progress=False)
    result = train_classifier(config, architecture, log=lambda _: None)
    assert len(result.history) == 12 and 1 <= result.best_epoch <= 12
    best = result.history[result.best_epoch - 1]
    # validation: 6 words x 2 clips of one speaker; chance is 1/10
    assert best["val_word_accuracy"] >= 0.5
    summary = json.loads((tmp_path / "train_summary.json").read_text())
    assert summary["architecture"] == architecture

    classifier = load_classifier(result.checkpoint_path)
    clips = SpeechCommandsFolder(corpus).split("testing")
    waveforms = load_waveforms(clips).astype(np.float64)
    again = load_classifier(result.checkpoint_path)
    np.testing.assert_array_equal(classifier.probabilities_from_waveforms(waveforms),
                                  again.probabilities_from_waveforms(waveforms))
    trajectories = classifier.trajectories_from_waveforms(waveforms)
    assert trajectories.shape == (len(clips), 5)
    for row in trajectories:  # always a table row: some vocabulary gesture or relaxed
        assert any(np.array_equal(row, VOCABULARY.trajectory(w)) for w in VOCABULARY.words)


def test_a_file_that_is_not_a_classifier_is_a_clear_error(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"nope")
    with pytest.raises(TrajCnnError, match="not a readable classifier"):
        load_classifier(bad)
    with pytest.raises(TrajCnnError, match="does not exist"):
        load_classifier(tmp_path / "missing.pt")


def test_fine_tuning_keeps_the_feature_normalisation_and_refuses_another_architecture(
        corpus, tmp_path):
    common = dict(data_dirs=[corpus], augment=NO_AUGMENTATION, batch_size=16,
                  conv2_channels=32, num_threads=1, progress=False)
    first = train_classifier(TrainConfig(out_dir=tmp_path / "a", epochs=2,
                                         feature=FeatureConfig("log_mel", n_mels=40),
                                         per_utterance="cmvn", **common), "cnn",
                             log=lambda _: None)
    tuned = train_classifier(TrainConfig(out_dir=tmp_path / "b", epochs=2, learning_rate=3e-4,
                                         init_checkpoint=first.checkpoint_path, **common),
                             "cnn", log=lambda _: None)
    before, after = load_classifier(first.checkpoint_path), load_classifier(tuned.checkpoint_path)
    assert after.feature_config == before.feature_config  # not TrainConfig's log spectrogram
    assert after.normaliser.per_utterance == "cmvn"
    np.testing.assert_array_equal(after.normaliser.mean, before.normaliser.mean)
    with pytest.raises(TrajCnnError, match="is a cnn classifier, not dscnn"):
        train_classifier(TrainConfig(out_dir=tmp_path / "c", epochs=1,
                                     init_checkpoint=first.checkpoint_path, **common), "dscnn",
                         log=lambda _: None)
