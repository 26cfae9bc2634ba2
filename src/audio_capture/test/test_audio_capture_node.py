"""audio_capture_node as a process, replaying WAV files, heard over DDS."""

from __future__ import annotations

import wave
from pathlib import Path

import numpy as np
import scipy.io.wavfile
import yaml
from audio_capture.audio_capture_node import PARAMETERS
from scipy.signal import resample_poly


def write_wav(path, frames: np.ndarray, rate: int) -> None:
    with wave.open(str(path), "wb") as w:
        w.setnchannels(frames.shape[1])
        w.setsampwidth(2)
        w.setframerate(rate)
        w.writeframes(frames.astype("<i2").tobytes())


def samples_of(chunks) -> np.ndarray:
    return np.concatenate([np.asarray(m.samples, dtype=np.int16) for _, m in chunks])


def test_fast_replay_publishes_the_file_resampled_with_contiguous_seq(
        tmp_path, start_node, listener):
    rng = np.random.default_rng(5)
    stereo = (rng.standard_normal((int(44100 * 1.5), 2)) * 4000).astype(np.int16)
    write_wav(tmp_path / "speech.wav", stereo, 44100)
    chunks = listener.subscribe_chunks()
    node = start_node({"source": "file", "file": tmp_path / "speech.wav", "realtime": False,
                       "wait_for_subscribers": 1})
    assert listener.spin_until(lambda: node.proc.poll() is not None and len(chunks) >= 15, 30)
    assert node.proc.returncode == 0, node.output()
    listener.spin_until(lambda: False, 0.3)  # nothing may follow
    assert [m.seq for _, m in chunks] == list(range(15)), node.output()
    expected = np.floor(resample_poly(stereo.mean(axis=1) / 32768.0, 160, 441) * 32768.0)
    published = samples_of(chunks)
    assert np.array_equal(published[:24000], expected.astype(np.int16))
    assert not published[24000:].any()  # the last chunk is padded with silence
    stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for _, m in chunks]
    assert set(np.diff(stamps).tolist()) <= {100_000_000, 100_000_001, 99_999_999}
    assert "replay finished: 15 chunks published" in node.output()


def test_a_file_replay_waits_for_the_named_node_not_any_subscriber(
        tmp_path, start_node, listener):
    """`speech-hand launch --source file` names traj_cnn: a monitor already on the topic
    must not start the replay before the model's own subscription is there."""
    import rclpy
    from hand_msgs.msg import AudioChunk
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    rng = np.random.default_rng(9)
    write_wav(tmp_path / "speech.wav", (rng.standard_normal((16000, 1)) * 3000), 16000)
    chunks = listener.subscribe_chunks()  # the monitor
    node = start_node({"source": "file", "file": tmp_path / "speech.wav", "realtime": False,
                       "wait_for_subscribers": 1, "wait_for_node": "traj_cnn"})
    assert listener.spin_until(
        lambda: listener.publishers("/audio/chunks") > 0
        and "waits for traj_cnn" in node.output(), 30), node.output()
    listener.spin_until(lambda: bool(chunks), 2.0)  # matched with the monitor by now
    assert not chunks and node.proc.poll() is None, node.output()
    model = []
    traj_cnn = rclpy.create_node("traj_cnn", context=listener.context)
    traj_cnn.create_subscription(AudioChunk, "/audio/chunks", model.append,
                                 QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE))
    listener.executor.add_node(traj_cnn)
    try:
        assert listener.spin_until(lambda: node.proc.poll() is not None and len(model) >= 10,
                                   30), node.output()
        assert node.proc.returncode == 0, node.output()
        assert [m.seq for m in model] == list(range(10))  # nothing spoken into the void
    finally:
        listener.executor.remove_node(traj_cnn)
        traj_cnn.destroy_node()


def test_realtime_replay_is_paced_and_its_clipping_is_counted_on_diagnostics(
        tmp_path, start_node, listener):
    hot = np.zeros(32000, dtype=np.float32)  # 2 s
    hot[1000:1300] = 1.5  # 300 samples beyond full scale
    hot[5000:5100] = -3.0  # and 100 below, all within the first 0.4 s
    scipy.io.wavfile.write(tmp_path / "hot.wav", 16000, hot)
    diagnostics = listener.subscribe_diagnostics()
    chunks = listener.subscribe_chunks()
    node = start_node({"source": "file", "file": tmp_path / "hot.wav",
                       "wait_for_subscribers": 1, "diagnostics_period_s": 0.2})
    assert listener.spin_until(lambda: len(chunks) >= 20, 30), node.output()
    span_s = chunks[-1][0] - chunks[0][0]
    # 20 chunks of 100 ms: the last arrives ~1.9 s after the first.
    assert 1.5 <= span_s <= 4.0, f"first to last chunk took {span_s:.2f} s"

    values = [{kv.key: kv.value for kv in d.status[0].values} for d in diagnostics]
    latest = values[-1]
    assert int(latest["chunks_published"]) >= 10 and latest["clipped_samples"] == "400"
    assert latest["dropped_chunks"] == "0" and latest["source"] == "file"
    assert any(d.status[0].level == b"\x01" for d in diagnostics)  # WARN when clipping grew
    assert diagnostics[-1].status[0].level == b"\x00"  # and OK again once it stopped
    assert node.wait(10) == 0, node.output()
    # Logged too, once: the later clipping falls inside the 5 s rate limit.
    assert node.output().count("audio trouble: clipped_samples = ") == 1, node.output()


def test_a_bad_parameter_exits_2_with_one_line_saying_what_to_change(tmp_path, start_node):
    node = start_node({"source": "radio"})
    missing = start_node({"source": "file", "file": tmp_path / "nope.wav"})
    assert node.wait(30) == 2
    assert "source 'radio' is unknown; use mic or file" in node.output()
    assert "Traceback" not in node.output()
    assert missing.wait(30) == 2
    assert "nope.wav' does not exist; set file:=" in missing.output()


def test_config_file_lists_every_parameter_with_its_default():
    path = Path(__file__).resolve().parents[1] / "config" / "audio_capture.yaml"
    params = yaml.safe_load(path.read_text())["audio_capture"]["ros__parameters"]
    assert params == {name: default for name, (default, _) in PARAMETERS.items()}
