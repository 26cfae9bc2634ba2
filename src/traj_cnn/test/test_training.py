import argparse
import csv
import inspect
import json
import pathlib
import types

import numpy as np
import pytest
import torch
import traj_cnn.cli.eval_command as eval_command
import traj_cnn.cli.train_command as train_command
from tone_corpus import write_tone_corpus
from traj_cnn.datasets.augmentation import (
    EQ_KNOTS,
    AugmentConfig,
    ChannelAugment,
    augment_waveforms,
    make_silence,
    random_channel,
    spec_augment,
)
from traj_cnn.datasets.feature_cache import cached_features
from traj_cnn.datasets.speech_commands import SpeechCommandsFolder, load_waveforms
from traj_cnn.errors import TrajCnnError
from traj_cnn.runtime.checkpoint import load_checkpoint
from traj_cnn.runtime.features import FeatureConfig
from traj_cnn.runtime.inference import TrajectoryPredictor
from traj_cnn.runtime.trajectory_decision import DEFAULT_MAX_DISTANCE, DEFAULT_ON_UNCERTAIN, decide
from traj_cnn.runtime.vocabulary import load_vocabulary
from traj_cnn.training.evaluation import PER_CLIP_COLUMNS, evaluate
from traj_cnn.training.table1_training import epoch_plan, learning_rate_at

torch.set_num_threads(1)


def _parse(module, argv):
    parser = argparse.ArgumentParser()
    module.add_arguments(parser)
    return parser.parse_args(argv)


def _train(data, out, *extra):
    argv = ["--data", str(data), "--out", str(out), "--epochs", "10", "--batch-size", "16",
            "--conv2-channels", "32", "--no-cache", "--quiet", "--threads", "1", *extra]
    return train_command.run(_parse(train_command, argv))


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    return write_tone_corpus(tmp_path_factory.mktemp("tones"))


