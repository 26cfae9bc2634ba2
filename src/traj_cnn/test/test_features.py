import numpy as np
import pytest
import scipy.signal
from traj_cnn.errors import TrajCnnError
from traj_cnn.runtime.features import (
    FeatureConfig,
    compute_features,
    compute_features_batch,
    log_spectrogram,
    mel_filterbank,
    power_spectrogram,
    prepare_waveform,
    warp_frequency,
)


def _speechlike(seconds=1.0, rate=16000, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * rate)) / rate
    tone = 6000 * np.sin(2 * np.pi * 440 * t) * np.hanning(t.size)
    return np.clip(tone + 300 * rng.standard_normal(t.size), -32768, 32767).astype(np.int16)


def _peak_hz(waveform):
    spectrum = np.abs(np.fft.rfft(waveform))
    return np.fft.rfftfreq(waveform.size, 1 / 16000)[np.argmax(spectrum)]


def test_log_spectrogram_is_exactly_scipys_default_spectrogram_logged():
    clip = _speechlike()
    _, _, power = scipy.signal.spectrogram(clip.astype(np.float64), fs=16000)
    expected = np.log(power + 1e-10).astype(np.float32)
    result = log_spectrogram(clip)
    assert result.shape == (129, 71)
    assert result.dtype == np.float32
    np.testing.assert_array_equal(result, expected)


def test_float_input_is_full_scale_one_and_matches_int16():
    clip = _speechlike()
    np.testing.assert_allclose(log_spectrogram(clip.astype(np.float32) / 32768.0),
                               log_spectrogram(clip), atol=1e-4)


def test_short_clip_is_left_aligned_and_zero_padded():
    clip = _speechlike(0.5)
    waveform = prepare_waveform(clip, 16000)
    assert waveform.shape == (16000,)
    np.testing.assert_array_equal(waveform[:8000], clip.astype(np.float64))
    assert not waveform[8000:].any()
    assert log_spectrogram(clip).shape == (129, 71)


def test_long_clip_keeps_its_first_second():
    clip = _speechlike(1.7)
    np.testing.assert_array_equal(prepare_waveform(clip, 16000), clip[:16000].astype(np.float64))


@pytest.mark.parametrize("rate", [8000, 22050, 44100, 48000])
def test_other_rates_are_resampled_to_16k(rate):
    t = np.arange(rate) / rate
    tone = (8000 * np.sin(2 * np.pi * 1000 * t)).astype(np.int16)
    waveform = prepare_waveform(tone, rate)
    assert waveform.shape == (16000,)
    assert abs(_peak_hz(waveform) - 1000) < 2
    assert 0.9 < waveform[1000:15000].std() / tone.std() < 1.1


def test_multichannel_input_is_mixed_down_interleaved_or_2d():
    left = _speechlike(seed=1).astype(np.int32)
    right = _speechlike(seed=2).astype(np.int32)
    frames = np.stack([left, right], axis=1).astype(np.int16)
    expected = (left + right) / 2.0
    np.testing.assert_allclose(prepare_waveform(frames, 16000), expected)
    np.testing.assert_allclose(prepare_waveform(frames.reshape(-1), 16000, channels=2), expected)


def test_stereo_at_48k_goes_through_both_paths():
    rate = 48000
    t = np.arange(rate) / rate
    tone = (5000 * np.sin(2 * np.pi * 700 * t)).astype(np.int16)
    interleaved = np.stack([tone, tone], axis=1).reshape(-1)
    np.testing.assert_allclose(prepare_waveform(interleaved, rate, channels=2),
                               prepare_waveform(tone, rate), atol=1e-6)


def test_wav_sample_formats_share_the_int16_scale():
    clip = _speechlike()
    as_int32 = clip.astype(np.int32) << 16
    as_uint8 = ((clip.astype(np.int32) >> 8) + 128).astype(np.uint8)
    np.testing.assert_allclose(prepare_waveform(as_int32, 16000), clip)
    np.testing.assert_allclose(prepare_waveform(as_uint8, 16000), clip, atol=256)


