"""The PyTorch port of Google's speech_embedding against onnxruntime, and its streaming.

The reference is the wheel's own ONNX files run by onnxruntime, on speech-like audio
(a real clip when ../shared is there, else a synthetic vowel-like signal) with a noise
floor, so neither floor nor top-dB clip binds.
"""

import pathlib

import numpy as np
import pytest
import torch
from traj_cnn.errors import TrajCnnError
from traj_cnn.runtime.checkpoint import load_checkpoint, save_checkpoint
from traj_cnn.runtime.embedding_feature import (
    WINDOW_SPAN,
    decision_grid_offsets,
    decision_grid_shifts,
    decision_instant,
    detection_instant,
    filled_decision,
    place_clip,
    span_audio,
)
from traj_cnn.runtime.features import FeatureConfig
from traj_cnn.runtime.heads import TemporalConvHead
from traj_cnn.runtime.inference import TrajectoryPredictor
from traj_cnn.runtime.normalisation import FeatureNormaliser
from traj_cnn.runtime.speech_embedding import (
    ONNX_MEL,
    STEP_SAMPLES,
    MelConfig,
    SpeechEmbedding,
    StreamingEmbedder,
    load_onnx_weights,
    load_wheel_front_end,
    n_embeddings,
    one_lsb_mel_power,
    samples_for_embeddings,
    warp_frequencies,
    wheel_onnx_paths,
)
from traj_cnn.runtime.utterance_detector import DetectorConfig, UtteranceDetector
from traj_cnn.runtime.vocabulary import load_vocabulary

torch.set_num_threads(1)
REAL_ZERO = (pathlib.Path(__file__).resolve().parents[3].parent / "shared" / "data"
             / "speech_commands_real" / "zero")


def _speechlike(seconds=2.0, seed=0):
    rng = np.random.default_rng(seed)
    n = int(16000 * seconds)
    t = np.arange(n) / 16000
    pitch = 120 + 30 * np.sin(2 * np.pi * 3 * t)
    voiced = sum(np.sin(2 * np.pi * k * np.cumsum(pitch) / 16000) / k for k in range(1, 20))
    envelope = np.clip(np.sin(np.pi * (t - 0.5) / 0.8), 0, None) * (t > 0.5) * (t < 1.3)
    audio = 6000 * envelope * voiced + 30 * rng.standard_normal(n)
    return np.clip(audio, -32768, 32767).astype(np.int16)


def _audio():
    files = sorted(REAL_ZERO.glob("*.wav")) if REAL_ZERO.is_dir() else []
    if not files:
        return _speechlike()
    from traj_cnn.datasets.speech_commands import read_wav

    clip, _ = read_wav(files[0])
    noise = np.random.default_rng(1).integers(-20, 21, 32000)
    audio = noise.astype(np.int64)
    audio[8000:8000 + clip.size] += clip
    return np.clip(audio, -32768, 32767).astype(np.int16)


@pytest.fixture(scope="module")
def onnx_front_end():
    front_end = SpeechEmbedding(ONNX_MEL)
    load_onnx_weights(front_end, *wheel_onnx_paths())
    return front_end.eval()


@pytest.fixture(scope="module")
def runtime_front_end():
    return load_wheel_front_end()


def test_port_matches_onnxruntime_on_the_same_audio(onnx_front_end):
    ort = pytest.importorskip("onnxruntime")
    mel_path, embedding_path = wheel_onnx_paths()
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    mel_session = ort.InferenceSession(str(mel_path), options)
    embedding_session = ort.InferenceSession(str(embedding_path), options)
    audio = _audio()
    reference_mel = mel_session.run(None, {"input": audio[None].astype(np.float32)})[0]
    reference_mel = reference_mel.squeeze() / 10 + 2  # openwakeword's transform
    with torch.inference_mode():
        mel = onnx_front_end.mel(torch.from_numpy(audio[None].astype(np.float32)))[0].numpy()
        embedding = onnx_front_end(torch.from_numpy(audio[None].astype(np.float32)))[0].numpy()
    assert mel.shape == reference_mel.shape == (197, 32)
    np.testing.assert_allclose(mel, reference_mel, atol=1e-4, rtol=0)
    windows = np.stack([reference_mel[i:i + 76] for i in range(0, 197 - 75, 8)])
    reference = embedding_session.run(None, {"input_1": windows[..., None].astype(
        np.float32)})[0].squeeze()
    assert embedding.shape == (96, 16) and reference.shape == (16, 96)
    np.testing.assert_allclose(embedding.T, reference, atol=1e-4, rtol=0)
    assert np.abs(reference).max() > 1.0  # a real comparison, not of near-zeros


