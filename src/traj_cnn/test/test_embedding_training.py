"""Training heads on the pretrained front end's map: a tiny tone corpus end to end.

Tones are not speech, but the frozen front end still separates them, so a few epochs
must make a head that a predictor loads and that gets the training words right; the
cross-validation path must keep speakers out of the folds they are scored on.
"""

import json

import numpy as np
import pytest
import torch
from tone_corpus import write_tone_corpus
from traj_cnn.datasets.speech_commands import Clip
from traj_cnn.errors import TrajCnnError
from traj_cnn.runtime.inference import TrajectoryPredictor
from traj_cnn.runtime.vocabulary import load_vocabulary
from traj_cnn.training.embedding_training import (
    ClipSet,
    EmbeddingTrainConfig,
    cross_validate,
    load_data,
    relaxed_breakdown,
    sampling_weights,
    speaker_folds,
    train_final,
    train_head,
)
from traj_cnn.training.evaluation import evaluate

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def tones(tmp_path_factory):
    return write_tone_corpus(tmp_path_factory.mktemp("tones"), speakers=6,
                             clips_per_speaker=2)


def _config(tones, out, **overrides):
    values = dict(data_dirs=[tones], out_dir=out, real_variants=1, synth_variants=0,
                  epochs=12, clips_per_epoch=512, batch_size=64, learning_rate=3e-3,
                  channels=32, real_splits=("training", "validation"), cache_dir=None,
                  progress=False, num_threads=1)
    values.update(overrides)
    return EmbeddingTrainConfig(**values)


def test_a_head_learns_the_tones_and_its_checkpoint_runs_in_the_predictor(tones, tmp_path):
    config = _config(tones, tmp_path / "run")
    data = load_data(config, log=lambda _: None)
    summary = train_final(config, data, log=lambda _: None)
    path = tmp_path / "run" / "model.pt"
    assert summary["checkpoint"] == str(path)
    stored = json.loads((tmp_path / "run" / "train_summary.json").read_text())
    assert stored["data"]["real_training_clips"] > 0
    predictor = TrajectoryPredictor.from_checkpoint(path)
    assert predictor.feature_config.name == "speech_embedding"
    report = evaluate(predictor, [tones], "training").report
    assert report["gesture_accuracy"] >= 0.75, report
    assert report["rmse"] < 0.5 * report["baseline_rmse"], report


def test_cross_validation_scores_every_speaker_once_in_a_fold_it_was_not_trained_on(
        tones, tmp_path):
    config = _config(tones, tmp_path / "cv", cv_folds=3, epochs=2)
    data = load_data(config, log=lambda _: None)
    folds = speaker_folds(data.real.clips, 3, 0)
    for fold in range(3):
        test_speakers = {c.speaker for c, f in zip(data.real.clips, folds, strict=True)
                         if f == fold}
        train_speakers = {c.speaker for c, f in zip(data.real.clips, folds, strict=True)
                          if f != fold}
        assert test_speakers and not test_speakers & train_speakers
    report = cross_validate(config, data, log=lambda _: None)
    assert report["folds"] == 3
    assert sum(r["n_clips"] for r in report["real"]["per_fold"]) == len(data.real.clips)
    assert len(report["real"]["summary"]["rmse"]["folds"]) == 3


def test_sampling_balances_words_and_gives_the_relaxed_class_its_share(tmp_path):
    vocabulary = load_vocabulary()
    words = ["zero"] * 30 + ["one"] * 3 + ["cat"] * 50
    clips = [Clip(tmp_path / f"{i}.wav", w, f"s{i}", "training") for i, w in enumerate(words)]
    clip_set = ClipSet(clips, np.zeros((1, len(clips), 96, 16), np.float16),
                       np.zeros(len(clips), bool))
    config = EmbeddingTrainConfig(data_dirs=[tmp_path], out_dir=tmp_path, other_share=0.4)
    weights = sampling_weights(clip_set, vocabulary, config)
    share = {w: weights[[x == w for x in words]].sum() for w in set(words)}
    assert share["zero"] == pytest.approx(0.3) and share["one"] == pytest.approx(0.3)
    assert share["cat"] == pytest.approx(0.4)


def test_relaxed_breakdown_reports_word_kinds_apart():
    vocabulary = load_vocabulary()
    words = ["cat", "banana", "someone", "_silence_", "zero"]
    predictions = np.array([[0, 0, 0, 0, 0], [1, 1, 1, 1, 1], [0, 0, 0, 0, 0.9],
                            [0, 0, 0, 0, 0], [1, 1, 1, 1, 1]], dtype=np.float32)
    out = relaxed_breakdown(predictions, words, np.ones(5, bool), vocabulary)
    assert out["speech_commands_unknown"] == {"clips": 1, "false_activation_rate": 0.0}
    assert out["everyday_words"] == {"clips": 1, "false_activation_rate": 1.0}
    assert out["resembling_a_command"] == {"clips": 1, "false_activation_rate": 1.0}
    assert out["fired_words"] == ["banana", "someone"]


