"""ROS 2 adapter: streaming speech -> trajectory. `ros2 run traj_cnn traj_cnn_node`.

Subscribes ``/audio/chunks`` (hand_msgs/AudioChunk), keeps the last seconds in a ring
buffer at 16 kHz and publishes ``/hand/trajectory`` (std_msgs/Float32MultiArray, five
values in [0, 1], thumb..pinky; the layout's one dimension is labelled with the finger
names so `echo` shows which is which). In ``mode`` ``utterance`` (default) one trajectory
is published per detected utterance, which the hand holds until the next command (the
paper's stair trajectory); in ``continuous`` a smoothed one every ``hop_ms``.

Every output passes the safety rule of :mod:`traj_cnn.runtime.trajectory_decision`, and
stale audio never moves the hand (``max_decision_age_s``). ``/traj_cnn/utterance``
(hand_msgs/UtteranceEvent) tells each decision; ``/diagnostics`` counts every rejected
input. How the node streams, decides and measures latency: :class:`TrajCnnNode`;
safety rules: docs/safety.md; parameters and QoS: docs/parameters.md#traj_cnn.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from hand_msgs.msg import AudioChunk, UtteranceEvent
from node_common.graph_qos import AUDIO_QOS, EVENT_QOS, TRAJECTORY_QOS
from node_common.guards import Throttle, guarded
from node_common.hand_graph import (
    AUDIO_TOPIC,
    DIAGNOSTICS_TOPIC,
    FINGER_NAMES,
    TRAJECTORY_TOPIC,
    UTTERANCE_TOPIC,
)
from node_common.parameters import LiveParameters, Param, declare_all
from node_common.resample import resample_poly
from node_common.spinning import run_node
from rclpy.node import Node
from std_msgs.msg import Float32MultiArray, MultiArrayDimension

from traj_cnn.errors import TrajCnnError
from traj_cnn.runtime.audio_ring import AudioRingBuffer
from traj_cnn.runtime.stream_lateness import StreamLateness
from traj_cnn.runtime.trajectory_decision import (
    DEFAULT_MAX_DISTANCE,
    DEFAULT_ON_UNCERTAIN,
    LatencyStats,
    TrajectorySmoother,
    decide,
)
from traj_cnn.runtime.utterance_detector import DetectorConfig, UtteranceDetector, centred_window

MODEL_RATE_HZ = 16000
WINDOW = MODEL_RATE_HZ  # the model sees one second
FINGER_LABEL = "finger:" + ",".join(FINGER_NAMES)
MIN_RATE_HZ, MAX_RATE_HZ = 8000, 192000
MAX_RESAMPLE_FACTOR = 1000  # 44.1 kHz is 160/441; 96,001 Hz would be 16000/96001: slow
LOG_THROTTLE_S = 2.0  # per kind of rejection
# The front end runs once per 80 ms embedding step, not per chunk: small chunks (an early
# word's end) then cost no more front-end calls; a decision embeds what is left first.
EMBED_BATCH_SAMPLES = 1280
FLOOR_SAMPLES = 2 * MODEL_RATE_HZ  # an early commit fills at the floor of the newest 2 s
# Speech end -> publish is the 250 ms hangover plus the word network: up to 1.06 s on the
# slowest machine measured at load 9; a stalled node's backlog was 2.2 s late.
DEFAULT_MAX_DECISION_AGE_S = 1.5

PARAMETERS: dict[str, Param] = {
    "model_path": Param("", "checkpoint file; '' = the shipped default model"),
    "mode": Param("utterance", "'utterance' (one output per word) or 'continuous' (sliding "
                  "window)", choices=("utterance", "continuous")),
    "hop_ms": Param(100.0, "continuous mode: hop", (10.0, 1000.0)),
    "smoothing": Param("median", "continuous mode: 'median', 'exponential', 'none'",
                       choices=("median", "exponential", "none")),
    "smoothing_window": Param(5, "continuous mode: median over this many outputs", (1, 100)),
    "smoothing_alpha": Param(0.3, "continuous mode: exponential smoothing weight",
                             (0.01, 1.0)),
    "max_distance": Param(DEFAULT_MAX_DISTANCE, "safety rule: largest distance to the "
                          "nearest vocabulary trajectory that still counts as that gesture",
                          (0.0, 3.0), live=True),
    "on_uncertain": Param(DEFAULT_ON_UNCERTAIN, "not confidently a gesture: 'relax' "
                          "publishes all-zero, 'ignore' publishes nothing",
                          choices=("relax", "ignore"), live=True),
    "snap_to_vocabulary": Param(False, "publish the nearest vocabulary trajectory instead of "
                                "the output", live=True),
    "on_wrong_rate": Param("resample", "chunks not at 16 kHz: 'resample' or 'reject'",
                           choices=("resample", "reject"), live=True),
    "max_chunk_ms": Param(1000.0, "larger chunks are rejected", (1.0, 10000.0), live=True),
    "vad_start_db": Param(12.0, "speech starts this far above the floor", (0.0, 60.0),
                          live=True),
    "vad_end_db": Param(6.0, "speech ends below floor + this", (0.0, 60.0), live=True),
    "vad_min_level_dbfs": Param(-50.0, "quietest speech start", (-120.0, 0.0), live=True),
    "vad_hangover_ms": Param(250.0, "silence that ends an utterance", (10.0, 5000.0),
                             live=True),
    "early_commit_ms": Param(160.0, "a word is judged this long after its speech ended, "
                             "the rest of vad_hangover_ms filled at the room's floor, and a "
                             "confident command is published at once (0 = off; models with a "
                             "word posterior)", (0.0, 5000.0), live=True),
    "early_commit_confidence": Param(0.80, "top class posterior an early commit needs; below "
                                     "it the word waits for vad_hangover_ms", (0.0, 1.0),
                                     live=True),
    "vad_min_utterance_ms": Param(120.0, "shorter is a click", (0.0, 5000.0), live=True),
    "vad_max_utterance_ms": Param(1000.0, "longest utterance", (100.0, 10000.0), live=True),
    "speaker_gate": Param("auto", "only the enrolled voice moves the hand: 'auto' (enabled "
                          "when speaker_profile exists), 'enabled', 'disabled' (not on/off: "
                          "YAML booleans)", choices=("auto", "enabled", "disabled")),
    "speaker_profile": Param("~/.config/speech_hand/voice_profile.json",
                             "voice profile written by `speech-hand enroll`"),
    "speaker_threshold": Param(0.0, "normalised (AS-norm) speaker score needed, 1..20; "
                               "0 = the profile's own threshold", (0.0, 20.0), live=True),
    "on_speaker_reject": Param("ignore", "another voice: 'ignore' (publish nothing) or "
                               "'relax' (publish all-zero)", choices=("ignore", "relax"),
                               live=True),
    "max_decision_age_s": Param(DEFAULT_MAX_DECISION_AGE_S, "a decision published later than "
                                "this after the speech ended is dropped, and audio arriving "
                                "this much later than the stream's usual delay is skipped, "
                                "not worked off (a stalled node must not move the hand on "
                                "an old word)", (0.05, 10.0), live=True),
    "num_threads": Param(1, "torch threads for the CNN", (1, 64)),
    "diagnostics_period_s": Param(1.0, "diagnostics period", (0.05, 3600.0)),
    "diagnostics_warn_hold_s": Param(10.0, "/diagnostics says WARN this long after the last "
                                     "rejected chunk, seq gap or callback error",
                                     (0.0, 3600.0), live=True),
}


def detector_config(cfg: dict) -> DetectorConfig:
    """The detector thresholds of a configuration (TrajCnnError when inconsistent)."""
    if cfg["vad_end_db"] > cfg["vad_start_db"]:
        raise TrajCnnError("vad_end_db must not exceed vad_start_db (speech would end above "
                           "the level that starts it)")
    if cfg["vad_min_utterance_ms"] >= cfg["vad_max_utterance_ms"]:
        raise TrajCnnError("vad_min_utterance_ms must be below vad_max_utterance_ms")
    return DetectorConfig(
        start_db=cfg["vad_start_db"], end_db=cfg["vad_end_db"],
        min_level_dbfs=cfg["vad_min_level_dbfs"], hangover_ms=cfg["vad_hangover_ms"],
        min_utterance_ms=cfg["vad_min_utterance_ms"],
        max_utterance_ms=cfg["vad_max_utterance_ms"])


def early_detector_config(cfg: dict) -> DetectorConfig:
    """The early-commit detector: the node's, with the shorter hangover."""
    return dataclasses.replace(detector_config(cfg),
                               hangover_ms=cfg["early_commit_ms"] or cfg["vad_hangover_ms"])