def test_parameter_count_is_the_published_one(onnx_front_end):
    # 328,200 weights and batch-norm statistics; the ONNX file's 328,217 initializer
    # values add 17 graph constants (pad widths, reshape shapes, the -0.4 floor).
    assert sum(p.numel() for p in onnx_front_end.embedding.parameters()) + sum(
        b.numel() for name, b in onnx_front_end.embedding.named_buffers()
        if "running" in name) == 328_200


def test_fully_convolutional_pass_equals_the_windowed_network(runtime_front_end):
    audio = torch.from_numpy(_speechlike(2.5).astype(np.float32)[None])
    with torch.inference_mode():
        mel = runtime_front_end.mel(audio)
        whole = runtime_front_end.embedding.sequence(mel)[0]
        windows = torch.stack([mel[0, i:i + 76] for i in range(0, mel.shape[1] - 75, 8)])
        each = runtime_front_end.embedding(windows)
    assert whole.shape == (96, n_embeddings(audio.shape[1]))
    torch.testing.assert_close(whole.T, each, atol=1e-4, rtol=0)


def test_streaming_gives_the_offline_embeddings_for_any_chunk_size(runtime_front_end):
    audio = _speechlike(3.0)
    offline = runtime_front_end.embed_numpy(audio[None].astype(np.float32))[0]
    for chunk in (1600, 1000, 333):
        streaming = StreamingEmbedder(runtime_front_end)
        for start in range(0, audio.size, chunk):
            streaming.push(audio[start:start + chunk])
        assert streaming.starts[:3] == [0, STEP_SAMPLES, 2 * STEP_SAMPLES]
        got = streaming.window(0, offline.shape[1])
        np.testing.assert_allclose(got, offline, atol=1e-4, rtol=0)


def test_a_shifted_grid_streams_the_offline_embeddings_of_the_later_audio(
        runtime_front_end):
    """A decision's second grid starts 640 samples after the stream, whatever the chunks."""
    audio = _speechlike(3.0)
    shift = decision_grid_shifts(2)[1]
    offline = runtime_front_end.embed_numpy(audio[None, shift:].astype(np.float32))[0]
    for chunk in (1600, 333, 100):
        streaming = StreamingEmbedder(runtime_front_end, grid_shift=shift)
        streaming.reset(origin=500)
        for start in range(0, audio.size, chunk):
            streaming.push(audio[start:start + chunk])
        assert streaming.starts[:2] == [500 + shift, 500 + shift + STEP_SAMPLES]
        np.testing.assert_allclose(streaming.window(500 + shift, offline.shape[1]), offline,
                                   atol=1e-4, rtol=0)
    with pytest.raises(ValueError, match="grid_shift"):
        StreamingEmbedder(runtime_front_end, grid_shift=STEP_SAMPLES)


def test_a_forked_embedder_streams_on_and_leaves_the_original_as_it_was(runtime_front_end):
    """An early commit embeds the room's floor after the held audio on a fork."""
    audio = _speechlike(3.0)
    streaming = StreamingEmbedder(runtime_front_end, keep=100, grid_shift=640)
    streaming.push(audio[:30000])
    held = list(streaming.starts)
    twin = streaming.fork()
    twin.push(audio[30000:])
    assert streaming.starts == held and len(twin.starts) > len(held)
    whole = StreamingEmbedder(runtime_front_end, keep=100, grid_shift=640)
    whole.push(audio)
    assert twin.starts == whole.starts
    np.testing.assert_allclose(np.stack(twin.values), np.stack(whole.values), atol=1e-4,
                               rtol=0)
    streaming.push(audio[30000:])  # the original continues as if no fork was made
    assert streaming.starts == whole.starts


def test_two_grids_are_placed_where_the_node_puts_them():
    """Evaluation's pair of offsets is the node's: half a step, then the shifted grid."""
    assert decision_grid_shifts(1) == (0,) and decision_grid_offsets(1) == (640,)
    assert decision_grid_shifts(2) == (0, 640) and decision_grid_offsets(2) == (640, 0)