def test_bad_options_are_refused_with_a_reason(tmp_path):
    with pytest.raises(TrajCnnError, match="head"):
        EmbeddingTrainConfig(data_dirs=[tmp_path], out_dir=tmp_path, head="x").validate()
    with pytest.raises(TrajCnnError, match="cv-folds"):
        EmbeddingTrainConfig(data_dirs=[tmp_path], out_dir=tmp_path, cv_folds=1).validate()
    with pytest.raises(TrajCnnError, match="aux classes"):
        EmbeddingTrainConfig(data_dirs=[tmp_path], out_dir=tmp_path,
                             aux_classes="speakers").validate()


@pytest.mark.parametrize("aux_classes", ["vocabulary", "words"])
def test_the_auxiliary_classifier_has_a_class_per_vocabulary_word_or_per_word(
        tones, tmp_path, aux_classes):
    config = _config(tones, tmp_path / "run", aux_weight=0.5, aux_classes=aux_classes,
                     epochs=2)
    data = load_data(config, log=lambda _: None)
    head, _, history = train_head(data.real, data.vocabulary, config, 0, lambda _: None)
    words = set(data.real.words)
    assert words - set(data.vocabulary.words)  # the corpus has words outside the vocabulary
    expected = len(words) if aux_classes == "words" else len(data.vocabulary) + 1
    assert head.aux.out_features == expected and len(history) == 2


def test_embedding_cache_serves_augmented_maps_only_to_the_same_noise_bank(tones, tmp_path):
    """Augmented placements mix in the bank's noise, so a cache built with one bank must
    not hand its augmented maps to another; the evaluation placement uses no noise and
    is shared."""
    from traj_cnn.datasets.speech_commands import SpeechCommandsFolder
    from traj_cnn.runtime.speech_embedding import load_wheel_front_end
    from traj_cnn.training.embedding_training import EmbeddingCache

    clips = [c for c in SpeechCommandsFolder(tones).split("all") if c.word == "zero"][:4]
    front_end = load_wheel_front_end()
    loud = [np.random.default_rng(5).standard_normal(48000) * 8000.0]
    quiet = [np.random.default_rng(6).standard_normal(48000) * 30.0]
    first = EmbeddingCache(front_end, tmp_path, loud, progress=False, log=lambda _: None)
    other = EmbeddingCache(front_end, tmp_path, quiet, progress=False, log=lambda _: None)
    fresh = EmbeddingCache(front_end, None, quiet, progress=False, log=lambda _: None)
    np.testing.assert_array_equal(first.maps(clips, 0, "t"), other.maps(clips, 0, "t"))
    assert len(list(tmp_path.glob("emb-*.npy"))) == 1  # the clean placement is shared
    served = other.maps(clips, 1, "t")
    assert len(list(tmp_path.glob("emb-*.npy"))) == 2
    np.testing.assert_array_equal(served, fresh.maps(clips, 1, "t"))
    assert not np.array_equal(first.maps(clips, 1, "t"), served)
    assert len(list(tmp_path.glob("emb-*.npy"))) == 3


def test_embedding_cache_keeps_another_detectors_placements_apart(tones, tmp_path):
    """The detector decides where each span ends (a hangover after the word), so maps
    placed by another detector are not this one's; the default keeps its old files."""
    from traj_cnn.datasets.speech_commands import SpeechCommandsFolder
    from traj_cnn.runtime.speech_embedding import load_wheel_front_end
    from traj_cnn.runtime.utterance_detector import DetectorConfig
    from traj_cnn.training.embedding_training import EmbeddingCache

    clips = [c for c in SpeechCommandsFolder(tones).split("all") if c.word == "zero"][:3]
    front_end = load_wheel_front_end()
    default = EmbeddingCache(front_end, tmp_path, [], progress=False, log=lambda _: None)
    named = EmbeddingCache(front_end, tmp_path, [], progress=False, log=lambda _: None,
                           detector=DetectorConfig())
    short = EmbeddingCache(front_end, tmp_path, [], progress=False, log=lambda _: None,
                           detector=DetectorConfig(hangover_ms=80.0))
    assert default._key(clips, 0) == named._key(clips, 0)
    assert short._key(clips, 0) != default._key(clips, 0)
    placed = default.maps(clips, 0, "t")
    shorter = short.maps(clips, 0, "t")
    assert len(list(tmp_path.glob("emb-*.npy"))) == 2
    assert not np.array_equal(placed, shorter)