def resample_factors(sample_rate: int) -> tuple[int, int] | None:
    """(up, down) for ``resample_poly`` to 16 kHz; None when unsupported or too slow."""
    if not MIN_RATE_HZ <= sample_rate <= MAX_RATE_HZ:
        return None
    g = math.gcd(MODEL_RATE_HZ, sample_rate)
    up, down = MODEL_RATE_HZ // g, sample_rate // g
    return (up, down) if max(up, down) <= MAX_RESAMPLE_FACTOR else None


def validate_config(cfg: dict) -> None:
    """Refuse a configuration that cannot run (raises TrajCnnError with the reason)."""
    detector_config(cfg)
    if cfg["max_decision_age_s"] * 1000.0 <= cfg["vad_hangover_ms"]:
        raise TrajCnnError(
            f"max_decision_age_s {cfg['max_decision_age_s']:g} s would drop every decision: "
            f"each waits the {cfg['vad_hangover_ms']:g} ms vad_hangover_ms after speech ends")
    if cfg["early_commit_ms"] and cfg["early_commit_ms"] >= cfg["vad_hangover_ms"]:
        raise TrajCnnError(
            f"early_commit_ms {cfg['early_commit_ms']:g} must be below vad_hangover_ms "
            f"{cfg['vad_hangover_ms']:g} (0 turns the early commit off)")
    threshold = cfg["speaker_threshold"]
    if 0.0 < threshold < 1.0:
        raise TrajCnnError(
            f"speaker_threshold {threshold:g} is a cosine value; the gate scores normalised "
            "(AS-norm) speaker scores, 1..20 (0 = the profile's own threshold)")


def check_weights(predictor) -> None:
    """A checkpoint whose weights are not all finite is refused at load, not at a word."""
    model = getattr(predictor, "model", None)
    if model is None or not hasattr(model, "parameters"):
        return
    import torch

    for name, tensor in model.named_parameters():
        if not bool(torch.isfinite(tensor).all()):
            raise TrajCnnError(f"checkpoint has non-finite weights ({name}); retrain or use "
                               "model_path:='' for the shipped model")


