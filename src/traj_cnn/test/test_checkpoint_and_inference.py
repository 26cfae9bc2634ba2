import time

import numpy as np
import pytest
import torch
from traj_cnn.errors import TrajCnnError
from traj_cnn.runtime.checkpoint import default_model_path, load_checkpoint, save_checkpoint
from traj_cnn.runtime.features import FeatureConfig, compute_features, prepare_waveform
from traj_cnn.runtime.inference import TrajectoryPredictor
from traj_cnn.runtime.model import TrajCNN
from traj_cnn.runtime.normalisation import FeatureNormaliser
from traj_cnn.runtime.vocabulary import load_vocabulary

torch.set_num_threads(1)


def _speech(seed=0, rate=16000, seconds=1.0):
    rng = np.random.default_rng(seed)
    t = np.arange(int(rate * seconds)) / rate
    signal = 5000 * np.sin(2 * np.pi * rng.uniform(200, 3000) * t) * np.hanning(t.size)
    return (signal + 200 * rng.standard_normal(t.size)).astype(np.int16)


def _checkpoint(path, config=None, per_utterance="none"):
    config = config or FeatureConfig()
    torch.manual_seed(0)
    model = TrajCNN(config.shape, conv2_channels=32)
    features = np.stack([compute_features(_speech(s), 16000, config) for s in range(4)])
    normaliser = FeatureNormaliser.fit(features, per_utterance)
    # Make the network's outputs non-trivial so the round trip compares real numbers.
    with torch.no_grad():
        model.dense2.bias.fill_(0.3)
    model.eval()
    return save_checkpoint(path, model, config, normaliser, load_vocabulary(),
                           {"best_epoch": 3, "note": "test"})


def test_round_trip_keeps_weights_feature_normalisation_vocabulary_and_metrics(tmp_path):
    config = FeatureConfig("log_mel", n_mels=40)
    path = _checkpoint(tmp_path / "model.pt", config, "cmvn")
    loaded = load_checkpoint(path)
    assert loaded.feature_config == config
    assert loaded.normaliser.per_utterance == "cmvn"
    assert loaded.vocabulary == load_vocabulary()
    assert loaded.metrics == {"best_epoch": 3, "note": "test"}
    assert not loaded.model.training
    again = load_checkpoint(path)
    for key, value in loaded.model.state_dict().items():
        torch.testing.assert_close(value, again.model.state_dict()[key])
    assert path.stat().st_size < 2_000_000


def test_corrupt_and_foreign_files_fail_with_a_clear_message(tmp_path):
    path = _checkpoint(tmp_path / "model.pt")
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(path.read_bytes()[:5000])
    with pytest.raises(TrajCnnError, match="not a readable traj_cnn checkpoint"):
        load_checkpoint(truncated)
    text = tmp_path / "notes.pt"
    text.write_text("hello")
    with pytest.raises(TrajCnnError, match="not a readable traj_cnn checkpoint"):
        load_checkpoint(text)
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": {}}, foreign)
    with pytest.raises(TrajCnnError, match="not a traj_cnn checkpoint"):
        load_checkpoint(foreign)
    with pytest.raises(TrajCnnError, match="speech-hand train"):
        load_checkpoint(tmp_path / "absent.pt")


def test_default_model_path_is_packaged_and_its_absence_says_how_to_train():
    path = default_model_path()
    assert path.name == "default_model.pt" and path.parent.name == "data"
    if not path.exists():
        with pytest.raises(TrajCnnError, match="speech-hand train"):
            load_checkpoint(path)


def test_predict_gives_five_clamped_float32_values(tmp_path):
    predictor = TrajectoryPredictor.from_checkpoint(_checkpoint(tmp_path / "m.pt"))
    trajectory = predictor.predict(_speech(1), 16000)
    assert trajectory.shape == (5,) and trajectory.dtype == np.float32
    assert np.all((trajectory >= 0) & (trajectory <= 1))


def test_predict_accepts_other_rates_and_channels(tmp_path):
    predictor = TrajectoryPredictor.from_checkpoint(_checkpoint(tmp_path / "m.pt"))
    mono_48k = _speech(2, rate=48000)
    stereo = np.stack([mono_48k, mono_48k], axis=1)
    np.testing.assert_allclose(predictor.predict(stereo, 48000),
                               predictor.predict(mono_48k, 48000), atol=1e-5)
    np.testing.assert_allclose(predictor.predict(stereo.reshape(-1), 48000, channels=2),
                               predictor.predict(mono_48k, 48000), atol=1e-5)


def test_batch_path_equals_one_clip_at_a_time(tmp_path):
    predictor = TrajectoryPredictor.from_checkpoint(
        _checkpoint(tmp_path / "m.pt", FeatureConfig("mfcc")))
    clips = [_speech(s) for s in range(3)]
    batch = predictor.predict_waveforms(np.stack([prepare_waveform(c, 16000) for c in clips]))
    for row, clip in enumerate(clips):
        np.testing.assert_allclose(batch[row], predictor.predict(clip, 16000), atol=1e-5)


def test_non_finite_audio_raises_instead_of_guessing(tmp_path):
    predictor = TrajectoryPredictor.from_checkpoint(_checkpoint(tmp_path / "m.pt"))
    clip = _speech(0).astype(np.float32) / 32768
    clip[100] = np.nan
    with pytest.raises(TrajCnnError, match="NaN"):
        predictor.predict(clip, 16000)


def test_corrupt_weights_giving_nan_raise(tmp_path):
    predictor = TrajectoryPredictor.from_checkpoint(_checkpoint(tmp_path / "m.pt"))
    with torch.no_grad():
        predictor.model.dense2.bias.fill_(float("nan"))
    with pytest.raises(TrajCnnError, match="non-finite"):
        predictor.predict(_speech(0), 16000)


def test_one_prediction_is_well_inside_real_time(tmp_path):
    # The node's budget is 5 ms p95 on one core; this generous bound only catches a
    # gross slowdown on a loaded test machine.
    predictor = TrajectoryPredictor.from_checkpoint(_checkpoint(tmp_path / "m.pt"), num_threads=1)
    clip = _speech(0)
    predictor.predict(clip, 16000)
    durations = []
    for _ in range(30):
        started = time.perf_counter()
        predictor.predict(clip, 16000)
        durations.append(time.perf_counter() - started)
    assert np.percentile(durations, 95) < 0.1