@pytest.mark.parametrize(("word_network", "word_crop"),
                         [(False, "central"), (True, "central"), (True, "end")])
def test_a_posterior_head_learns_the_tones_and_round_trips(tones, tmp_path, word_network,
                                                           word_crop):
    """Issue 35: the trajectory through a word posterior (the relaxed hand a class),
    trained on the trajectory error, alone or with the word network's embedding (of the
    span's central or newest 1.5 s, kept in the checkpoint)."""
    pytest.importorskip("eff_word_net") if word_network else None
    from traj_cnn.runtime.checkpoint import load_checkpoint
    from traj_cnn.runtime.heads import RELAXED_CLASS, PosteriorHead

    config = _config(tones, tmp_path / "run", head="posterior", word_network=word_network,
                     word_crop=word_crop, relaxed_offset=0.5)
    data = load_data(config, log=lambda _: None)
    assert (data.real.word_vectors is not None) == word_network
    train_final(config, data, log=lambda _: None)
    checkpoint = load_checkpoint(tmp_path / "run" / "model.pt")
    head = checkpoint.model
    assert isinstance(head, PosteriorHead) and head.uses_word_network == word_network
    assert head.word_crop == word_crop and head.relaxed_offset == 0.5
    assert head.classes == [*checkpoint.vocabulary.words, RELAXED_CLASS]
    assert (checkpoint.word_network_sha256 is not None) == word_network
    predictor = TrajectoryPredictor(checkpoint)
    assert predictor.needs_audio == word_network
    report = evaluate(predictor, [tones], "training").report
    assert report["gesture_accuracy"] >= 0.75, report
    # every output is a convex mix of the table's gestures, so inside [0, 1]
    outputs = predictor.predict_waveforms(np.zeros((2, 16000)))
    assert np.all((outputs >= 0) & (outputs <= 1))


def test_a_posterior_checkpoint_for_another_vocabulary_is_refused(tones, tmp_path):
    from traj_cnn.runtime.checkpoint import load_checkpoint, save_checkpoint
    from traj_cnn.runtime.vocabulary import Vocabulary

    config = _config(tones, tmp_path / "run", head="posterior", epochs=1)
    data = load_data(config, log=lambda _: None)
    train_final(config, data, log=lambda _: None)
    good = load_checkpoint(tmp_path / "run" / "model.pt")
    words = {w: [float(v) for v in good.vocabulary.trajectory(w)] for w in good.vocabulary.words}
    moved = dict(words, **{good.vocabulary.words[0]: [0.5] * 5})
    renamed = {("x" + w if i == 0 else w): t for i, (w, t) in enumerate(words.items())}
    for vocabulary, message in ((Vocabulary(moved), "table"), (Vocabulary(renamed), "classes")):
        with pytest.raises(TrajCnnError, match=message):
            save_checkpoint(tmp_path / "bad.pt", good.model, good.feature_config,
                            good.normaliser, vocabulary, front_end=good.front_end)
    # a file edited behind the writer's back is refused at load, with the file named
    payload = torch.load(tmp_path / "run" / "model.pt", weights_only=True)
    payload["vocabulary"] = Vocabulary(moved).to_dict()
    torch.save(payload, tmp_path / "edited.pt")
    with pytest.raises(TrajCnnError, match=r"edited\.pt.*table"):
        load_checkpoint(tmp_path / "edited.pt")


def test_a_word_network_head_without_its_network_digest_is_refused(tones, tmp_path):
    pytest.importorskip("eff_word_net")
    from traj_cnn.runtime.checkpoint import load_checkpoint

    config = _config(tones, tmp_path / "run", head="posterior", word_network=True, epochs=1)
    data = load_data(config, log=lambda _: None)
    train_final(config, data, log=lambda _: None)
    payload = torch.load(tmp_path / "run" / "model.pt", weights_only=True)
    payload["word_network"] = {"sha256": None}
    torch.save(payload, tmp_path / "no_sha.pt")
    with pytest.raises(TrajCnnError, match="SHA-256"):
        load_checkpoint(tmp_path / "no_sha.pt")
    payload["word_network"] = {"sha256": "0" * 64}
    torch.save(payload, tmp_path / "other_sha.pt")
    with pytest.raises(TrajCnnError, match="another word network"):
        TrajectoryPredictor(load_checkpoint(tmp_path / "other_sha.pt"))