@pytest.mark.parametrize("bad", [np.array([0.0, np.nan, 1.0]), np.array([np.inf] * 10)])
def test_non_finite_audio_is_refused(bad):
    with pytest.raises(TrajCnnError, match="NaN or infinite"):
        prepare_waveform(bad, 16000)


def test_interleaved_samples_must_be_whole_frames():
    with pytest.raises(TrajCnnError, match="whole frames"):
        prepare_waveform(np.zeros(5, dtype=np.int16), 16000, channels=2)


@pytest.mark.parametrize("config, shape", [
    (FeatureConfig(), (129, 71)),
    (FeatureConfig("log_mel", n_mels=40), (40, 71)),
    (FeatureConfig("log_mel", n_mels=64), (64, 71)),
    (FeatureConfig("mfcc", n_mels=40, n_mfcc=13), (13, 71)),
])
def test_every_feature_has_its_declared_fixed_shape(config, shape):
    features = compute_features(_speechlike(0.8), 16000, config)
    assert config.shape == shape
    assert features.shape == shape
    assert features.dtype == np.float32
    assert np.all(np.isfinite(features))


def test_batch_features_equal_one_clip_at_a_time():
    config = FeatureConfig("log_mel")
    clips = np.stack([prepare_waveform(_speechlike(seed=s), 16000) for s in range(3)])
    batch = compute_features_batch(clips, config)
    for row in range(3):
        single = compute_features(clips[row].astype(np.int16), 16000, config)
        np.testing.assert_allclose(batch[row], single, rtol=1e-6, atol=1e-5)


def test_a_prepared_waveform_is_not_scaled_twice():
    with pytest.raises(TrajCnnError, match="full scale"):
        prepare_waveform(prepare_waveform(_speechlike(), 16000), 16000)


def test_log_mel_of_a_tone_peaks_in_the_band_holding_it():
    rate = 16000
    t = np.arange(rate) / rate
    tone = (8000 * np.sin(2 * np.pi * 1000 * t)).astype(np.int16)
    config = FeatureConfig("log_mel", n_mels=40)
    features = compute_features(tone, rate, config)
    bank = mel_filterbank(40, 20.0, 8000.0)
    bin_of_1k = int(round(1000 / 62.5))
    assert np.argmax(features.mean(axis=1)) == np.argmax(bank[:, bin_of_1k])


def test_mel_filterbank_has_no_empty_band_even_when_bands_are_narrow():
    bank = mel_filterbank(80, 20.0, 8000.0)
    assert bank.shape == (80, 129)
    assert np.all(bank.sum(axis=1) > 0)


def test_feature_config_round_trips_and_rejects_unknown_names():
    config = FeatureConfig("mfcc", n_mels=32, n_mfcc=12)
    assert FeatureConfig.from_dict(config.to_dict()) == config
    with pytest.raises(TrajCnnError, match="unknown feature"):
        FeatureConfig("pncc")
    with pytest.raises(TrajCnnError, match="unknown feature parameters"):
        FeatureConfig.from_dict({"name": "log_mel", "n_mel": 40})


def test_decision_grids_is_one_or_two_for_the_embedding_and_defaults_to_one():
    two = FeatureConfig("speech_embedding", decision_grids=2)
    assert FeatureConfig.from_dict(two.to_dict()) == two
    older = {k: v for k, v in two.to_dict().items() if k != "decision_grids"}
    assert FeatureConfig.from_dict(older).decision_grids == 1  # checkpoints before grids
    for bad in (0, 3):
        with pytest.raises(TrajCnnError, match="decision_grids must be 1 or 2"):
            FeatureConfig("speech_embedding", decision_grids=bad)
    with pytest.raises(TrajCnnError, match="speech_embedding feature only"):
        FeatureConfig("log_mel", decision_grids=2)


def test_vtlp_warp_of_one_is_identity_and_other_factors_move_energy():
    power = power_spectrogram(prepare_waveform(_speechlike(), 16000))
    np.testing.assert_allclose(warp_frequency(power, 1.0), power)
    peak = np.argmax(power.mean(axis=1))
    assert np.argmax(warp_frequency(power, 1.2).mean(axis=1)) > peak
    assert np.argmax(warp_frequency(power, 0.8).mean(axis=1)) < peak
