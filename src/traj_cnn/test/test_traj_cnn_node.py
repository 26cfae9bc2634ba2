"""traj_cnn_node as a process over real DDS, fed synthesized speech chunk by chunk.

The words are said by a synthetic voice held out of the default model's training (see
data/MODEL_CARD.md): every vocabulary word, fed as 100 ms AudioChunks in real time with
a quiet noise floor between.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from hand_msgs.msg import AudioChunk, UtteranceEvent  # noqa: E402
from node_common.testing import start_node as start_process  # noqa: E402
from node_common.testing import stop_node  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from std_msgs.msg import Float32MultiArray  # noqa: E402
from traj_cnn.datasets.synth import (  # noqa: E402
    Speaker,
    TtsRequest,
    missing_engine_binaries,
    synthesize_tts,
    trim_silence,  # noqa: E402
)
from traj_cnn.runtime.checkpoint import default_model_path  # noqa: E402
from traj_cnn.runtime.vocabulary import load_vocabulary  # noqa: E402

os.environ.setdefault("ROS_DOMAIN_ID", str(random.randint(1, 100)))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

# A voice no training clip came from (its whole voice family is held out), saying every
# vocabulary word; the last one moves fingers, so its nearest word is itself (the
# relaxed words "five" and "off" share one gesture).
TEST_VOICE = Speaker("flite", "rms", "t0", "rms")
KNOWN_WORDS = ("off", "five", "one", "two", "three", "four", "on", "zero")
UNKNOWN_WORD = "banana"
RATE = 16000
AUDIO_QOS = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
MODEL = os.environ.get("SPEECH_HAND_TEST_MODEL", "")


def say(word: str, tmp: Path) -> np.ndarray:
    from scipy.signal import resample_poly

    (raw, rate), = synthesize_tts(TEST_VOICE, [TtsRequest(word, 1.0, None, 1.0)], tmp)
    if rate != RATE:
        raw = resample_poly(raw, RATE, rate)
    audio = trim_silence(raw, RATE)
    return audio / np.max(np.abs(audio)) * 10 ** (-6 / 20)


def with_noise(x: np.ndarray, rng) -> np.ndarray:
    y = x + rng.normal(0, 10 ** (-60 / 20), x.size)
    return np.clip(np.round(y * 32767), -32768, 32767).astype(np.int16)


@pytest.fixture(scope="module")
def words(tmp_path_factory):
    if missing_engine_binaries(["flite"]):
        pytest.skip("flite is not installed; run 'make setup'")
    if not MODEL and not default_model_path().is_file():
        pytest.fail(f"no default model at {default_model_path()}; see data/MODEL_CARD.md")
    tmp = tmp_path_factory.mktemp("words")
    return {w: say(w, tmp) for w in (*set(KNOWN_WORDS), UNKNOWN_WORD)}


class Feeder:
    """Publishes chunks like audio_capture and records what traj_cnn says."""

    def __init__(self):
        rclpy.init()
        self.node = rclpy.create_node("traj_cnn_feeder")
        self.pub = self.node.create_publisher(AudioChunk, "/audio/chunks", AUDIO_QOS)
        self.trajs, self.events, self.diag = [], [], {}
        self.node.create_subscription(Float32MultiArray, "/hand/trajectory",
                                      lambda m: self.trajs.append((time.time(), m)), 10)
        self.node.create_subscription(UtteranceEvent, "/traj_cnn/utterance",
                                      lambda m: self.events.append(m), 10)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._diag, 10)
        self.seq = 0

    def _diag(self, msg):
        for s in msg.status:
            if s.name == "traj_cnn":
                self.diag = {kv.key: kv.value for kv in s.values}
                self.level = s.level

    def chunk(self, samples, rate=RATE, channels=1, seq=None, age_s=0.0) -> AudioChunk:
        msg = AudioChunk()
        # like a microphone: the chunk's first sample was captured one chunk ago (and
        # ``age_s`` earlier: a chunk that waited in a stalled subscriber's queue)
        duration_ns = int(1e9 * (len(samples) // max(1, channels)) / max(1, rate))
        now_ns = self.node.get_clock().now().nanoseconds - duration_ns - int(age_s * 1e9)
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(now_ns, 1_000_000_000)
        msg.seq = self.seq if seq is None else seq
        msg.sample_rate = rate
        msg.channels = channels
        msg.samples = np.asarray(samples, dtype=np.int16)
        return msg

    def stream(self, samples: np.ndarray, rate=RATE, realtime=True, age_s=0.0, chunk_s=0.1):
        """Publish ``samples`` as ``chunk_s`` chunks, paced like a microphone."""
        n = int(round(rate * chunk_s))
        start = time.monotonic()
        for k, i in enumerate(range(0, samples.size, n)):
            self.pub.publish(self.chunk(samples[i:i + n], rate, age_s=age_s))
            self.seq += 1
            if realtime:
                while time.monotonic() < start + (k + 1) * chunk_s:
                    rclpy.spin_once(self.node, timeout_sec=0.01)
        self.spin(0.05)

    def spin(self, seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            rclpy.spin_once(self.node, timeout_sec=0.01)

    def spin_until(self, predicate, timeout_s) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end and not predicate():
            rclpy.spin_once(self.node, timeout_sec=0.02)
        return predicate()

    def close(self):
        self.node.destroy_node()
        rclpy.shutdown()


@pytest.fixture
def node_and_feeder():
    # speaker_gate disabled: the test must not depend on a profile in the home folder
    proc = start_node("diagnostics_period_s:=0.3", "speaker_gate:=disabled")
    feeder = Feeder()
    deadline = time.monotonic() + 60
    while feeder.node.count_subscribers("/audio/chunks") < 1 and time.monotonic() < deadline:
        feeder.spin(0.1)
        assert proc.poll() is None, proc.stdout.read().decode()
    assert feeder.node.count_subscribers("/audio/chunks") >= 1, "traj_cnn never subscribed"
    feeder.spin(0.5)
    yield proc, feeder
    feeder.close()
    proc.output = stop_node(proc)


def quiet(seconds, rng):
    return with_noise(np.zeros(int(seconds * RATE)), rng)


def test_one_trajectory_per_utterance_near_its_gesture_and_none_in_silence(
        node_and_feeder, words):
    _, feeder = node_and_feeder
    rng = np.random.default_rng(1)
    vocab = load_vocabulary()
    feeder.stream(quiet(2.0, rng))
    assert feeder.trajs == [], "silence published a trajectory"
    for word in KNOWN_WORDS:
        before = len(feeder.trajs)
        feeder.stream(np.concatenate([with_noise(words[word], rng), quiet(1.5, rng)]))
        feeder.spin_until(lambda: len(feeder.trajs) > before, 10)  # noqa: B023
        feeder.spin(0.3)
        got = feeder.trajs[before:]
        assert len(got) == 1, f"'{word}' gave {len(got)} trajectories"
        data = np.array(got[0][1].data)
        assert np.all((data >= 0) & (data <= 1)) and np.all(np.isfinite(data))
        assert np.max(np.abs(data - vocab.trajectory(word))) < 0.25, (word, data)
        assert got[0][1].layout.dim[0].label.startswith("finger:thumb,index")
    event = feeder.events[-1]
    assert event.nearest_word == KNOWN_WORDS[-1]
    assert event.inference_ms > 0 and event.latency_ms > 0


def test_unknown_word_relaxes_the_hand_or_publishes_nothing(node_and_feeder, words):
    _, feeder = node_and_feeder
    rng = np.random.default_rng(2)
    feeder.stream(np.concatenate([quiet(1.0, rng), with_noise(words[UNKNOWN_WORD], rng),
                                  quiet(1.5, rng)]))
    for _, msg in feeder.trajs:
        assert max(msg.data) <= 0.5, f"unknown word moved a finger: {list(msg.data)}"


def test_bad_chunks_are_rejected_counted_and_the_node_keeps_working(node_and_feeder, words):
    proc, feeder = node_and_feeder
    rng = np.random.default_rng(3)
    feeder.stream(quiet(0.5, rng))
    pub = feeder.pub
    pub.publish(feeder.chunk([], seq=feeder.seq))                       # empty
    pub.publish(feeder.chunk([1, 2, 3], channels=2, seq=feeder.seq))    # not whole frames
    pub.publish(feeder.chunk(np.zeros(5 * RATE), seq=feeder.seq))       # 5 s: oversized
    msg = feeder.chunk(np.zeros(1600))
    msg.sample_rate = 0
    pub.publish(msg)                                                    # no rate
    feeder.seq += 7                                                     # a gap in seq
    feeder.spin(0.2)
    feeder.stream(quiet(0.5, rng))
    # 48 kHz stereo chunks are resampled and mixed down (on_wrong_rate: resample)
    stereo = np.repeat(quiet(0.3, rng), 6)
    for i in range(0, stereo.size, 9600):
        pub.publish(feeder.chunk(stereo[i:i + 9600], rate=48000, channels=2))
        feeder.seq += 1
    feeder.spin(0.1)
    before = len(feeder.trajs)
    feeder.stream(np.concatenate([with_noise(words["zero"], rng), quiet(1.5, rng)]))
    assert feeder.spin_until(lambda: len(feeder.trajs) == before + 1, 10), \
        "the node stopped answering after bad input"
    assert feeder.spin_until(lambda: int(feeder.diag.get("resampled", 0)) >= 3
                             and feeder.diag.get("decisions") not in (None, "0"), 10)
    d = feeder.diag
    assert d["rejected_empty"] == "2" and d["rejected_malformed"] == "1"
    assert d["rejected_oversized"] == "1" and d["seq_gaps"] == "1"
    assert int(d["resampled"]) >= 3
    assert float(d["latency_ms.p95"]) > 0
    assert proc.poll() is None


def test_wrong_rate_is_rejected_when_configured(words, tmp_path):
    params = tmp_path / "p.yaml"
    params.write_text("traj_cnn:\n  ros__parameters:\n    on_wrong_rate: reject\n"
                      "    speaker_gate: disabled\n"
                      "    diagnostics_period_s: 0.3\n"
                      + (f"    model_path: {MODEL}\n" if MODEL else ""))
    proc = subprocess.Popen([sys.executable, "-m", "traj_cnn.traj_cnn_node", "--ros-args",
                             "--params-file", str(params)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            start_new_session=True)
    feeder = Feeder()
    try:
        deadline = time.monotonic() + 60
        while feeder.node.count_subscribers("/audio/chunks") < 1 and time.monotonic() < deadline:
            feeder.spin(0.1)
        rng = np.random.default_rng(4)
        loud = np.repeat(with_noise(words["zero"], rng), 3)  # 48 kHz
        for i in range(0, loud.size, 4800):
            feeder.pub.publish(feeder.chunk(loud[i:i + 4800], rate=48000))
            feeder.seq += 1
            feeder.spin(0.02)
        assert feeder.spin_until(lambda: int(feeder.diag.get("rejected_rate", 0)) >= 5, 10)
        assert feeder.trajs == []
    finally:
        feeder.close()
        os.killpg(proc.pid, signal.SIGINT)
        proc.wait(timeout=10)
    assert "the model needs 16000 Hz" in proc.stdout.read().decode()


def test_a_corrupt_model_file_is_a_clear_fatal_error(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    result = subprocess.run([sys.executable, "-m", "traj_cnn.traj_cnn_node", "--ros-args",
                             "-p", f"model_path:={bad}"], capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 2
    out = result.stdout + result.stderr
    assert "FATAL" in out and str(bad) in out and "Traceback" not in out


OTHER_VOICE = Speaker("espeak", "en-gb", "m3", "espeak-m3")


@pytest.fixture(scope="module")
def voice_profile(tmp_path_factory, words):
    pytest.importorskip("resemblyzer")
    from traj_cnn.speaker.speaker_gate import SpeakerEncoder, VoiceProfile

    tmp = tmp_path_factory.mktemp("profile")
    enroll = [say(w, tmp) for w in ("three", "four", "hello", "water", "five")]
    encoder = SpeakerEncoder()
    profile = VoiceProfile.enroll(encoder, [with_noise(x, np.random.default_rng(9))
                                            for x in enroll])
    return profile.save(tmp / "voice_profile.json")


def start_node(*params):
    """traj_cnn_node with these ``name:=value`` parameters (and SPEECH_HAND_TEST_MODEL's model)."""
    return start_process("traj_cnn.traj_cnn_node", *params,
                         *([f"model_path:={MODEL}"] if MODEL else []))


def test_speaker_gate_lets_only_the_enrolled_voice_move_the_hand(words, voice_profile, tmp_path):
    from scipy.signal import resample_poly

    (raw, rate), = synthesize_tts(OTHER_VOICE, [TtsRequest("zero", 1.0, None, 1.0)], tmp_path)
    other = trim_silence(resample_poly(raw, RATE, rate) if rate != RATE else raw, RATE)
    other = other / np.max(np.abs(other)) * 10 ** (-6 / 20)
    proc = start_node("speaker_gate:=enabled", f"speaker_profile:={voice_profile}",
                      "diagnostics_period_s:=0.3")
    feeder = Feeder()
    try:
        deadline = time.monotonic() + 90
        while feeder.node.count_subscribers("/audio/chunks") < 1 and time.monotonic() < deadline:
            feeder.spin(0.1)
            assert proc.poll() is None, proc.stdout.read().decode()
        feeder.spin(0.5)
        rng = np.random.default_rng(5)
        feeder.stream(np.concatenate([quiet(0.5, rng), with_noise(other, rng), quiet(1.5, rng)]))
        assert feeder.spin_until(lambda: feeder.events, 10)
        assert feeder.trajs == [], "another voice moved the hand"
        assert feeder.events[-1].decision == "speaker_rejected_ignored"
        rejected = feeder.events[-1]
        feeder.stream(np.concatenate([with_noise(words["zero"], rng), quiet(1.5, rng)]))
        assert feeder.spin_until(lambda: len(feeder.trajs) == 1, 10), \
            [e.decision for e in feeder.events]
        accepted = feeder.events[-1]
        assert accepted.speaker_score > rejected.speaker_score  # raw cosines
        assert accepted.speaker_score_normalised > rejected.speaker_score_normalised
        assert 0 < rejected.speaker_score < 1 and np.isfinite(rejected.speaker_score_normalised)
        assert feeder.spin_until(lambda: feeder.diag.get("speaker_accepted") == "1", 10)
        assert feeder.diag["speaker_gate"] == "on"
        assert feeder.diag["speaker_rejected"] == "1" and feeder.diag["speaker_accepted"] == "1"
        assert float(feeder.diag["speaker_gate_ms.p50"]) > 0
    finally:
        feeder.close()
        os.killpg(proc.pid, signal.SIGINT)
        proc.wait(timeout=10)
    log = proc.stdout.read().decode(errors="replace")
    # issue 15, finding 6: the gate announces itself loudly, with the profile
    assert "SPEAKER GATE ON (enabled)" in log and str(voice_profile) in log, log


def test_gate_on_without_a_profile_is_a_clear_error_not_a_silent_pass(tmp_path):
    missing = tmp_path / "nobody.json"
    proc = start_node("speaker_gate:=enabled", f"speaker_profile:={missing}")
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 2
    assert "speech-hand enroll" in out.decode()


def test_format_1_voice_profile_still_gates_and_the_node_says_to_re_enroll(voice_profile,
                                                                           tmp_path):
    import json

    data = json.loads(Path(voice_profile).read_text())
    old = {key: data[key] for key in ("format", "encoder_name", "encoder_version",
                                      "n_utterances", "created", "source", "embedding")}
    old.update(format_version=1, threshold=0.791)  # as written before normalisation
    path = tmp_path / "old_profile.json"
    path.write_text(json.dumps(old))
    proc = start_node("speaker_gate:=enabled", f"speaker_profile:={path}",
                      "diagnostics_period_s:=0.3")
    feeder = Feeder()
    try:
        deadline = time.monotonic() + 90
        while feeder.diag.get("speaker_gate") != "on" and time.monotonic() < deadline:
            feeder.spin(0.1)
            assert proc.poll() is None, proc.stdout.read().decode()
        assert feeder.diag.get("speaker_gate") == "on"
    finally:
        feeder.close()
        os.killpg(proc.pid, signal.SIGINT)
        out, _ = proc.communicate(timeout=20)
    log = out.decode()
    assert "is format 1" in log and "0.791 does not apply" in log, log
    assert "speech-hand enroll --overwrite" in log


# --- issue 15: hardening ----------------------------------------------------------------

def started(*params):
    """traj_cnn with the speaker gate off (no home-folder dependence) and a feeder."""
    proc = start_node("diagnostics_period_s:=0.3", "speaker_gate:=disabled", *params)
    feeder = Feeder()
    ok = feeder.spin_until(lambda: feeder.node.count_subscribers("/audio/chunks") >= 1
                           or proc.poll() is not None, 90)
    assert ok and proc.poll() is None, "traj_cnn never subscribed"
    return proc, feeder


def finish(proc, feeder) -> str:
    feeder.close()
    return stop_node(proc)


def test_absurd_sample_rates_are_rejected_once_each_and_the_node_lives(words):
    """Finding 1 (2^31 Hz was a MemoryError exit) and 8 (a rejection was also a seq gap)."""
    proc, feeder = started()
    try:
        rng = np.random.default_rng(5)
        feeder.stream(quiet(0.5, rng))
        for rate in (2147483647, 2 ** 31, 96001, 4000, 4294967295):
            msg = feeder.chunk(np.zeros(1600))
            msg.sample_rate = rate
            feeder.pub.publish(msg)
            feeder.seq += 1
        t0 = time.monotonic()
        assert feeder.spin_until(lambda: feeder.diag.get("rejected_rate") == "5", 20), \
            feeder.diag
        assert time.monotonic() - t0 < 10
        before = len(feeder.trajs)
        feeder.stream(np.concatenate([with_noise(words["zero"], rng), quiet(1.5, rng)]))
        assert feeder.spin_until(lambda: len(feeder.trajs) == before + 1, 15), \
            "the node stopped answering after the absurd rates"
        assert feeder.diag["seq_gaps"] == "0", "a rejected chunk was counted twice"
        assert proc.poll() is None
    finally:
        log = finish(proc, feeder)
    assert "is not supported" in log and "Traceback" not in log, log


def test_each_kind_of_rejection_is_logged_and_the_warning_clears(words):
    """Finding 8: one shared throttle hid different rejections; WARN never cleared."""
    proc, feeder = started("diagnostics_warn_hold_s:=1.5")
    try:
        rng = np.random.default_rng(6)
        feeder.stream(quiet(0.3, rng))
        feeder.pub.publish(feeder.chunk([], seq=feeder.seq))
        feeder.pub.publish(feeder.chunk([1, 2, 3], channels=2, seq=feeder.seq))
        assert feeder.spin_until(lambda: getattr(feeder, "level", None) == b"\x01"
                                 or getattr(feeder, "level", None) == 1, 10)
        feeder.stream(quiet(0.3, rng))
        assert feeder.spin_until(lambda: feeder.level in (b"\x00", 0), 15), \
            "the diagnostics WARN did not clear after a quiet period"
        assert feeder.diag["rejected_empty"] == "1"
    finally:
        log = finish(proc, feeder)
    assert "has no samples" in log and "not a multiple of 2 channels" in log, log


@pytest.mark.parametrize("setting", ["on_uncertain:=explode", "on_wrong_rate:=rejct",
                                     "max_distance:=-1.0", "diagnostics_period_s:=0.0",
                                     "mode:=bogus", "vad_end_db:=30.0",
                                     "max_decision_age_s:=0.2", "early_commit_ms:=300.0"])
def test_a_bad_start_value_is_one_fatal_line_and_exit_2(setting):
    proc = start_node(setting)
    try:
        rc = proc.wait(timeout=90)
    finally:
        out = proc.stdout.read().decode(errors="replace")
    assert rc == 2, out
    assert "Traceback" not in out, out
    fatal = [line for line in out.splitlines() if "FATAL" in line]
    assert len(fatal) == 1 and setting.split(":=")[0] in fatal[0], out


def test_a_checkpoint_with_nan_weights_is_refused_at_load(tmp_path):
    import torch
    from traj_cnn.runtime.checkpoint import load_checkpoint, save_checkpoint

    ck = load_checkpoint(MODEL or default_model_path())
    with torch.no_grad():
        next(ck.model.parameters()).view(-1)[0] = float("nan")
    bad = save_checkpoint(tmp_path / "nan.pt", ck.model, ck.feature_config, ck.normaliser,
                          ck.vocabulary, ck.metrics, front_end=ck.front_end,
                          word_network_sha256=ck.word_network_sha256)
    result = subprocess.run([sys.executable, "-m", "traj_cnn.traj_cnn_node", "--ros-args",
                             "-p", f"model_path:={bad}", "-p", "speaker_gate:=disabled"],
                            capture_output=True, text=True, timeout=90)
    out = result.stdout + result.stderr
    assert result.returncode == 2 and "NaN or infinite weights" in out, out
    assert "Traceback" not in out


def test_run_time_sets_are_validated_and_max_distance_acts_live(words):
    """Finding 2: max_distance -1/NaN and mode 'bogus' were accepted and ignored."""
    from node_common.testing import set_remote
    from rclpy.parameter_client import AsyncParameterClient

    proc, feeder = started()
    try:
        client = AsyncParameterClient(feeder.node, "traj_cnn")
        assert client.wait_for_services(30)
        for name, value in (("max_distance", -1.0), ("max_distance", float("nan")),
                            ("mode", "bogus"), ("on_uncertain", "explode"),
                            ("vad_end_db", 30.0), ("model_path", "/tmp/x.pt"),
                            ("early_commit_ms", 250.0)):  # not below vad_hangover_ms
            result = set_remote(feeder.node, client, name, value)
            assert not result.successful and result.reason, (name, value)
        assert set_remote(feeder.node, client, "max_distance", 0.0).successful
        rng = np.random.default_rng(7)
        before = len(feeder.trajs)
        feeder.stream(np.concatenate([quiet(0.5, rng), with_noise(words["zero"], rng),
                                      quiet(1.5, rng)]))
        assert feeder.spin_until(lambda: len(feeder.trajs) > before, 15)
        # nothing is within distance 0 of a gesture: uncertain, relaxed
        assert list(feeder.trajs[-1][1].data) == [0.0] * 5
        assert feeder.events[-1].decision != "command"
    finally:
        log = finish(proc, feeder)
    assert "parameters set: max_distance=0.0" in log


@pytest.fixture
def ros_context():
    rclpy.init()
    yield
    rclpy.shutdown()


def test_parameter_fuzz_at_start_every_bad_value_is_one_sentence(ros_context):
    from node_common.parameters import ParameterError
    from node_common.testing import cases
    from rclpy.parameter import Parameter
    from traj_cnn.errors import TrajCnnError
    from traj_cnn.traj_cnn_node import PARAMETERS, TrajCnnNode

    for name, label, value, must_refuse in cases(PARAMETERS):
        overrides = [Parameter("speaker_gate", value="disabled")] if name != "speaker_gate" \
            else []
        try:
            node = TrajCnnNode(parameter_overrides=[*overrides, Parameter(name, value=value)])
        except ParameterError as err:
            assert name in str(err) and "\n" not in str(err), (name, label, str(err))
            continue
        except TrajCnnError as err:  # legal value, impossible file or combination
            assert not must_refuse and "\n" not in str(err), (name, label, value)
            continue
        assert not must_refuse, f"{name} accepted {label} value {value!r} at start"
        node.destroy_node()


def test_parameter_fuzz_at_run_time_refused_or_applied_and_alive(words):
    from node_common.testing import fuzz_run_time
    from rclpy.parameter_client import AsyncParameterClient
    from traj_cnn.traj_cnn_node import PARAMETERS

    proc, feeder = started()
    try:
        client = AsyncParameterClient(feeder.node, "traj_cnn")
        assert client.wait_for_services(30)
        assert fuzz_run_time(feeder.node, client, PARAMETERS) == []
        rng = np.random.default_rng(8)
        before = len(feeder.trajs)
        feeder.stream(np.concatenate([quiet(0.5, rng), with_noise(words["zero"], rng),
                                      quiet(1.5, rng)]))
        assert feeder.spin_until(lambda: len(feeder.trajs) > before, 15), "node stopped"
        assert proc.poll() is None
    finally:
        log = finish(proc, feeder)
    assert "Traceback" not in log


def _gated_model(tmp_path, fires: bool) -> Path:
    """The shipped model with a word gate for "two" that fires on everything (or on
    nothing): it tests the node's wiring of the gate, not a gate's accuracy. (A gate
    for a known word keeps the posterior head's classes those of the vocabulary.)"""
    from traj_cnn.runtime.checkpoint import load_checkpoint, save_checkpoint
    from traj_cnn.runtime.word_gate import (
        GATE_FEATURE_DIM,
        WordGate,
        file_sha256,
        find_word_network,
    )

    ck = load_checkpoint(MODEL or default_model_path())
    gate = WordGate("two", ck.vocabulary.trajectory("two").tolist(),
                    np.zeros(GATE_FEATURE_DIM), np.ones(GATE_FEATURE_DIM),
                    np.zeros(GATE_FEATURE_DIM), 1.0 if fires else -1.0, 0.0)
    return save_checkpoint(tmp_path / "gated.pt", ck.model, ck.feature_config, ck.normaliser,
                           ck.vocabulary, ck.metrics, front_end=ck.front_end,
                           word_gates=[gate],
                           word_network_sha256=file_sha256(find_word_network()))


def _say_zero_to(model: Path, words, seed: int, check) -> str:
    """Start a node on ``model``, say "zero" once, run ``check(feeder, first trajectory)``
    and return the node's output."""
    proc = start_process("traj_cnn.traj_cnn_node", f"model_path:={model}",
                         "speaker_gate:=disabled", "diagnostics_period_s:=0.3")
    feeder = Feeder()
    try:
        assert feeder.spin_until(lambda: feeder.node.count_subscribers("/audio/chunks") >= 1,
                                 90), "traj_cnn never subscribed"
        rng = np.random.default_rng(seed)
        feeder.stream(np.concatenate([quiet(1.0, rng), with_noise(words["zero"], rng),
                                      quiet(1.5, rng)]))
        assert feeder.spin_until(lambda: len(feeder.trajs) >= 1, 30), "no trajectory"
        check(feeder, np.array(feeder.trajs[0][1].data))
    finally:
        feeder.close()
        output = stop_node(proc)
    return output


def test_a_word_gate_that_fires_gives_its_trajectory_and_is_counted(words, tmp_path):
    """Where a model's word gate fires the node publishes the gate's trajectory (here
    "two"'s for "zero", which the head alone closes fully), counts it on /diagnostics and
    names the gate at start."""
    from traj_cnn.runtime.vocabulary import load_vocabulary

    two = load_vocabulary().trajectory("two")

    def check(feeder: Feeder, data: np.ndarray) -> None:
        assert np.allclose(data, two), data
        assert feeder.spin_until(lambda: feeder.diag.get("word_gate_fired", "0") != "0", 30)
        assert feeder.events[-1].nearest_word == "two"

    output = _say_zero_to(_gated_model(tmp_path, fires=True), words, 11, check)
    assert "word gates for two" in output and "word gate 'two' fired" in output, output


def test_a_head_that_reads_the_word_network_gets_the_audio_span_each_decision(words, tmp_path):
    """Issue 35: a posterior head on the map and the word network's embedding. Its
    logits here always name "one", so each word gives "one"'s gesture: what is tested is
    that the node hands the word network each decision's audio (without it the
    predictor refuses, and nothing would be published)."""
    import torch
    from traj_cnn.runtime.checkpoint import load_checkpoint, save_checkpoint
    from traj_cnn.runtime.heads import RELAXED_CLASS, PosteriorHead
    from traj_cnn.runtime.word_gate import WORD_NETWORK_DIM, file_sha256, find_word_network

    ck = load_checkpoint(MODEL or default_model_path())
    words_ = list(ck.vocabulary.words)
    table = [ck.vocabulary.trajectory(w) for w in words_] + [np.zeros(5)]
    head = PosteriorHead(ck.model.in_shape, [*words_, RELAXED_CLASS], table, channels=8,
                         word_dim=WORD_NETWORK_DIM, word_hidden=4)
    with torch.no_grad():
        for parameter in head.parameters():
            parameter.zero_()
        head.logits_layer.bias[words_.index("one")] = 20.0
    model = save_checkpoint(tmp_path / "posterior.pt", head, ck.feature_config, ck.normaliser,
                            ck.vocabulary, {}, front_end=ck.front_end,
                            word_network_sha256=file_sha256(find_word_network()))
    def check(feeder: Feeder, data: np.ndarray) -> None:
        assert np.allclose(data, ck.vocabulary.trajectory("one"), atol=1e-4), data
        assert feeder.events[-1].nearest_word == "one"

    output = _say_zero_to(model, words, 12, check)
    assert "the head reads the word network" in output, output
    assert "Traceback" not in output


def test_a_two_grid_model_decides_on_both_grids_and_says_so(words, tmp_path):
    """Issue 35: a model that averages two grids 40 ms apart gets its second grid's
    embeddings streamed, and still gives each word its gesture. The other tests run the
    default model, so this one runs it with the other number of grids."""
    import dataclasses

    from traj_cnn.runtime.checkpoint import load_checkpoint, save_checkpoint

    ck = load_checkpoint(MODEL or default_model_path())
    feature = dataclasses.replace(ck.feature_config, decision_grids=3 - ck.feature_config
                                  .decision_grids)
    model = save_checkpoint(tmp_path / "grids.pt", ck.model, feature, ck.normaliser,
                            ck.vocabulary, ck.metrics, front_end=ck.front_end,
                            word_network_sha256=ck.word_network_sha256)

    def check(feeder: Feeder, data: np.ndarray) -> None:
        assert feeder.events[-1].nearest_word == "zero", feeder.events[-1]
        assert np.allclose(data, ck.vocabulary.trajectory("zero"), atol=0.35), data

    output = _say_zero_to(model, words, 13, check)
    assert ("averages 2 grids" in output) == (feature.decision_grids == 2), output
    assert "Traceback" not in output


# --- issue 40: a stalled node must not act on old words ----------------------------------

def test_audio_older_than_max_decision_age_is_skipped_not_replayed(words):
    """A word that waited 3 s in the queue (the node was stopped) never moves the hand;
    the next word said in real time does."""
    proc, feeder = started()
    try:
        rng = np.random.default_rng(9)
        feeder.stream(quiet(0.5, rng))
        stale = np.concatenate([with_noise(words["zero"], rng), quiet(1.5, rng)])
        feeder.stream(stale, realtime=False, age_s=3.0)
        n_stale = -(-stale.size // (RATE // 10))
        assert feeder.spin_until(
            lambda: int(feeder.diag.get("stale_chunks_skipped", "0")) >= n_stale, 30), \
            feeder.diag
        feeder.stream(np.concatenate([quiet(0.5, rng), with_noise(words["one"], rng),
                                      quiet(1.5, rng)]))
        assert feeder.spin_until(lambda: len(feeder.trajs) >= 1, 30), "no trajectory"
        # chunks are handled in order: a replayed "zero" would have come first
        assert feeder.events[0].nearest_word == "one", [e.nearest_word for e in feeder.events]
        assert len(feeder.trajs) == 1 and feeder.trajs[0][1].data[1] < 0.5  # index open
        assert feeder.diag["seq_gaps"] == "0"
    finally:
        log = finish(proc, feeder)
    assert "skipping it, not replaying it" in log and "skipped " in log, log


def test_a_recording_replayed_with_its_old_stamps_is_heard_like_live_audio(words):
    """A bag played back keeps the stamps of its capture, 30 s ago here: every chunk is
    as late as the next, so that is the stream's usual delay, not a backlog."""
    proc, feeder = started()
    try:
        rng = np.random.default_rng(12)
        feeder.stream(np.concatenate([quiet(0.5, rng), with_noise(words["zero"], rng),
                                      quiet(1.5, rng)]), age_s=30.0)
        assert feeder.spin_until(lambda: len(feeder.trajs) >= 1, 30), [
            e.decision for e in feeder.events]
        assert feeder.events[0].decision == "command"
        assert feeder.events[0].nearest_word == "zero"
        assert feeder.diag.get("stale_chunks_skipped", "0") == "0"
    finally:
        finish(proc, feeder)


def test_a_decision_later_than_max_decision_age_is_dropped_and_the_limit_is_live(words):
    """Without the early commit every decision waits the hangover after speech ends, so
    a limit 1 ms above it drops each one (published nothing, said on the event and
    counted); raised at run time, the same word moves the hand again."""
    from node_common.testing import set_remote
    from rclpy.parameter_client import AsyncParameterClient

    proc, feeder = started("vad_hangover_ms:=250.0", "max_decision_age_s:=0.251",
                           "early_commit_ms:=0.0")
    try:
        rng = np.random.default_rng(10)
        said = np.concatenate([quiet(0.5, rng), with_noise(words["zero"], rng),
                               quiet(1.5, rng)])
        feeder.stream(said)
        assert feeder.spin_until(lambda: len(feeder.events) >= 1, 30), "no decision"
        assert feeder.events[0].decision == "stale_dropped", feeder.events[0].decision
        assert list(feeder.events[0].published) == []
        assert feeder.spin_until(lambda: feeder.diag.get("stale_decisions") == "1", 15)
        client = AsyncParameterClient(feeder.node, "traj_cnn")
        assert client.wait_for_services(30)
        refused = set_remote(feeder.node, client, "max_decision_age_s", 0.2)
        assert not refused.successful and "vad_hangover_ms" in refused.reason
        assert set_remote(feeder.node, client, "max_decision_age_s", 5.0).successful
        feeder.stream(said)
        assert feeder.spin_until(lambda: len(feeder.trajs) >= 1, 30), "no trajectory"
        assert feeder.trajs[0][1].data[1] > 0.5  # "zero" closes the index finger
        assert feeder.events[0].decision == "stale_dropped"  # not re-published later
    finally:
        log = finish(proc, feeder)
    assert "dropped a stale decision" in log, log


# --- issue 38: heard right after a start or a gap -----------------------------------------

def test_a_word_right_after_the_start_or_a_gap_is_judged_as_mid_stream(words):
    """0.3 s after the first chunk the node has, or after a seq gap resets it, a word
    gets the decision it gets mid-stream: the missing context is the stream's floor."""
    proc, feeder = started()
    try:
        rng = np.random.default_rng(11)
        heard = {}
        for word in ("three", "zero"):
            for case in ("start", "mid-stream", "after a gap"):
                if case == "start" and word != "three":
                    continue  # only the first word can follow the node's first chunk
                if case == "after a gap":
                    feeder.seq += 7  # seven chunks lost on the way
                lead = 2.0 if case == "mid-stream" else 0.3
                before = len(feeder.events)
                feeder.stream(np.concatenate([quiet(lead, rng), with_noise(words[word], rng),
                                              quiet(1.5, rng)]))
                assert feeder.spin_until(lambda: len(feeder.events) > before, 30), \
                    (word, case)  # noqa: B023
                event = feeder.events[before]
                heard[word, case] = (event.decision, event.nearest_word)
        for word in ("three", "zero"):
            cases = {c: v for (w, c), v in heard.items() if w == word}
            assert set(cases.values()) == {("command", word)}, (word, cases)
        assert feeder.spin_until(lambda: feeder.diag.get("seq_gaps") == "2", 15), feeder.diag
    finally:
        finish(proc, feeder)


def test_a_word_in_20_ms_chunks_is_judged_as_in_100_ms_chunks(words):
    """Issue 38: small chunks tell the node sooner that a word is over; the front end
    still runs per 80 ms step, and the decision is the one 100 ms chunks give."""
    proc, feeder = started()
    try:
        rng = np.random.default_rng(13)
        segment = np.concatenate([quiet(2.5, rng), with_noise(words["three"], rng),
                                  quiet(1.5, rng)])
        # whole 0.4 s: both copies start on the same 80 ms embedding grid
        segment = np.concatenate([segment, quiet(0.4 - (segment.size / RATE) % 0.4, rng)])
        segment = segment[:segment.size - segment.size % 6400]
        outputs = []
        for chunk_s in (0.1, 0.02):
            before = len(feeder.events)
            feeder.stream(segment, chunk_s=chunk_s)
            assert feeder.spin_until(lambda: len(feeder.events) > before, 30), chunk_s  # noqa: B023
            event = feeder.events[before]
            outputs.append((event.nearest_word, np.array(event.output)))
        assert outputs[0][0] == outputs[1][0] == "three", outputs
        np.testing.assert_allclose(outputs[0][1], outputs[1][1], atol=1e-4)
    finally:
        finish(proc, feeder)


def test_one_word_gives_one_decision_even_with_a_dip_between_its_syllables(words):
    """Issue 38: a word never moves the hand to one gesture and then another. "zero" with
    a dip between its syllables shorter than the end-of-speech hangover is judged once:
    120 ms (shorter than the early commit's 160 ms too) and 200 ms (the early detector
    ends the word at the dip, and may commit its first part). The word said after it
    shows that the first one's judging is over."""
    proc, feeder = started()
    try:
        rng = np.random.default_rng(12)
        zero = words["zero"]
        voiced = np.flatnonzero(np.abs(zero) > 0.05 * np.abs(zero).max())
        middle = (voiced[0] + voiced[-1]) // 2

        def start_s(event) -> float:
            return event.speech_start.sec + 1e-9 * event.speech_start.nanosec

        for dip_s in (0.12, 0.2):
            before = len(feeder.events)
            dipped = np.concatenate([zero[:middle], np.zeros(int(dip_s * RATE)), zero[middle:]])
            feeder.stream(np.concatenate([quiet(1.0, rng), with_noise(dipped, rng),
                                          quiet(1.5, rng)]))
            marker_s = time.time()
            feeder.stream(np.concatenate([with_noise(words["three"], rng), quiet(1.5, rng)]))
            assert feeder.spin_until(lambda: any(  # noqa: B023
                start_s(e) > marker_s - 0.75 for e in feeder.events[before:]), 30), dip_s  # noqa: B023
            first = [e for e in feeder.events[before:] if start_s(e) < marker_s - 0.75]
            assert len(first) == 1, (dip_s, [(e.decision, e.nearest_word) for e in first])
            assert np.all((np.array(first[0].published) >= 0)
                          & (np.array(first[0].published) <= 1))
    finally:
        finish(proc, feeder)


def test_a_word_is_answered_before_the_hangover_is_over_and_only_once(words):
    """Issue 38's early commit through DDS: after 200 ms of quiet, less than the 250 ms
    hangover, "three" is already published with no audio after it; the rest of the
    hangover then gives no second decision (the next word's is the next one)."""
    proc, feeder = started()
    try:
        rng = np.random.default_rng(15)
        feeder.stream(np.concatenate([quiet(1.0, rng), with_noise(words["three"], rng),
                                      quiet(0.2, rng)]), chunk_s=0.02)
        assert feeder.spin_until(lambda: len(feeder.events) >= 1, 30), "not answered early"
        assert (feeder.events[0].decision, feeder.events[0].nearest_word) == ("command",
                                                                               "three")
        feeder.stream(np.concatenate([quiet(1.0, rng), with_noise(words["zero"], rng),
                                      quiet(1.0, rng)]), chunk_s=0.02)
        assert feeder.spin_until(lambda: len(feeder.events) >= 2, 30)
        assert [e.nearest_word for e in feeder.events] == ["three", "zero"]
        assert feeder.spin_until(lambda: feeder.diag.get("early_commits") == "2", 15), \
            feeder.diag
    finally:
        finish(proc, feeder)


# --- issue 38: the early commit -----------------------------------------------------------

def _decided_in_process(stream: np.ndarray, chunk: int, **params) -> tuple[list, dict]:
    """The events, counters and the head's inputs (maps, audio spans) of each decision of
    a TrajCnnNode fed ``stream`` in ``chunk``-sample pieces in this process: what it
    decides, not when DDS delivers it."""
    from rclpy.parameter import Parameter
    from traj_cnn.traj_cnn_node import TrajCnnNode

    node = TrajCnnNode(parameter_overrides=[Parameter("speaker_gate", value="disabled"),
                                            *(Parameter(k, value=v) for k, v in params.items())])
    try:
        events, inputs = [], []
        node.event_pub.publish = events.append
        predict = node.predictor.predict_features

        def recorded(features, spans=None, grids=1):
            inputs.append((np.array(features), None if spans is None else np.array(spans)))
            return predict(features, spans, grids)

        node.predictor.predict_features = recorded
        for first in range(0, stream.size, chunk):
            node._take_audio(stream[first:first + chunk], time.time_ns())
        return events, {**node.counters, "inputs": inputs}
    finally:
        node.destroy_node()


def test_an_early_commit_judges_the_span_trained_on_the_hangover_filled(ros_context, words):
    """160 ms after the word the node judges the span that ends where the 250 ms hangover
    would end it, the rest filled at the room's floor: the decision computed offline
    from that filled stream, the same in 20 ms and 100 ms chunks, and judged once. A
    sound 180 ms after the word (inside the hangover, so one utterance to the 250 ms
    detector) is not in that span, and the word is not judged again with it."""
    from traj_cnn.runtime.embedding_feature import (
        STEP_SAMPLES,
        WINDOW_SPAN,
        clip_floor_rms,
        decision_instant,
        eval_bed,
        filled_decision,
    )
    from traj_cnn.runtime.inference import TrajectoryPredictor
    from traj_cnn.runtime.speech_embedding import samples_for_embeddings
    from traj_cnn.runtime.utterance_detector import DetectorConfig, UtteranceDetector

    rng = np.random.default_rng(14)
    stream = np.concatenate([quiet(2.0, rng), with_noise(words["three"], rng),
                             quiet(0.18, rng), with_noise(words["zero"][:4800], rng),
                             quiet(1.0, rng)])
    runs = [_decided_in_process(stream, chunk) for chunk in (320, 1600)]
    for events, counters in runs:
        assert [(e.decision, e.nearest_word) for e in events] == [("command", "three")]
        assert counters["early_commits"] == 1 and counters["decisions"] == 1, counters
    np.testing.assert_allclose(runs[0][0][0].output, runs[1][0][0].output, atol=1e-4)

    early = UtteranceDetector(DetectorConfig(hangover_ms=160.0))
    instant = decision_instant(early.push(stream)[0], early.config)
    shipped = UtteranceDetector(DetectorConfig())
    shipped.push(stream[:instant])
    mark, fill = filled_decision(shipped, stream[instant - 2 * RATE:instant])
    np.testing.assert_array_equal(fill, np.clip(np.rint(eval_bed(
        fill.size, clip_floor_rms(stream[instant - 2 * RATE:instant].astype(float)))),
        -32768, 32767).astype(np.int16))
    predictor = TrajectoryPredictor.from_checkpoint(MODEL or None)
    span = samples_for_embeddings(predictor.feature_config.embedding_frames)
    # the spans ending at the mark on the node's two grids (0 and 40 ms into the stream)
    ends = [shift + (mark - WINDOW_SPAN - shift) // STEP_SAMPLES * STEP_SAMPLES + WINDOW_SPAN
            for shift in (0, 640)]
    filled = np.concatenate([stream[:instant], fill]).astype(np.float64)
    expected = np.stack([filled[e - span:e] for e in ends])
    for _, counters in runs:
        (maps, spans), = counters["inputs"]
        np.testing.assert_array_equal(spans, expected)  # the audio the word network read
        np.testing.assert_allclose(maps, predictor.front_end.embed_numpy(
            expected.astype(np.float32)), atol=1e-3)
    as_streamed = np.stack([stream[e - span:e] for e in ends]).astype(np.float64)
    assert not np.array_equal(expected, as_streamed)  # the sound after the word is not in it

    events, counters = _decided_in_process(stream, 320, early_commit_ms=0.0)
    assert counters["early_commits"] == 0 and len(events) == 1, counters