def test_window_ending_picks_the_newest_embeddings_that_end_by_the_instant(
        runtime_front_end):
    streaming = StreamingEmbedder(runtime_front_end, keep=100)
    streaming.reset(origin=1000)
    streaming.push(_speechlike(3.0))
    instant = 1000 + 30000
    got = streaming.window_ending(instant, 5)
    last = max(s for s in streaming.starts if s + WINDOW_SPAN <= instant)
    first_index = streaming.starts.index(last) - 4
    np.testing.assert_array_equal(got, np.stack(streaming.values[first_index:first_index + 5],
                                                axis=1))
    assert streaming.window_ending(1000 + 100, 5) is None  # before any window ended


def test_the_nodes_span_is_the_audio_its_streamed_map_reads(runtime_front_end):
    """The word network must read the span training gave it: the audio the map's
    embeddings read, which ends at the grid's newest window, not at the instant."""
    audio = _speechlike(3.0)
    streaming = StreamingEmbedder(runtime_front_end, keep=100)
    streaming.reset(origin=1000)
    streaming.push(audio)
    get = lambda a, b: audio[a - 1000:b - 1000]  # noqa: E731 - absolute sample indices
    for instant in (1000 + 40000, 1000 + 40000 + 700, 1000 + 40000 + STEP_SAMPLES - 1):
        end = streaming.newest_window_end(instant)
        assert instant - STEP_SAMPLES < end <= instant
        span = span_audio(get, 1000, end, 16)
        assert span.size == samples_for_embeddings(16)
        np.testing.assert_array_equal(span[-50:], audio[end - 1000 - 50:end - 1000])
        offline = runtime_front_end.embed_numpy(span[None].astype(np.float32))[0]
        np.testing.assert_allclose(streaming.window_ending(instant, 16), offline, atol=1e-4,
                                   rtol=0)
    assert streaming.newest_window_end(1000 + WINDOW_SPAN - 1) is None


def test_a_span_older_than_the_stream_starts_with_noise_at_its_own_floor():
    audio = np.full(8000, 300.0)
    span = span_audio(lambda a, b: audio[a:b], 0, 8000, 16)
    assert span.size == samples_for_embeddings(16)
    np.testing.assert_array_equal(span[-8000:], audio)
    assert 0.0 < np.abs(span[:-8000]).mean() < 300.0


def test_runtime_floor_makes_digital_silence_a_quiet_noise_floor(runtime_front_end):
    assert runtime_front_end.mel.config.top_db is None
    assert runtime_front_end.mel.config.power_floor == pytest.approx(
        one_lsb_mel_power(runtime_front_end))
    silence = np.zeros((1, 32000), np.float32)
    lsb_noise = np.random.default_rng(0).standard_normal((1, 32000)).astype(np.float32)
    with torch.inference_mode():
        silent_mel = runtime_front_end.mel(torch.from_numpy(silence))
        noise_mel = runtime_front_end.mel(torch.from_numpy(lsb_noise))
    # digital silence reads as the median level of 1-LSB noise, within a few dB
    assert abs(float(silent_mel.mean() - noise_mel.median())) < 0.3


def test_placement_is_deterministic_and_ends_where_the_detector_fires():
    clip = _speechlike(1.0)
    detector = DetectorConfig()
    first, fired = place_clip(clip.astype(np.float64), 16, detector)
    second, _ = place_clip(clip.astype(np.float64), 16, detector)
    assert fired and first.shape == (samples_for_embeddings(16),)
    np.testing.assert_array_equal(first, second)
    stream = np.concatenate([np.zeros(16000), clip, np.zeros(16000)])
    utterances = UtteranceDetector(detector).push(stream.astype(np.int16))
    assert detection_instant(stream, detector) == decision_instant(utterances[-1], detector)
    augmented = [place_clip(clip.astype(np.float64), 16, detector,
                            np.random.default_rng(s), None) for s in range(3)]
    assert all(a[0].shape == first.shape for a in augmented)


def test_a_filled_decision_ends_where_the_room_going_on_would_end_it():
    """Issue 38's early commit: the instant the node's detector would end the word if the
    rest of the hangover were the room's floor, without changing the detector."""
    rng = np.random.default_rng(3)
    floor = 30.0
    clip = _speechlike(1.0)
    stream = np.concatenate([rng.standard_normal(32000) * floor, clip,
                             rng.standard_normal(16000) * floor])
    stream = np.clip(np.rint(stream), -32768, 32767).astype(np.int16)
    detector = DetectorConfig()
    final = detection_instant(stream, detector)
    speech_end = final - int(detector.hangover_ms / 1000 * 16000)
    held = speech_end + int(0.16 * 16000)  # a 160 ms hangover's instant
    live = UtteranceDetector(detector)
    assert live.push(stream[:held]) == [] and live.active
    instant, fill = filled_decision(live, stream[held - 32000:held])
    assert instant == final and fill.size == instant - held and fill.dtype == np.int16
    assert 0.5 * floor < np.sqrt(np.mean(fill.astype(np.float64) ** 2)) < 2.0 * floor
    assert live.active and live.position == held  # the node's detector goes on untouched
    assert [decision_instant(u, detector) for u in live.push(stream[held:])] == [final]
    assert filled_decision(live, stream[-32000:]) is None  # nothing in progress