def test_posterior_options_are_refused_where_they_mean_nothing(tmp_path):
    with pytest.raises(TrajCnnError, match="word-network needs --head posterior"):
        EmbeddingTrainConfig(data_dirs=[tmp_path], out_dir=tmp_path,
                             word_network=True).validate()
    with pytest.raises(TrajCnnError, match="ce-weight"):
        EmbeddingTrainConfig(data_dirs=[tmp_path], out_dir=tmp_path, head="posterior",
                             ce_weight=-1).validate()
    with pytest.raises(TrajCnnError, match="word-crop"):
        EmbeddingTrainConfig(data_dirs=[tmp_path], out_dir=tmp_path, head="posterior",
                             word_network=True, word_crop="middle").validate()


def test_a_posterior_head_saved_before_the_word_crop_reads_the_central_span():
    """Checkpoints from before ``word_crop`` existed keep reading what they were trained
    on; an unknown crop is refused when the head is built."""
    from traj_cnn.runtime.heads import RELAXED_CLASS, PosteriorHead

    head = PosteriorHead((96, 16), ["a", RELAXED_CLASS], [[1.0] * 5, [0.0] * 5], 4,
                         word_dim=8, word_hidden=4, word_crop="end")
    config = head.config()
    assert config["word_crop"] == "end"
    assert PosteriorHead.from_config(config).word_crop == "end"
    del config["word_crop"]
    assert PosteriorHead.from_config(config).word_crop == "central"
    with pytest.raises(TrajCnnError, match="word crop"):
        PosteriorHead.from_config({**config, "word_crop": "start"})


def test_the_relaxed_offset_acts_when_deciding_not_when_training_and_round_trips(tmp_path):
    """The offset comes off the relaxed logit in eval mode only (training learns the plain
    posterior); it is kept in the config, a head saved without one has none, and a value
    outside [0, 10] is refused where the head is built and where training is set up."""
    from traj_cnn.runtime.heads import RELAXED_CLASS, PosteriorHead

    head = PosteriorHead((96, 16), ["a", RELAXED_CLASS], [[1.0] * 5, [0.0] * 5], 4,
                         relaxed_offset=2.0)
    logits = torch.tensor([[0.0, 1.0]])
    head.train()
    plain = torch.softmax(logits, dim=1) @ head.table
    torch.testing.assert_close(head.trajectory_from_logits(logits), plain)
    head.eval()
    shifted = torch.softmax(torch.tensor([[0.0, -1.0]]), dim=1) @ head.table
    torch.testing.assert_close(head.trajectory_from_logits(logits), shifted)
    assert float(shifted[0, 0]) > float(plain[0, 0])
    assert logits.tolist() == [[0.0, 1.0]]  # the caller's logits are left alone
    config = head.config()
    assert PosteriorHead.from_config(config).relaxed_offset == 2.0
    del config["relaxed_offset"]
    assert PosteriorHead.from_config(config).relaxed_offset == 0.0
    for bad in (-0.5, 10.5, float("nan")):
        with pytest.raises(TrajCnnError, match="relaxed offset"):
            PosteriorHead.from_config({**config, "relaxed_offset": bad})
        with pytest.raises(TrajCnnError, match="relaxed-offset"):
            EmbeddingTrainConfig(data_dirs=[tmp_path], out_dir=tmp_path, head="posterior",
                                 relaxed_offset=bad).validate()
    with pytest.raises(TrajCnnError, match="needs --head posterior"):
        EmbeddingTrainConfig(data_dirs=[tmp_path], out_dir=tmp_path,
                             relaxed_offset=1.0).validate()


def test_one_voice_is_capped_per_word_by_file_hash(tmp_path):
    from traj_cnn.training.embedding_training import cap_per_speaker_word

    clips = [Clip(tmp_path / f"felix_nohash_{i}.wav", w, "felix", "training")
             for i in range(12) for w in ("one", "two")]
    clips += [Clip(tmp_path / "a_nohash_0.wav", "one", "a", "training")]
    kept = cap_per_speaker_word(clips, 3)
    assert sum(1 for c in kept if c.speaker == "felix" and c.word == "one") == 3
    assert sum(1 for c in kept if c.speaker == "felix" and c.word == "two") == 3
    assert clips[-1] in kept and cap_per_speaker_word(clips, 0) == clips
    # adding files never swaps out a kept one for an unrelated reason: the choice is a hash
    assert {c.path for c in kept} <= {c.path for c in cap_per_speaker_word(clips, 4)}
    with pytest.raises(TrajCnnError, match="max-clips-per-speaker-word"):
        EmbeddingTrainConfig(data_dirs=[tmp_path], out_dir=tmp_path,
                             max_clips_per_speaker_word=-1).validate()