def _time_msg(ns: int) -> Time:
    return Time(sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))


def load_predictor(model_path: str, num_threads: int):
    """The predictor for ``model_path`` ('' = the shipped default model)."""
    import torch

    from traj_cnn.runtime.checkpoint import default_model_path
    from traj_cnn.runtime.inference import TrajectoryPredictor

    torch.set_num_threads(max(1, num_threads))
    path = model_path or str(default_model_path())
    return TrajectoryPredictor.from_checkpoint(path), path


class TrajCnnNode(Node):
    """Turns the audio stream into trajectories, one per utterance or per hop.

    Modes (parameter ``mode``):

    - ``utterance`` (default): the energy detector
      (:mod:`traj_cnn.runtime.utterance_detector`) finds an utterance and waits for its
      end (or 1 s); the model reads it once and one trajectory is published, which the
      hand holds until the next command. Silence and steady noise publish nothing.
    - ``continuous``: every ``hop_ms`` the newest audio goes through the model and a
      smoothed trajectory (median or exponential) is published.

    With a pretrained-front-end model (feature ``speech_embedding``, the default model)
    the node computes the embedding map as audio arrives, one embedding per 80 ms
    (:class:`traj_cnn.runtime.speech_embedding.StreamingEmbedder`), so at a decision only
    the head runs; it reads the newest embeddings that end where the detector ended the
    utterance, exactly as training placed them (:mod:`traj_cnn.runtime.embedding_feature`).
    Log-spectrogram / log-mel models read the second of audio centred on the utterance.

    The early commit (``early_commit_ms``, utterance mode, posterior-head models): a
    second detector with that shorter hangover ends the word first; the node then judges
    the span its model was trained on (ending ``vad_hangover_ms`` after the word), the
    audio it lacks filled with noise at the room's floor, and publishes the decision at
    once when the top class posterior reaches ``early_commit_confidence``; the node's own
    decision on that utterance is then skipped, so a word gives one gesture. Otherwise
    nothing is published and the word waits for the hangover (experiments/word_end).

    Every output passes the safety rule of :mod:`traj_cnn.runtime.trajectory_decision`
    (nearest vocabulary gesture within ``max_distance``, else relaxed or nothing per
    ``on_uncertain``). ``/traj_cnn/utterance`` tells, per decision, when speech started
    and ended, its level, inference time, latency, the raw output and the nearest word.
    ``/diagnostics`` carries counters of every rejected input and the latency percentiles.

    Stale audio never moves the hand: a chunk that arrives more than
    ``max_decision_age_s`` later than the stream's usual delay
    (:mod:`traj_cnn.runtime.stream_lateness`: a backlog after this node or the link
    stalled) is skipped, counted and logged, and the stream restarts at the first fresh
    chunk; a decision that would be published later than that after the speech ended is
    dropped (event decision ``stale_dropped``, counted as ``stale_decisions``). Both are
    judged against the usual delay, so a bag replayed with its original stamps is heard
    like live audio.

    Latency is measured per decision from the capture time of the last audio sample in
    the window (the chunk's header stamp plus its duration) to just after publishing. In
    utterance mode the window is centred on the word, so for a word longer than about
    half a second the window closes before the detector's end-of-speech hangover ends,
    and that wait is part of the figure (bench/results/soak.json); the node's own work is
    ``inference_ms``.

    Parameters: every one has a range or choices in its descriptor; a bad start value is
    one FATAL line and exit status 2; the decision rule, the detector thresholds, the
    speaker threshold and the chunk limits are live (validated, then applied), the rest
    read-only. Input: chunks outside 8-192 kHz, or at a rate whose ratio to 16 kHz does
    not reduce to small factors (slow to resample), are rejected and counted once each;
    no exception in a callback ends the node (logged, counted as ``callback_errors``).
    """

    def __init__(self, **kwargs) -> None:
        super().__init__("traj_cnn", **kwargs)
        cfg = declare_all(self, PARAMETERS)
        model_path = cfg["model_path"]
        self.mode = cfg["mode"]
        self.hop = int(MODEL_RATE_HZ * cfg["hop_ms"] / 1000)
        self.smoother = TrajectorySmoother(cfg["smoothing"], cfg["smoothing_window"],
                                           cfg["smoothing_alpha"])
        self.max_distance = cfg["max_distance"]
        self.on_uncertain = cfg["on_uncertain"]
        self.snap = cfg["snap_to_vocabulary"]
        self.on_wrong_rate = cfg["on_wrong_rate"]
        self.max_chunk_ms = cfg["max_chunk_ms"]
        self.pre_roll = int(MODEL_RATE_HZ * 0.05)
        validate_config(cfg)
        det = detector_config(cfg)
        self.gate_mode = cfg["speaker_gate"]
        self.profile_path = cfg["speaker_profile"]
        self.speaker_threshold = cfg["speaker_threshold"]
        self.on_speaker_reject = cfg["on_speaker_reject"]
        self.predictor, self.model_path = load_predictor(model_path, cfg["num_threads"])
        check_weights(self.predictor)
        self.vocabulary = self.predictor.vocabulary
        self.gate = self._load_gate()
        self.detector = UtteranceDetector(det)
        self.ring = AudioRingBuffer(3 * MODEL_RATE_HZ)
        self.embedders = self._streaming_embedders()
        # an early commit needs the streamed embeddings and a posterior to be confident in
        self.early_capable = (self.mode == "utterance" and bool(self.embedders)
                              and self.predictor.has_posterior)
        self.early_detector = UtteranceDetector(early_detector_config(cfg))
        self.early_ms = cfg["early_commit_ms"]
        self.early_confidence = cfg["early_commit_confidence"]
        self._early_tried: int | None = None  # start of the utterance judged early
        self._early_committed: int | None = None  # ... and committed: not judged again
        self.expected_seq: int | None = None
        self.last_end_index = 0
        self.last_end_ns = 0
        self.samples_since_hop = 0
        self.latency = LatencyStats()
        self.inference = LatencyStats()
        self.gate_time = LatencyStats()
        self.frontend_time = LatencyStats()  # streaming embeddings, per batch that made one
        self._unembedded: list[np.ndarray] = []  # audio the embedders have not seen yet
        self.counters = {k: 0 for k in (
            "chunks", "rejected_empty", "rejected_malformed", "rejected_oversized",
            "rejected_rate", "resampled", "seq_gaps", "decisions", "commands",
            "uncertain", "trajectories_published", "speaker_accepted", "speaker_rejected",
            "word_gate_fired", "stale_decisions", "stale_chunks_skipped",
            "early_commits", "early_declined", "callback_errors")}
        self._throttle = Throttle(LOG_THROTTLE_S)
        self._last_fault = -math.inf
        self._reported_errors = 0
        self._rejected_seqs: set[int] = set()
        self.max_decision_age_s = cfg["max_decision_age_s"]
        self.lateness = StreamLateness()
        self._skipped = 0  # stale chunks skipped since the last fresh one
        self._skipped_s = 0.0

        self.traj_pub = self.create_publisher(
            Float32MultiArray, TRAJECTORY_TOPIC, TRAJECTORY_QOS)
        self.event_pub = self.create_publisher(UtteranceEvent, UTTERANCE_TOPIC, EVENT_QOS)
        self.diag_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, EVENT_QOS)
        self.create_subscription(AudioChunk, AUDIO_TOPIC,
                                 guarded(self, self.on_chunk, self.counters), AUDIO_QOS)
        self.create_timer(cfg["diagnostics_period_s"],
                          guarded(self, self.publish_diagnostics, self.counters))
        self.live = LiveParameters(self, PARAMETERS, cfg, validate_config, self._apply_params,
                                   (TrajCnnError,))
        self._log_model()

    def _log_model(self) -> None:
        """Say at start which model decides, and how."""
        self.get_logger().info(
            f"model {self.model_path} ({self.mode} mode, words: "
            f"{', '.join(self.vocabulary.words)})"
            + (f"; word gates for {', '.join(g.word for g in self.predictor.word_gates)}"
               if self.predictor.word_gates else "")
            + ("; the head reads the word network" if self.predictor.head_reads_words else "")
            + (f"; each decision averages {len(self.embedders)} grids 40 ms apart"
               if len(self.embedders) > 1 else "")
            + (f"; relaxed offset {offset:g} when deciding" if (offset := getattr(
                self.predictor.checkpoint.model, "relaxed_offset", 0.0)) else "")
            + (" (the word network runs on each decision)" if self.predictor.needs_audio
               else ""))

        if self.mode == "utterance" and self.early_ms:
            self.get_logger().info(
                f"early commit: a command of posterior >= {self.early_confidence:g} is "
                f"published {self.early_ms:g} ms after the word" if self.early_capable else
                "early commit off: this model gives no word posterior (streamed embeddings "
                "and a posterior head); every word waits vad_hangover_ms")

        from traj_cnn.runtime.checkpoint import describe_adaptations

        for line in describe_adaptations(self.predictor.checkpoint.metrics):
            self.get_logger().info(f"model {line}")

    def _streaming_embedders(self) -> list:
        """One streaming front end per grid a decision averages (none for the old models)."""
        if self.predictor.front_end is None:
            return []
        from traj_cnn.runtime.embedding_feature import decision_grid_shifts
        from traj_cnn.runtime.speech_embedding import StreamingEmbedder

        return [StreamingEmbedder(self.predictor.front_end, grid_shift=shift)
                for shift in decision_grid_shifts(self.predictor.decision_grids)]

    def _apply_params(self, cfg: dict, changed: set[str]) -> None:
        """Use an accepted run-time set (validated by ``detector_config`` and the ranges)."""
        self.max_distance = cfg["max_distance"]
        self.on_uncertain = cfg["on_uncertain"]
        self.snap = cfg["snap_to_vocabulary"]
        self.on_wrong_rate = cfg["on_wrong_rate"]
        self.max_chunk_ms = cfg["max_chunk_ms"]
        self.on_speaker_reject = cfg["on_speaker_reject"]
        self.max_decision_age_s = cfg["max_decision_age_s"]
        self.detector.config = detector_config(cfg)
        self.early_detector.config = early_detector_config(cfg)
        self.early_ms = cfg["early_commit_ms"]
        self.early_confidence = cfg["early_commit_confidence"]
        self.speaker_threshold = cfg["speaker_threshold"]
        if self.gate is not None and "speaker_threshold" in changed:
            self.gate.set_threshold(self.speaker_threshold or self.gate.profile.threshold)

    def _load_gate(self):
        """The speaker gate, or None when off; a missing/corrupt profile when on is fatal."""
        import os

        if self.gate_mode not in ("auto", "enabled", "disabled"):
            raise TrajCnnError(f"speaker_gate must be 'auto', 'enabled' or 'disabled', not "
                               f"{self.gate_mode!r}")
        path = os.path.expanduser(self.profile_path)
        if self.gate_mode == "disabled" or (
                self.gate_mode == "auto" and not os.path.exists(path)):
            self.get_logger().info(
                "speaker gate off" + ("" if self.gate_mode == "disabled" else
                                      f" (no voice profile at {path}; `speech-hand enroll`)"))
            return None
        from traj_cnn.speaker.speaker_gate import SpeakerGate, VoiceProfile

        profile = VoiceProfile.load(path)  # TrajCnnError with the fix when missing/corrupt
        gate = SpeakerGate(profile, self.speaker_threshold or None)
        for note in profile.notes:  # e.g. a format-1 profile scored at the default threshold
            self.get_logger().warn(note)
        gate.encoder.load()
        self.get_logger().warn(
            f"SPEAKER GATE ON ({self.gate_mode}): only the voice enrolled in {path} moves "
            f"the hand (threshold {gate.threshold:.3f}); other voices are "
            f"{'relaxed' if self.on_speaker_reject == 'relax' else 'ignored'}. "
            "speaker_gate:=disabled turns it off")
        return gate

    # --- input ---------------------------------------------------------------------
    def _reject(self, counter: str, text: str, seq: int) -> None:
        self.counters[counter] += 1
        self._last_fault = time.monotonic()
        if len(self._rejected_seqs) < 1000:
            self._rejected_seqs.add(seq)
        if self._throttle.ready(counter):
            self.get_logger().warn(f"rejected audio chunk: {text} ({self.counters[counter]} "
                                   f"{counter} so far)")

    def _reset_stream(self) -> None:
        self.ring.clear()
        self._unembedded.clear()
        for embedder in self.embedders:
            embedder.reset(self.ring.end)
        self.detector.reset()
        self.early_detector.reset()
        self._early_tried = self._early_committed = None
        self.smoother.reset()
        self.samples_since_hop = 0

    def on_chunk(self, msg: AudioChunk) -> None:
        """Validate, convert and buffer one chunk, then detect and decide."""
        self.counters["chunks"] += 1
        refusal = self._refusal(msg)
        if refusal is not None:
            self._reject(*refusal, msg.seq)
            return
        self._follow_seq(msg.seq)
        frames = len(msg.samples) // msg.channels
        stamp_ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        chunk_ns = int(frames * 1e9 / msg.sample_rate)
        if stamp_ns == 0:
            stamp_ns = time.time_ns() - chunk_ns
        behind_s = self.lateness.update(time.time_ns(), stamp_ns + chunk_ns)
        if behind_s > self.max_decision_age_s:
            self._skip_stale(behind_s, frames / msg.sample_rate)
            return
        if self._skipped:
            self._end_skipping()
        self._take_audio(self._at_model_rate(msg, frames), stamp_ns + chunk_ns)

    def _refusal(self, msg: AudioChunk) -> tuple[str, str] | None:
        """(counter, reason) for a chunk this node cannot use, else None."""
        n_values, seq = len(msg.samples), msg.seq
        if n_values == 0 or msg.sample_rate == 0 or msg.channels == 0:
            return "rejected_empty", f"seq {seq} has no samples, rate or channels"
        if n_values % msg.channels:
            return ("rejected_malformed",
                    f"seq {seq}: {n_values} values is not a multiple of {msg.channels} channels")
        if resample_factors(msg.sample_rate) is None:
            return ("rejected_rate",
                    f"seq {seq}: {msg.sample_rate} Hz is not supported (rates "
                    f"{MIN_RATE_HZ}-{MAX_RATE_HZ} Hz whose ratio to {MODEL_RATE_HZ} Hz "
                    f"reduces to at most {MAX_RESAMPLE_FACTOR})")
        frames = n_values // msg.channels
        if frames * 1000.0 / msg.sample_rate > self.max_chunk_ms:
            return ("rejected_oversized",
                    f"seq {seq}: {frames / msg.sample_rate * 1000:.0f} ms > "
                    f"max_chunk_ms {self.max_chunk_ms:.0f}")
        if msg.sample_rate != MODEL_RATE_HZ and self.on_wrong_rate == "reject":
            return ("rejected_rate",
                    f"{msg.sample_rate} Hz, the model needs {MODEL_RATE_HZ} Hz "
                    "(set on_wrong_rate:=resample to convert)")
        return None

    def _follow_seq(self, seq: int) -> None:
        """Count and log lost chunks; the buffered audio restarts at any jump."""
        if self.expected_seq is not None and seq != self.expected_seq:
            missing = (seq - self.expected_seq) & 0xFFFFFFFF
            explained = missing <= len(self._rejected_seqs) and all(
                (self.expected_seq + k) & 0xFFFFFFFF in self._rejected_seqs
                for k in range(missing))
            if not explained:  # a rejected chunk is counted once, as a rejection
                self.counters["seq_gaps"] += 1
                self._last_fault = time.monotonic()
                if self._throttle.ready("seq_gaps"):
                    self.get_logger().warn(
                        f"audio seq jumped from {self.expected_seq} to {seq}: chunks lost; "
                        "resetting the buffer")
            self._reset_stream()  # the audio is discontinuous either way
        self.expected_seq = (seq + 1) & 0xFFFFFFFF
        self._rejected_seqs.clear()

    def _end_skipping(self) -> None:
        """The first fresh chunk after stale ones: say what was skipped, start afresh."""
        self.get_logger().warn(
            f"skipped {self._skipped} audio chunks ({self._skipped_s:.1f} s of audio) "
            f"that arrived more than max_decision_age_s {self.max_decision_age_s:g} s "
            "later than this stream's usual delay: a backlog (this node or the link "
            "stalled)")
        self._skipped, self._skipped_s = 0, 0.0
        self._reset_stream()  # the audio is discontinuous

    def _at_model_rate(self, msg: AudioChunk, frames: int) -> np.ndarray:
        """The chunk as mono int16 at the model's rate."""
        x = np.asarray(msg.samples, dtype=np.int16)
        if msg.channels > 1:
            x = x.reshape(frames, msg.channels).mean(axis=1)
        if msg.sample_rate != MODEL_RATE_HZ:
            self.counters["resampled"] += 1
            x = resample_poly(x.astype(np.float64), *resample_factors(msg.sample_rate))
        return np.clip(np.round(x), -32768, 32767).astype(np.int16)

    def _take_audio(self, x: np.ndarray, end_ns: int) -> None:
        """Buffer the samples, detect words (or slide the window), then embed."""
        begin = self.ring.end
        self.ring.append(x)
        if self.embedders:
            self._unembedded.append(x)
        self.last_end_index = self.ring.end
        self.last_end_ns = end_ns

        if self.mode == "utterance":
            self._detect(x, begin)
        else:
            self.samples_since_hop += x.size
            if self.samples_since_hop >= self.hop and self.ring.end - self.ring.start >= WINDOW:
                self.samples_since_hop = 0
                self.on_window()
        if self.embedders and sum(len(a) for a in self._unembedded) >= EMBED_BATCH_SAMPLES:
            self._embed_pending()

    def _detect(self, x: np.ndarray, begin: int) -> None:
        """Both detectors over the chunk that starts at ``begin``; the node's stops at each
        early instant, so an early judgement reads the stream up to that instant whatever
        the chunk size."""
        from traj_cnn.runtime.embedding_feature import decision_instant

        done = begin
        for early in self.early_detector.push(x) if self.early_capable else []:
            instant = min(max(done, decision_instant(early, self.early_detector.config)),
                          self.ring.end)
            self._decide_ended(self.detector.push(x[done - begin:instant - begin]))
            done = instant
            self._try_early_commit(early, instant)
        self._decide_ended(self.detector.push(x[done - begin:]))

    def _decide_ended(self, ended: list) -> None:
        for utt in ended:
            if utt.start != self._early_committed:  # a committed word is judged once
                self.on_utterance(utt)

    def _embed_pending(self, until: int | None = None) -> None:
        """Give the embedders the audio they have not seen (a decision needs it all), or
        only up to absolute index ``until``."""
        if not self._unembedded:
            return
        x = np.concatenate(self._unembedded)
        self._unembedded.clear()
        later = 0 if until is None else max(0, self.ring.end - until)
        if later:
            self._unembedded.append(x[-later:])
            x = x[:-later]
        if not x.size:
            return
        t0 = time.perf_counter()
        if sum([embedder.push(x) for embedder in self.embedders]):
            self.frontend_time.add((time.perf_counter() - t0) * 1000.0)

    def _skip_stale(self, behind_s: float, duration_s: float) -> None:
        """Drop a chunk too old to act on: working off a backlog would move the hand on
        words said while this node was stalled."""
        self.counters["stale_chunks_skipped"] += 1
        self._last_fault = time.monotonic()
        self._skipped += 1
        self._skipped_s += duration_s
        if self._throttle.ready("stale_chunks_skipped"):
            self.get_logger().warn(
                f"audio arrives {behind_s:.2f} s later than usual (max_decision_age_s "
                f"{self.max_decision_age_s:g} s): skipping it, not replaying it")

    def _time_of(self, index: int) -> int:
        """Wall-clock capture time (ns) of absolute sample ``index``."""
        return self.last_end_ns - int((self.last_end_index - index) * 1e9 / MODEL_RATE_HZ)

    # --- decisions -----------------------------------------------------------------
    def on_utterance(self, utt) -> None:
        """Run the model once for the utterance that just ended, publish."""
        if self.embedders:
            from traj_cnn.runtime.embedding_feature import decision_instant

            instant = min(self.ring.end, decision_instant(utt, self.detector.config))
            self._decide_and_publish(lambda: self._embedding_output(instant),
                                     self._gate_window(utt), instant, utt.start, utt.end,
                                     utt.mean_dbfs, utt.peak_dbfs, utt.floor_dbfs,
                                     smooth=False)
            return
        window, last = self._gate_window(utt, with_last=True)
        self._decide_and_publish(lambda: self.predictor.predict(window, MODEL_RATE_HZ),
                                 window, last, utt.start, utt.end,
                                 utt.mean_dbfs, utt.peak_dbfs, utt.floor_dbfs, smooth=False)

    def _try_early_commit(self, early, instant: int) -> None:
        """The short-hangover detector ended ``early`` at ``instant`` while the node's
        detector still waits: judge the span the model was trained on, the rest of the
        hangover filled at the room's floor (experiments/word_end, round 3), and publish
        a confident command now; once per utterance of the node's detector."""
        from traj_cnn.runtime.embedding_feature import filled_decision

        start = self.detector.active_start
        if not self.early_ms or start is None or early.end <= start or start == self._early_tried:
            return
        if self.ring.end - sum(len(a) for a in self._unembedded) > instant:
            return  # embedded past the instant by a decision earlier in a chunk over 0.5 s
        self._early_tried = start
        tail = self.ring.get(max(self.ring.start, instant - FLOOR_SAMPLES), instant)
        filled = filled_decision(self.detector, tail)
        if filled is None:
            return
        mark, fill = filled
        if self._decide_and_publish(lambda: self._embedding_output(mark, fill, instant),
                                    self._gate_window(early), instant, early.start,
                                    early.end, early.mean_dbfs, early.peak_dbfs,
                                    early.floor_dbfs, smooth=False, early=True):
            self._early_committed = start

    def _confident(self, decision) -> bool:
        """An early commit's test, as measured: a gesture within ``max_distance`` (the
        relaxed hand too) and a top class posterior of at least the confidence."""
        return (decision.decision == "command"
                and self.predictor.confident_word()[1] >= self.early_confidence)

    def _gate_window(self, utt, with_last: bool = False):
        """The second of audio centred on the utterance (the old models' input and the
        speaker gate's), background-filled where the stream is shorter."""
        bg_stop = max(self.ring.start, utt.start - self.pre_roll)
        bg_start = max(self.ring.start, bg_stop - 4 * self.pre_roll)
        background = self.ring.get(bg_start, bg_stop) if bg_stop > bg_start else None
        window, last = centred_window(
            self.ring.get, utt, self.ring.end, self.ring.start, WINDOW, background)
        return (window, last) if with_last else window

    def _embedding_output(self, instant: int, fill: np.ndarray | None = None,
                          held_end: int | None = None) -> np.ndarray:
        """Head output for the embeddings ending at ``instant``, the mean over the
        model's grids; when the stream is younger than their context, the missing start
        is noise at the stream's own floor, as in evaluation. With ``fill`` (an early
        commit) the stream up to ``held_end`` is followed by those samples, on forked
        embedders."""
        from traj_cnn.runtime.embedding_feature import span_audio

        self._embed_pending(held_end)
        frames = self.predictor.feature_config.embedding_frames
        embedders, get = self.embedders, self.ring.get
        if fill is not None:
            embedders = [embedder.fork() for embedder in self.embedders]
            for embedder in embedders:  # each is at held_end: the floor follows there
                embedder.push(fill)
            get = self._filled_getter(fill, held_end)
        maps, spans = [], []
        for embedder in embedders:
            embedding_map = embedder.window_ending(instant, frames)
            audio = None
            if embedding_map is None or self.predictor.needs_audio:
                # the audio those embeddings read, as training placed it: it ends at the
                # grid's newest window, not at the instant (the word network reads it too)
                end = (max(self.ring.start, instant - embedder.grid_shift)
                       if embedding_map is None else embedder.newest_window_end(instant))
                audio = span_audio(get, self.ring.start, end, frames)
            if embedding_map is None:
                embedding_map = self.predictor.front_end.embed_numpy(audio[None])[0]
            maps.append(embedding_map)
            spans.append(audio)
        output = self.predictor.predict_features(
            np.stack(maps), np.stack(spans) if self.predictor.needs_audio else None,
            grids=len(maps))[0]
        fired = self.predictor.last_gate_words[0]
        if fired is not None:
            self.counters["word_gate_fired"] += 1
            self.get_logger().info(f"word gate {fired!r} fired: the hand takes its trajectory")
        return output

    def _filled_getter(self, fill: np.ndarray, held_end: int):
        """``ring.get`` over the stream up to ``held_end`` followed by ``fill``."""

        def get(begin: int, stop: int) -> np.ndarray:
            held = self.ring.get(begin, min(stop, held_end)) if begin < held_end else \
                np.zeros(0, np.int16)
            return np.concatenate([held, fill[max(0, begin - held_end):max(0, stop - held_end)]])
        return get

    def on_window(self) -> None:
        """Continuous mode: the newest audio."""
        window = self.ring.latest(WINDOW)
        level = 20 * math.log10(max(1e-7, float(np.sqrt(np.mean(
            (window.astype(np.float64) / 32768) ** 2)))))
        end = self.ring.end
        if self.embedders:
            predict = lambda: self._embedding_output(end)  # noqa: E731
        else:
            predict = lambda: self.predictor.predict(window, MODEL_RATE_HZ)  # noqa: E731
        self._decide_and_publish(predict, window, end, end - WINDOW, end,
                                 level, level, float("nan"), smooth=True)

    def _speaker_verdict(self, decision, window: np.ndarray) -> tuple[float, float]:
        """Apply the speaker gate to ``decision`` (another voice: relaxed or nothing);
        its (raw, normalised) scores, NaN when the gate is off."""
        if self.gate is None:
            return float("nan"), float("nan")
        t1 = time.perf_counter()
        verdict = self.gate.decide(window)
        self.gate_time.add((time.perf_counter() - t1) * 1000.0)
        self.counters["speaker_accepted" if verdict.accepted else "speaker_rejected"] += 1
        if not verdict.accepted:
            relax = self.on_speaker_reject == "relax"
            decision.decision = "speaker_rejected_" + ("relaxed" if relax else "ignored")
            decision.published = np.zeros(5, np.float32) if relax else None
        return verdict.raw_score, verdict.score

    def _decide_and_publish(self, predict, window, last, start, end, mean_db, peak_db,
                            floor_db, smooth: bool, early: bool = False) -> bool:
        """Decide, gate and publish; an ``early`` judgement that is not confident is
        dropped unseen (False: the word waits for the hangover)."""
        t0 = time.perf_counter()
        output = predict()
        inference_ms = (time.perf_counter() - t0) * 1000.0
        if smooth:
            output = np.clip(np.nan_to_num(np.asarray(output, np.float32), nan=0.0), 0.0, 1.0)
            output = self.smoother(output)
        decision = decide(output, self.vocabulary, self.max_distance, self.on_uncertain,
                          self.snap)
        if early and not self._confident(decision):
            self.counters["early_declined"] += 1
            return False
        self.counters["early_commits"] += early
        speaker_score, speaker_normalised = (float("nan"), float("nan")) if smooth else \
            self._speaker_verdict(decision, window)
        self.counters["decisions"] += 1
        self.counters["commands" if decision.decision == "command" else "uncertain"] += 1
        # judged against the stream's usual delay: a replayed bag keeps its old stamps
        age_s = (time.time_ns() - self._time_of(end)) / 1e9 - self.lateness.usual_s
        if decision.published is not None and age_s > self.max_decision_age_s:
            self.counters["stale_decisions"] += 1
            self._last_fault = time.monotonic()
            self.get_logger().warn(
                f"dropped a stale decision: '{decision.nearest_word}' "
                f"({decision.decision}) would be published {age_s:.2f} s after the speech "
                f"ended (max_decision_age_s {self.max_decision_age_s:g} s)")
            decision.decision = "stale_dropped"
            decision.published = None
        if decision.published is not None:
            msg = Float32MultiArray()
            msg.layout.dim = [MultiArrayDimension(label=FINGER_LABEL, size=5, stride=5)]
            msg.data = [float(v) for v in decision.published]
            self.traj_pub.publish(msg)
            self.counters["trajectories_published"] += 1
        latency_ms = (time.time_ns() - self._time_of(last)) / 1e6
        self.latency.add(latency_ms)
        self.inference.add(inference_ms)

        event = UtteranceEvent()
        event.header.stamp = self.get_clock().now().to_msg()
        event.speech_start = _time_msg(self._time_of(start))
        event.speech_end = _time_msg(self._time_of(end))
        event.duration_s = float((end - start) / MODEL_RATE_HZ)
        event.window_level_dbfs = float(mean_db)
        event.peak_level_dbfs = float(peak_db)
        event.noise_floor_dbfs = float(floor_db)
        event.inference_ms = float(inference_ms)
        event.latency_ms = float(latency_ms)
        event.output = [float(v) for v in decision.output]
        event.published = [] if decision.published is None else [
            float(v) for v in decision.published]
        event.nearest_word = decision.nearest_word
        event.nearest_distance = float(decision.distance)
        event.decision = decision.decision
        event.speaker_score = float(speaker_score)
        event.speaker_score_normalised = float(speaker_normalised)
        self.event_pub.publish(event)
        if not smooth:
            self.get_logger().info(
                f"utterance {event.duration_s:.2f} s -> {decision.decision} "
                f"(nearest '{decision.nearest_word}' at {decision.distance:.2f}), "
                f"output {np.round(decision.output, 2).tolist()}, "
                f"{inference_ms:.1f} ms model, {latency_ms:.1f} ms latency, "
                f"{age_s * 1000:.0f} ms after the speech ended"
                + (" (committed early)" if early else ""))
        return True

    def publish_diagnostics(self) -> None:
        """Counters and latency percentiles on /diagnostics."""
        status = DiagnosticStatus()
        status.name = "traj_cnn"
        status.hardware_id = self.model_path
        rejected = sum(v for k, v in self.counters.items() if k.startswith("rejected"))
        if self.counters["callback_errors"] > self._reported_errors:
            self._reported_errors = self.counters["callback_errors"]
            self._last_fault = time.monotonic()
        hold_s = self.live.values["diagnostics_warn_hold_s"]
        recent = time.monotonic() - self._last_fault < hold_s
        status.level = DiagnosticStatus.WARN if recent else DiagnosticStatus.OK
        status.message = (f"{self.counters['decisions']} decisions, {rejected} chunks rejected, "
                          f"{self.counters['seq_gaps']} seq gaps"
                          + (f" (a fault within the last {hold_s:g} s)" if recent else ""))
        values = {k: str(v) for k, v in self.counters.items()}
        values["speaker_gate"] = "on" if self.gate is not None else "off"
        for name, stats in (("latency_ms", self.latency), ("inference_ms", self.inference),
                            ("speaker_gate_ms", self.gate_time),
                            ("frontend_ms", self.frontend_time)):
            values[f"{name}.p50"] = f"{stats.percentile(50):.2f}"
            values[f"{name}.p95"] = f"{stats.percentile(95):.2f}"
            values[f"{name}.n"] = str(len(stats))
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        array.status = [status]
        self.diag_pub.publish(array)


def main(args: list[str] | None = None) -> int:
    """Spin until Ctrl-C; a bad model or parameter exits with status 2."""
    return run_node(TrajCnnNode, "traj_cnn", (TrajCnnError,), args=args)


if __name__ == "__main__":
    sys.exit(main())