def test_a_posterior_model_says_how_sure_each_decision_is(tmp_path, runtime_front_end):
    """The confidence an early commit needs: the top class posterior, averaged over a
    decision's grids after the relaxed offset, and none from a regressor."""
    from traj_cnn.runtime.heads import RELAXED_CLASS, PosteriorHead

    torch.manual_seed(0)
    vocabulary = load_vocabulary()
    classes = [*vocabulary.words, RELAXED_CLASS]
    table = [list(vocabulary.trajectory(w)) for w in vocabulary.words] + [[0.0] * 5]
    head = PosteriorHead((96, 16), classes, table, channels=8, relaxed_offset=1.5).eval()
    normaliser = FeatureNormaliser(np.zeros(96), np.ones(96))
    feature = FeatureConfig(name="speech_embedding", decision_grids=2)
    path = save_checkpoint(tmp_path / "posterior.pt", head, feature, normaliser,
                           vocabulary, front_end=runtime_front_end)
    predictor = TrajectoryPredictor(load_checkpoint(path))
    maps = runtime_front_end.embed_numpy(np.stack([
        _speechlike(samples_for_embeddings(16) / 16000, s).astype(np.float32)
        for s in range(4)]))
    output = predictor.predict_features(maps, grids=2)
    with torch.inference_mode():
        logits = head.logits(torch.from_numpy(maps))
        logits[:, -1] -= 1.5
        posterior = torch.softmax(logits, dim=1).numpy().reshape(2, 2, -1).mean(axis=1)
    assert predictor.has_posterior and output.shape == (2, 5)
    for row in range(2):
        word, value = predictor.confident_word(row)
        assert word == classes[int(np.argmax(posterior[row]))]
        assert value == pytest.approx(float(posterior[row].max()), abs=1e-5)
    np.testing.assert_allclose(output, posterior @ np.array(table), atol=1e-5)
    regressor = save_checkpoint(tmp_path / "regressor.pt", TemporalConvHead(
        (96, 16), channels=8), feature, normaliser, vocabulary, front_end=runtime_front_end)
    plain = TrajectoryPredictor(load_checkpoint(regressor))
    plain.predict_features(maps, grids=2)
    assert not plain.has_posterior and plain.confident_word()[0] is None


def test_a_grid_offset_moves_the_span_by_that_many_samples():
    """Issue 35: decisions scored with the 80 ms grid at several phases."""
    clip = _speechlike(1.0).astype(np.float64)
    detector = DetectorConfig()
    default, _ = place_clip(clip, 16, detector)
    assert np.array_equal(place_clip(clip, 16, detector, grid_offset=640)[0], default)
    earlier, _ = place_clip(clip, 16, detector, grid_offset=960)
    np.testing.assert_array_equal(earlier[320:], default[:-320])  # 20 ms more grid offset
    for bad in (-1, 1280):
        with pytest.raises(TrajCnnError, match="grid_offset"):
            place_clip(clip, 16, detector, grid_offset=bad)


def test_checkpoint_with_the_front_end_round_trips_and_predicts_the_same(
        tmp_path, runtime_front_end):
    torch.manual_seed(0)
    head = TemporalConvHead((96, 16), channels=16, aux_classes=9).eval()
    maps = runtime_front_end.embed_numpy(np.stack([
        _speechlike(samples_for_embeddings(16) / 16000, s).astype(np.float32)
        for s in range(3)]))
    normaliser = FeatureNormaliser.fit(maps)
    feature = FeatureConfig(name="speech_embedding", embedding_frames=16)
    path = save_checkpoint(tmp_path / "model.pt", head, feature, normaliser,
                           load_vocabulary(), {"note": "test"}, front_end=runtime_front_end)
    loaded = load_checkpoint(path)
    assert loaded.feature_config == feature and loaded.front_end is not None
    assert loaded.front_end.mel.config == runtime_front_end.mel.config
    clips = np.stack([_speechlike(1.0, s).astype(np.float64) for s in range(2)])
    before = TrajectoryPredictor(load_checkpoint(path)).predict_waveforms(clips)
    after = TrajectoryPredictor(loaded).predict_waveforms(clips)
    np.testing.assert_array_equal(before, after)
    assert before.shape == (2, 5) and np.all((before >= 0) & (before <= 1))
    single = TrajectoryPredictor(loaded).predict(clips[0].astype(np.int16), 16000)
    np.testing.assert_allclose(single, before[0], atol=1e-5)
    with pytest.raises(TrajCnnError, match="front end"):
        save_checkpoint(tmp_path / "bad.pt", head, feature, normaliser, load_vocabulary())