@pytest.fixture(scope="module")
def trained(corpus, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    assert _train(corpus, out, "--no-augment", "--lr", "3e-3") == 0
    return out


def _history(out):
    with (out / "history.csv").open() as stream:
        return list(csv.DictReader(stream))


def test_training_on_generated_tones_reduces_the_loss_well_below_all_zero(trained):
    history = _history(trained)
    assert len(history) == 10
    train_rmse = [float(row["train_rmse"]) for row in history]
    val_rmse = [float(row["val_rmse"]) for row in history]
    assert train_rmse[-1] < 0.6 * train_rmse[0]
    all_zero_val_rmse = np.sqrt((5 + 4 + 0.49 + 4 * 0.64) * 2 / 60)  # zero, one, on x 2 clips
    assert min(val_rmse) < 0.6 * all_zero_val_rmse
    assert (trained / "history.png").stat().st_size > 1000


def test_the_kept_checkpoint_is_the_best_validation_epoch(trained):
    history = _history(trained)
    best = min(history, key=lambda row: float(row["val_rmse"]))
    checkpoint = load_checkpoint(trained / "model.pt")
    assert checkpoint.metrics["best_epoch"] == int(best["epoch"])
    # history.csv writes 6 decimals, so the two agree to within one unit of its last
    # digit (a relative 1e-6 failed whenever the rounding exceeded 1e-6 of the value)
    assert checkpoint.metrics["validation"]["rmse"] == pytest.approx(float(best["val_rmse"]),
                                                                     rel=0, abs=1e-6)
    summary = json.loads((trained / "train_summary.json").read_text())
    assert summary["best_epoch"] == int(best["epoch"])
    assert summary["data"]["epoch_composition"]["silence_share"] == pytest.approx(0.1, abs=0.02)


def test_eval_command_writes_the_report_for_the_test_split(trained, corpus, tmp_path, capsys):
    out = tmp_path / "eval.json"
    args = _parse(eval_command, ["--data", str(corpus), "--model", str(trained / "model.pt"),
                                 "--json", str(out), "--per-clip", str(tmp_path / "c.csv")])
    assert eval_command.run(args) == 0
    report = json.loads(out.read_text())
    assert report["n_clips"] == 12  # six words x two clips of the testing speaker
    assert set(report["per_word_rmse"]) == {"zero", "one", "on", "off", "other"}
    assert report["rmse"] < report["baseline_rmse"]
    printed = capsys.readouterr().out
    assert "paper_weighted_rmse" in printed
    assert "node decision (max_distance 0.4, on_uncertain relax)" in printed
    assert report["decision_rule"] == {"max_distance": 0.4, "on_uncertain": "relax"}
    assert sum(report["decision_counts"].values()) == 12
    with (tmp_path / "c.csv").open() as stream:
        rows = list(csv.reader(stream))
    assert len(rows) == 13
    assert tuple(rows[0]) == PER_CLIP_COLUMNS


OLD_PER_CLIP_COLUMNS = ["file", "word", "group", "target_thumb", "target_index", "target_middle",
                        "target_ring", "target_pinky", "predicted_thumb", "predicted_index",
                        "predicted_middle", "predicted_ring", "predicted_pinky"]
# Hand-made outputs, given to the clips in turn: near "zero", beyond every gesture,
# exactly "one", near the relaxed hand, a half-closed hand, and NaN.
FIXED_OUTPUTS = np.array([
    [1.0, 1.0, 1.0, 1.0, 0.7], [1.0, 0.45, 1.0, 1.0, 1.0], [1.0, 0.0, 1.0, 1.0, 1.0],
    [0.1, 0.1, 0.1, 0.0, 0.0], [0.3, 0.3, 0.3, 0.0, 0.3], [np.nan, 0.0, 0.0, 0.0, 0.0],
], dtype=np.float32)


class FixedOutputPredictor:
    """Answers clip n with ``FIXED_OUTPUTS[n % 6]``: eval's decisions on known outputs."""

    def __init__(self) -> None:
        self.checkpoint = types.SimpleNamespace(path=pathlib.Path("fixed.pt"), metrics={},
                                                vocabulary=load_vocabulary())
        self.vocabulary = self.checkpoint.vocabulary
        self.decision_grids = 1
        self.calls = 0

    def predict_waveforms(self, waveforms: np.ndarray) -> np.ndarray:
        """One fixed output per waveform, continuing the cycle across batches."""
        rows = [FIXED_OUTPUTS[(self.calls + i) % len(FIXED_OUTPUTS)]
                for i in range(len(waveforms))]
        self.calls += len(waveforms)
        return np.stack(rows)


@pytest.fixture
def fixed_predictor(monkeypatch):
    predictor = FixedOutputPredictor()
    monkeypatch.setattr(TrajectoryPredictor, "from_checkpoint",
                        classmethod(lambda cls, path=None, num_threads=1: predictor))
    return predictor


def test_evals_decision_for_each_clip_is_the_nodes_decide(fixed_predictor, corpus):
    evaluation = evaluate(fixed_predictor, [corpus], "testing")
    assert len(evaluation.decisions) == len(evaluation.clips) == 12
    for output, ours in zip(evaluation.predictions, evaluation.decisions, strict=True):
        node = decide(output, fixed_predictor.vocabulary)  # the node's call, its defaults
        assert (ours.decision, ours.nearest_word, ours.distance) == (
            node.decision, node.nearest_word, node.distance)
        np.testing.assert_array_equal(ours.published, node.published)
    assert {d.decision for d in evaluation.decisions} == {"command", "uncertain_relaxed"}


def test_the_per_clip_csv_keeps_the_old_columns_first_and_adds_the_decision(
        fixed_predictor, corpus, tmp_path):
    csv_path = tmp_path / "clips.csv"
    args = _parse(eval_command, ["--data", str(corpus), "--per-clip", str(csv_path)])
    assert eval_command.run(args) == 0
    with csv_path.open() as stream:
        header, *rows = list(csv.reader(stream))
    assert header[:13] == OLD_PER_CLIP_COLUMNS
    assert header[13:] == ["decided_word", "published_thumb", "published_index",
                           "published_middle", "published_ring", "published_pinky",
                           "nearest_word", "nearest_distance", "decision"]
    vocabulary = fixed_predictor.vocabulary
    for row in rows:
        record = dict(zip(header, row, strict=True))
        output = np.array([float(record[f"predicted_{f}"]) for f in
                           ("thumb", "index", "middle", "ring", "pinky")], dtype=np.float32)
        node = decide(output, vocabulary)
        assert record["decision"] == node.decision
        assert record["decided_word"] == (node.nearest_word if node.decision == "command"
                                          else "relaxed")
        assert [float(v) for v in row[14:19]] == pytest.approx(node.published.tolist(), abs=1e-4)
        assert record["nearest_word"] == node.nearest_word
        assert float(record["nearest_distance"]) == pytest.approx(node.distance, abs=1e-4)
    decided = {row[13] for row in rows}
    assert {"zero", "one", "five", "relaxed"} <= decided


def test_ignore_leaves_the_published_columns_empty(fixed_predictor, corpus, tmp_path, capsys):
    csv_path, json_path = tmp_path / "clips.csv", tmp_path / "eval.json"
    args = _parse(eval_command, ["--data", str(corpus), "--per-clip", str(csv_path),
                                 "--json", str(json_path), "--on-uncertain", "ignore",
                                 "--max-distance", "0.5"])
    assert eval_command.run(args) == 0
    report = json.loads(json_path.read_text())
    assert report["decision_rule"] == {"max_distance": 0.5, "on_uncertain": "ignore"}
    assert "node decision (max_distance 0.5, on_uncertain ignore)" in capsys.readouterr().out
    with csv_path.open() as stream:
        rows = list(csv.DictReader(stream))
    ignored = [row for row in rows if row["decision"] == "uncertain_ignored"]
    assert ignored and all(row["decided_word"] == "ignored" and row["published_thumb"] == ""
                           for row in ignored)


@pytest.mark.parametrize("value", ["0", "-0.1", "nan", "inf"])
def test_eval_refuses_a_max_distance_that_is_not_a_positive_number(value, monkeypatch, capsys):
    def never_loaded(*_args, **_kwargs):
        raise AssertionError("the model must not load for a refused option")

    monkeypatch.setattr(TrajectoryPredictor, "from_checkpoint", never_loaded)
    args = _parse(eval_command, ["--data", "nowhere", "--max-distance", value])
    assert eval_command.run(args) == 2
    error = capsys.readouterr().err
    assert "--max-distance must be a finite number > 0" in error
    assert "the node's default is 0.4" in error


@pytest.mark.parametrize("argv, message", [
    (["--on-uncertain", "hold"], "invalid choice: 'hold'"),
    (["--max-distance", "near"], "invalid float value: 'near'"),
])
def test_eval_refuses_an_unknown_on_uncertain_or_a_word_for_a_distance(argv, message, capsys):
    with pytest.raises(SystemExit) as stop:
        _parse(eval_command, ["--data", "nowhere", *argv])
    assert stop.value.code == 2
    assert message in capsys.readouterr().err


def test_evals_rule_defaults_are_the_nodes():
    from traj_cnn.traj_cnn_node import PARAMETERS

    args = _parse(eval_command, ["--data", "d"])
    defaults = inspect.signature(decide).parameters
    assert args.max_distance == DEFAULT_MAX_DISTANCE == defaults["max_distance"].default
    assert args.on_uncertain == DEFAULT_ON_UNCERTAIN == defaults["on_uncertain"].default
    # the node's table must keep the same values, or eval would judge another rule
    assert PARAMETERS["max_distance"].default == DEFAULT_MAX_DISTANCE
    assert PARAMETERS["on_uncertain"].default == DEFAULT_ON_UNCERTAIN
    parser = argparse.ArgumentParser()
    eval_command.add_arguments(parser)
    assert "(default 0.4, the node's)" in " ".join(parser.format_help().split())


def test_training_is_deterministic_given_a_seed(corpus, tmp_path):
    for name in ("a", "b"):
        assert _train(corpus, tmp_path / name, "--epochs", "2", "--seed", "5") == 0
    first = load_checkpoint(tmp_path / "a" / "model.pt").model.state_dict()
    second = load_checkpoint(tmp_path / "b" / "model.pt").model.state_dict()
    for key in first:
        torch.testing.assert_close(first[key], second[key], rtol=0, atol=0)
    assert [r["train_rmse"] for r in _history(tmp_path / "a")] == \
        [r["train_rmse"] for r in _history(tmp_path / "b")]


def test_fine_tuning_with_freezing_changes_only_the_last_layer(trained, corpus, tmp_path):
    vocabulary = tmp_path / "v.yaml"
    vocabulary.write_text("words:\n  zero: [0, 1, 1, 1, 1]\n  cat: [1, 1, 0, 0, 0]\n")
    assert _train(corpus, tmp_path / "tuned", "--init", str(trained / "model.pt"),
                  "--freeze-all-but-last", "--vocabulary", str(vocabulary), "--epochs", "2") == 0
    before = load_checkpoint(trained / "model.pt")
    after = load_checkpoint(tmp_path / "tuned" / "model.pt")
    assert after.vocabulary.words == ("zero", "cat")
    assert after.feature_config == before.feature_config
    for key, value in before.model.state_dict().items():
        changed = not torch.equal(value, after.model.state_dict()[key])
        assert changed == key.startswith("dense2."), key


def test_init_keeps_the_checkpoints_feature(trained, corpus, tmp_path, capsys):
    code = _train(corpus, tmp_path / "x", "--init", str(trained / "model.pt"),
                  "--feature", "log_mel")
    assert code == 2
    assert "--init keeps the checkpoint's feature" in capsys.readouterr().err


def test_log_mel_with_spec_augment_and_all_waveform_augmentations_trains(corpus, tmp_path):
    assert _train(corpus, tmp_path / "mel", "--epochs", "1", "--feature", "log_mel",
                  "--per-utterance", "cmvn", "--speed-range", "0.1", "--vtlp-range", "0.1",
                  "--freq-masks", "2", "--freq-mask-rows", "5", "--time-masks", "2",
                  "--time-mask-frames", "8", "--lr-schedule", "cosine",
                  "--unknown-ratio", "0.3", "--word-balance", "1", "--repeat", "2") == 0
    checkpoint = load_checkpoint(tmp_path / "mel" / "model.pt")
    assert checkpoint.feature_config.shape == (40, 71)
    assert checkpoint.normaliser.per_utterance == "cmvn"


def test_validate_on_scores_only_the_named_folders_validation_split(corpus, tmp_path):
    other = write_tone_corpus(tmp_path / "other", speakers=8, seed=1)
    (other / "dog").rename(other / "bird")  # a word the training folder lacks
    out = tmp_path / "run"
    assert _train(corpus, out, "--epochs", "1", "--no-augment",
                  "--validate-on", str(other)) == 0
    summary = json.loads((out / "train_summary.json").read_text())
    assert summary["data"]["validation_folders"] == [str(other)]
    assert summary["data"]["validation_words"] == SpeechCommandsFolder(other).word_counts(
        "validation")
    assert "bird" not in summary["data"]["training_words"]


def test_epoch_plan_honours_repeats_and_the_unknown_and_silence_ratios():
    vocabulary = load_vocabulary()
    words = ["zero"] * 10 + ["one"] * 2 + ["cat"] * 30 + ["dog"] * 20
    sources = np.array([0] * 12 + [1] * 50)
    rng = np.random.default_rng(0)
    plan, composition = epoch_plan(words, sources, vocabulary, [3.0, 1.0], 0.0, 0.5, 0.2, rng)
    assert composition["per_word"] == {"one": 6, "zero": 30}
    assert composition["unknown"] == 36
    assert composition["silence"] == 18
    assert np.sum(plan == -1) == 18 and plan.size == 90
    words = ["zero"] * 400 + ["one"] * 100 + ["cat"] * 50
    _, balanced = epoch_plan(words, np.zeros(550, dtype=int), vocabulary, [1.0], 1.0, None, 0.0,
                             np.random.default_rng(1))
    assert sum(balanced["per_word"].values()) == 500
    assert 200 < balanced["per_word"]["one"] < 300  # ~250 each instead of 100 / 400
    assert balanced["unknown"] == 50


def test_cosine_schedule_and_warmup():
    from traj_cnn.training.table1_training import TrainConfig

    config = TrainConfig(data_dirs=["x"], out_dir="y", epochs=10, learning_rate=1.0,
                         lr_schedule="cosine", lr_min_factor=0.1, warmup_epochs=2)
    rates = [learning_rate_at(e, config) for e in range(10)]
    assert rates[:3] == [0.5, 1.0, 1.0]
    assert all(a >= b for a, b in zip(rates[2:], rates[3:], strict=False))
    assert rates[-1] > 0.1


def test_feature_cache_reuses_and_invalidates(corpus, tmp_path):
    clips = SpeechCommandsFolder(corpus).split("validation")
    waveforms = load_waveforms(clips)
    first = cached_features(clips, waveforms, FeatureConfig(), tmp_path)
    assert len(list(tmp_path.glob("*.npy"))) == 1
    again = cached_features(clips, np.zeros_like(waveforms), FeatureConfig(), tmp_path)
    np.testing.assert_array_equal(first, again)  # read back, not recomputed from zeros
    cached_features(clips, waveforms, FeatureConfig("log_mel"), tmp_path)
    assert len(list(tmp_path.glob("*.npy"))) == 2



def test_feature_cache_follows_the_bytes_not_the_folder_or_its_times(corpus, tmp_path):
    """A copy of the data (new paths, new modification times) finds its cached features;
    a clip whose bytes change does not get the stale ones."""
    import os
    import shutil

    clips = SpeechCommandsFolder(corpus).split("validation")
    cache = tmp_path / "cache"
    first = cached_features(clips, load_waveforms(clips), FeatureConfig(), cache)
    copy = tmp_path / "copy"
    shutil.copytree(corpus, copy)
    for wav in copy.rglob("*.wav"):
        os.utime(wav, ns=(1, 1))
    copied = SpeechCommandsFolder(copy).split("validation")
    assert [c.relative_name for c in copied] == [c.relative_name for c in clips]
    again = cached_features(copied, np.zeros_like(load_waveforms(copied)), FeatureConfig(),
                            cache)
    np.testing.assert_array_equal(first, again)
    assert len(list(cache.glob("*.npy"))) == 1
    changed = copied[0].path
    data = bytearray(changed.read_bytes())
    data[-2:] = bytes([data[-2] ^ 0x55, data[-1] ^ 0x55])
    changed.write_bytes(bytes(data))
    cached_features(copied, load_waveforms(copied), FeatureConfig(), cache)
    assert len(list(cache.glob("*.npy"))) == 2

def test_noise_is_mixed_at_the_asked_snr_and_augmentation_is_seeded():
    rng = np.random.default_rng(0)
    clip = (np.sin(np.arange(16000) / 5) * 3000)[None]
    bank = [np.random.default_rng(1).standard_normal(40000) * 500]
    config = AugmentConfig(time_shift_ms=0, gain_db=0, noise_probability=1.0,
                           snr_db_min=10, snr_db_max=10)
    noisy = augment_waveforms(clip, config, bank, rng)
    snr = 10 * np.log10(np.mean(clip**2) / np.mean((noisy - clip) ** 2))
    assert snr == pytest.approx(10, abs=0.01)
    config = AugmentConfig()
    a = augment_waveforms(clip, config, bank, np.random.default_rng(3))
    b = augment_waveforms(clip, config, bank, np.random.default_rng(3))
    np.testing.assert_array_equal(a, b)
    silence = make_silence(20, bank, np.random.default_rng(0))
    assert silence.shape == (20, 16000) and np.abs(silence).max() <= 32767


def test_a_random_channel_keeps_the_level_and_colours_or_reverberates_the_sound():
    """The microphone EQ keeps the RMS and changes the band energies by at most the asked
    range; a room spreads a click's energy over the reverberation time; off is identity."""
    rng = np.random.default_rng(0)
    white = rng.standard_normal(16000) * 1000
    np.testing.assert_array_equal(random_channel(white, ChannelAugment(), rng), white)
    coloured = random_channel(white, ChannelAugment(eq_db=6.0), np.random.default_rng(1))
    assert coloured.shape == white.shape
    assert np.sqrt(np.mean(coloured**2)) == pytest.approx(np.sqrt(np.mean(white**2)))
    bands_in = np.abs(np.fft.rfft(white))[:8000].reshape(40, -1)
    bands_out = np.abs(np.fft.rfft(coloured))[:8000].reshape(40, -1)
    change_db = 20 * np.log10(np.sqrt((bands_out**2).mean(1) / (bands_in**2).mean(1)))
    assert np.ptp(change_db) > 3.0  # coloured, not a plain gain
    assert np.ptp(change_db) <= 2 * 6.0 + 0.5
    click = np.zeros(16000)
    click[1000] = 10000.0
    room = random_channel(click, ChannelAugment(reverb_prob=1.0, drr_db=(0.0, 0.0)),
                          np.random.default_rng(2))
    late = np.sum(room[1000 + 160:] ** 2) / np.sum(room**2)
    assert 0.3 < late < 0.7  # DRR 0 dB: about as much reverberant energy as direct
    assert np.abs(room).max() <= 32767 and EQ_KNOTS >= 2
    for bad in ({"eq_db": -1.0}, {"reverb_prob": 1.5}, {"rt60_s": (0.6, 0.1)},
                {"drr_db": (5.0, 0.0)}):
        with pytest.raises(TrajCnnError):
            ChannelAugment(**bad)


def test_spec_augment_masks_bands_with_the_mean():
    features = np.ones((3, 40, 71), dtype=np.float32)
    config = AugmentConfig(freq_masks=1, freq_mask_rows=10, time_masks=1, time_mask_frames=20)
    masked = spec_augment(features, config, np.random.default_rng(0))
    assert np.all(features == 1)  # input untouched
    assert np.any(masked == 0)
    zero_rows = (masked == 0).all(axis=2).sum(axis=1)
    assert np.all(zero_rows <= 10)


def test_eval_of_a_folder_with_a_truncated_wav_header_is_one_line_and_exit_2(
        fixed_predictor, corpus, tmp_path, capsys):
    """Issue 37: scipy raised struct.error here, a traceback and exit 1."""
    import shutil

    data = tmp_path / "data"
    shutil.copytree(corpus, data)
    broken = SpeechCommandsFolder(data).split("testing")[0].path
    broken.write_bytes(broken.read_bytes()[:30])
    assert eval_command.run(_parse(eval_command, ["--data", str(data)])) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "truncated fmt chunk" in err and str(broken) in err


@pytest.mark.parametrize("extra", [("--decision-grids", "2"), ("--relaxed-offset", "1")])
def test_embedding_only_decision_options_are_refused_for_other_features(
        corpus, tmp_path, capsys, extra):
    assert _train(corpus, tmp_path / "out", *extra) == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert error == ["speech-hand train: --decision-grids and --relaxed-offset need "
                     "--feature speech_embedding"]
    assert not (tmp_path / "out").exists()


def test_decision_grids_other_than_one_or_two_are_a_usage_error(capsys):
    with pytest.raises(SystemExit) as stop:
        _parse(train_command, ["--data", "x", "--out", "y", "--decision-grids", "3"])
    assert stop.value.code == 2
    assert "--decision-grids" in capsys.readouterr().err
