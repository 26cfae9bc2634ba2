"""The streaming node's utterance detector and ring buffer, on signals with known timing."""

from __future__ import annotations

import numpy as np
import pytest
from traj_cnn.runtime.audio_ring import AudioRingBuffer
from traj_cnn.runtime.utterance_detector import DetectorConfig, UtteranceDetector, centred_window

RATE = 16000


def noisy_stream(bursts, total_s=3.0, noise_dbfs=-60.0, burst_dbfs=-20.0, seed=0):
    rng = np.random.default_rng(seed)
    n = int(total_s * RATE)
    x = rng.normal(0, 10 ** (noise_dbfs / 20) * 32768, n)
    t = np.arange(n) / RATE
    for start_s, dur_s in bursts:
        sel = (t >= start_s) & (t < start_s + dur_s)
        x[sel] += np.sqrt(2) * 10 ** (burst_dbfs / 20) * 32768 * np.sin(2 * np.pi * 440 * t[sel])
    return np.clip(x, -32768, 32767).astype(np.int16)


def run_detector(x, chunk=1600, config=None):
    det = UtteranceDetector(config)
    found = []
    for i in range(0, x.size, chunk):
        found += det.push(x[i:i + chunk])
    return found


def test_one_burst_gives_one_utterance_with_its_timing():
    found = run_detector(noisy_stream([(1.0, 0.4)]))
    assert len(found) == 1
    utt = found[0]
    assert abs(utt.start / RATE - 1.0) < 0.03
    assert abs(utt.end / RATE - 1.4) < 0.03
    assert utt.peak_dbfs > -25


def test_silence_and_steady_noise_give_nothing():
    assert run_detector(noisy_stream([], total_s=5.0)) == []
    assert run_detector(noisy_stream([], total_s=5.0, noise_dbfs=-30.0)) == []


def test_clicks_shorter_than_the_minimum_are_discarded():
    assert run_detector(noisy_stream([(1.0, 0.05)])) == []


def test_long_sound_is_cut_at_the_maximum_length():
    # syllable-like 4 Hz level changes: a long utterance, not steady noise
    x = noisy_stream([(0.5, 2.0)], total_s=3.5).astype(np.float64)
    t = np.arange(x.size) / RATE
    x = np.where((t >= 0.5) & (t < 2.5), x * (0.55 + 0.45 * np.sin(2 * np.pi * 4 * t)), x)
    found = run_detector(x.astype(np.int16))
    assert found and found[0].truncated
    assert (found[0].end - found[0].start) / RATE == pytest.approx(1.0, abs=0.02)


def test_two_words_give_two_utterances():
    found = run_detector(noisy_stream([(0.5, 0.3), (1.6, 0.3)]))
    assert [round(u.start / RATE, 1) for u in found] == [0.5, 1.6]


def test_detection_does_not_depend_on_chunk_size():
    x = noisy_stream([(1.0, 0.4), (2.0, 0.3)])
    a = [(u.start, u.end) for u in run_detector(x, chunk=1600)]
    b = [(u.start, u.end) for u in run_detector(x, chunk=333)]
    assert a == b


def test_ring_buffer_returns_by_absolute_index_and_refuses_what_it_lost():
    ring = AudioRingBuffer(1000)
    data = np.arange(2500, dtype=np.int16)
    for i in range(0, 2500, 300):
        ring.append(data[i:i + 300])
    assert ring.start == 1500 and ring.end == 2500
    np.testing.assert_array_equal(ring.get(1800, 2300), data[1800:2300])
    np.testing.assert_array_equal(ring.latest(10), data[-10:])
    with pytest.raises(IndexError):
        ring.get(1000, 1200)
    ring.append(np.arange(5000, dtype=np.int16))
    np.testing.assert_array_equal(ring.latest(1000), np.arange(4000, 5000, dtype=np.int16))


def test_centred_window_centres_the_word_and_fills_the_future_with_background():
    x = noisy_stream([(1.0, 0.3)])
    ring = AudioRingBuffer(2 * RATE)
    det = UtteranceDetector(DetectorConfig())
    for i in range(0, x.size, 1600):
        ring.append(x[i:i + 1600])
        found = det.push(x[i:i + 1600])
        if found:
            utt = found[0]
            bg = ring.get(utt.start - 1600, utt.start - 800)
            win, last = centred_window(ring.get, utt, ring.end, ring.start, RATE, bg)
            break
    assert win.shape == (RATE,) and win.dtype == np.int16
    level = np.abs(win.astype(float))
    centre = np.argmax(np.convolve(level, np.ones(800) / 800, mode="same"))
    assert abs(centre - RATE // 2) < 0.08 * RATE
    assert last <= ring.end


def test_steady_full_scale_noise_triggers_no_utterance():
    """Issue 15, finding 8: steady full-scale noise gave 3 decisions in 3 s."""
    import numpy as np
    from traj_cnn.runtime.utterance_detector import UtteranceDetector

    rng = np.random.default_rng(0)
    silence = (rng.standard_normal(16000) * 30).astype(np.int16)
    noise = np.clip(rng.standard_normal(16000 * 5) * 12000, -32768, 32767).astype(np.int16)
    det = UtteranceDetector()
    found = []
    for block in np.array_split(np.concatenate([silence, noise]), 60):
        found += det.push(block)
    assert found == []
    # ... and a word-like burst above that noise is still heard
    word = np.concatenate([np.zeros(1), np.sin(np.arange(6400) / 3) * 32000]) * \
        np.hanning(6401)
    loud = np.clip(rng.standard_normal(16000) * 1200, -32768, 32767)
    det = UtteranceDetector()
    found = []
    mix = np.clip(np.concatenate([loud, loud[:6401] + word, loud, loud]), -32768,
                  32767).astype(np.int16)
    for block in np.array_split(mix, 40):
        found += det.push(block)
    assert len(found) == 1


def test_a_fork_answers_what_audio_to_come_would_do_and_leaves_the_detector_alone():
    """The node's early commit asks a fork where the utterance would end."""
    x = noisy_stream([(1.0, 0.4)])
    det = UtteranceDetector()
    cut = int(1.55 * RATE)  # 150 ms into the 250 ms hangover: still active
    assert det.push(x[:cut]) == [] and det.active and det.position == cut
    start = det.active_start
    twin = det.fork()
    ended = twin.push(x[cut:])
    assert [(u.start, u.end) for u in ended] == [
        (u.start, u.end) for u in run_detector(x, chunk=x.size)]
    assert ended[0].start == start
    assert det.active and det.active_start == start and det.position == cut
    assert [(u.start, u.end) for u in det.push(x[cut:])] == [(u.start, u.end) for u in ended]