def test_a_two_grid_checkpoint_decides_on_the_mean_of_both_placements(
        tmp_path, runtime_front_end):
    torch.manual_seed(0)
    head = TemporalConvHead((96, 16), channels=16).eval()
    normaliser = FeatureNormaliser(np.zeros(96), np.ones(96))
    vocabulary = load_vocabulary()
    one = save_checkpoint(tmp_path / "one.pt", head, FeatureConfig(
        name="speech_embedding"), normaliser, vocabulary, front_end=runtime_front_end)
    two = save_checkpoint(tmp_path / "two.pt", head, FeatureConfig(
        name="speech_embedding", decision_grids=2), normaliser, vocabulary,
        front_end=runtime_front_end)
    single, pair = TrajectoryPredictor(load_checkpoint(one)), TrajectoryPredictor(
        load_checkpoint(two))
    assert single.decision_grids == 1 and pair.decision_grids == 2
    clips = np.stack([_speechlike(1.0, s).astype(np.float64) for s in range(3)])
    spans = single.placed_spans(clips, 2)
    assert spans.shape == (6, samples_for_embeddings(16))
    np.testing.assert_array_equal(spans[::2], single.placed_spans(clips))
    rows = single.predict_features(runtime_front_end.embed_numpy(spans))
    np.testing.assert_allclose(pair.predict_waveforms(clips),
                               0.5 * (rows[::2] + rows[1::2]), atol=1e-6)
    np.testing.assert_array_equal(single.predict_waveforms(clips), rows[::2])
    with pytest.raises(TrajCnnError, match="decisions of 2 grids"):
        pair.predict_features(runtime_front_end.embed_numpy(spans[:3]), grids=2)


def test_checkpoint_with_nan_weights_is_refused_at_load(tmp_path, runtime_front_end):
    head = TemporalConvHead((96, 16), channels=8)
    with torch.no_grad():
        head.output.weight[0, 0] = float("nan")
    normaliser = FeatureNormaliser(np.zeros(96), np.ones(96))
    path = save_checkpoint(tmp_path / "nan.pt", head, FeatureConfig(
        name="speech_embedding"), normaliser, load_vocabulary(),
        front_end=runtime_front_end)
    with pytest.raises(TrajCnnError, match="NaN or infinite weights"):
        load_checkpoint(path)


def test_a_vocal_tract_warp_moves_the_spectrum_and_keeps_the_band():
    power = torch.zeros(3, 2, 257)
    power[:, :, 50] = 1.0  # low in the band: a pure scaling there
    power[:, :, 256] = 3.0  # the Nyquist bin stays where it is
    warped = warp_frequencies(power, torch.tensor([1.0, 1.1, 0.9]))
    assert torch.equal(warped[0], power[0])  # factor 1: the spectrum as it was
    assert int(warped[1, 0, :200].argmax()) == 55 and int(warped[2, 0, :200].argmax()) == 45
    assert float(warped[1, 0, 256]) == 3.0 and float(warped[2, 0, 256]) == 3.0
    assert torch.all(warped >= 0) and torch.isfinite(warped).all()


def test_a_warped_embedding_differs_and_factor_one_is_the_plain_one(runtime_front_end):
    audio = _speechlike()[None].astype(np.float32)
    plain = runtime_front_end.embed_numpy(audio)
    np.testing.assert_array_equal(runtime_front_end.embed_numpy(audio, warp=np.ones(1)), plain)
    assert np.abs(runtime_front_end.embed_numpy(audio, warp=np.array([1.1])) - plain).max() > 0.1


def test_mel_config_round_trips():
    config = MelConfig(power_floor=4.5, top_db=None)
    assert MelConfig.from_dict(config.to_dict()) == config
