"""`audio_capture_node`: a microphone or WAV files published as hand_msgs/AudioChunk.

The paper's first block. Source ``mic`` captures a PortAudio device; source ``file``
replays WAV files, paced like a microphone or as fast as possible. Either way every
block goes through :class:`~audio_capture.capture_pipeline.CapturePipeline` (linear map
to int16, mono, anti-aliased resampling to ``output_rate``, fixed ``chunk_ms`` chunks)
and is published on ``/audio/chunks``: ``seq`` one more per chunk, a jump where audio
was lost, ``header.stamp`` the wall-clock capture time of the chunk's first sample.

Threads: the PortAudio callback only queues blocks (see mic_source); one capture thread
converts and publishes; the executor thread runs the ``/diagnostics`` timer.

See docs/parameters.md#audio_capture for the QoS and why, the diagnostics counters,
device errors and exit statuses.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import threading
from typing import Any

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from hand_msgs.msg import AudioChunk
from node_common.graph_qos import AUDIO_QOS, EVENT_QOS
from node_common.hand_graph import AUDIO_TOPIC, DIAGNOSTICS_TOPIC
from node_common.parameters import Param, undeclared_overrides
from node_common.spinning import run_node
from rclpy.duration import Duration
from rclpy.exceptions import ParameterException
from rclpy.node import Node
from rclpy.task import Future

from audio_capture.capture_error import AudioCaptureError
from audio_capture.capture_pipeline import CapturePipeline
from audio_capture.chunker import NS_PER_S, Chunk
from audio_capture.mic_source import SAMPLE_FORMATS, MicSource, rescan_devices
from audio_capture.wav_source import WavFileSource

LOG_THROTTLE_S = 5.0

PARAMETERS: dict[str, tuple[Any, str]] = {
    "source": ("mic", "where audio comes from: 'mic' (a PortAudio device) or 'file' (WAVs)"),
    "device": ("", "mic: device name (exact, or a unique substring) or index; '' = default"),
    "input_rate": (0, "mic: capture rate in Hz; 0 = the device's default rate"),
    "channels": (1, "mic: channels to capture"),
    "channel_select": (-1, "channel to publish (0-based); -1 = mix all channels down"),
    "sample_format": ("int16", f"mic: device sample format, one of {', '.join(SAMPLE_FORMATS)}"),
    "block_ms": (20.0, "capture/read block length in ms (PortAudio block size)"),
    "chunk_ms": (100.0, "length of each published AudioChunk in ms"),
    "output_rate": (16000, "sample rate of the published audio in Hz (the paper: 16000)"),
    "file": ("", "file: a WAV path, a folder of WAVs, or a comma-separated list"),
    "realtime": (True, "file: pace the replay by the wall clock like a microphone"),
    "loop": (False, "file: start again after the last file, forever"),
    "wait_for_subscribers": (0, "file: wait for this many subscribers before replaying"),
    "wait_for_node": ("", "file: also wait until this node (e.g. traj_cnn) subscribes and "
                          "every discovered subscriber is matched; '' = any subscriber"),
    "queue_ms": (2000.0, "mic: audio buffered between the callback and the publisher, ms"),
    "stall_timeout_s": (2.0, "mic: no audio for this long means the device is gone"),
    "on_device_error": ("retry", "missing/vanished device: 'retry' or 'exit' (status 1)"),
    "retry_interval_s": (2.0, "seconds between attempts to reopen a missing device"),
    "diagnostics_period_s": (1.0, "period of the /diagnostics counters in seconds"),
    "frame_id": ("microphone", "header.frame_id of published chunks"),
}


# Allowed values (shown by `ros2 param describe`, checked at start; all are read-only).
RANGES: dict[str, tuple[float, float]] = {
    "input_rate": (0, 384000), "channels": (1, 64), "channel_select": (-1, 63),
    "block_ms": (1.0, 1000.0), "chunk_ms": (10.0, 2000.0), "output_rate": (8000, 192000),
    "wait_for_subscribers": (0, 100), "queue_ms": (10.0, 60000.0),
    "stall_timeout_s": (0.1, 600.0), "retry_interval_s": (0.05, 600.0),
    "diagnostics_period_s": (0.05, 3600.0),
}
CHOICES: dict[str, tuple[str, ...]] = {
    "source": ("mic", "file"), "on_device_error": ("retry", "exit"),
    "sample_format": tuple(SAMPLE_FORMATS),
}


def _spec(name: str) -> Param:
    default, text = PARAMETERS[name]
    return Param(default, text, RANGES.get(name), CHOICES.get(name))


def _coerce(name: str, value: Any, kind: type) -> Any:
    """Accept what a command line naturally gives (2 for 2.0, 1 for '1') and no more."""
    if kind is bool and isinstance(value, bool):
        return value
    if kind is int and isinstance(value, int) and not isinstance(value, bool):
        return value
    if kind is int and isinstance(value, float) and value.is_integer():
        return int(value)
    if kind is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if kind is str and isinstance(value, (str, int)) and not isinstance(value, bool):
        return str(value)
    example = PARAMETERS[name][0]
    example = str(example).lower() if isinstance(example, bool) else example
    raise AudioCaptureError(
        f"parameter {name} must be {kind.__name__}, got {value!r}; e.g. -p {name}:={example}"
    )


def _check_choices(cfg: dict[str, Any]) -> None:
    """Refuse settings no source or pipeline would catch, before anything starts."""
    if cfg["source"] not in ("mic", "file"):
        raise AudioCaptureError(f"source {cfg['source']!r} is unknown; use mic or file")
    if cfg["on_device_error"] not in ("retry", "exit"):
        raise AudioCaptureError(
            f"on_device_error {cfg['on_device_error']!r} is unknown; use retry or exit"
        )
    if cfg["sample_format"] not in SAMPLE_FORMATS:
        raise AudioCaptureError(f"sample_format {cfg['sample_format']!r} is unknown; use one "
                                f"of {', '.join(SAMPLE_FORMATS)}")
    if cfg["output_rate"] <= 0 or cfg["input_rate"] < 0:
        raise AudioCaptureError(
            "output_rate must be a positive rate such as 16000, input_rate 0 (device "
            "default) or a positive rate"
        )
    if cfg["channel_select"] < -1:
        raise AudioCaptureError("channel_select must be -1 (mix down) or a channel index")
    if min(cfg["retry_interval_s"], cfg["diagnostics_period_s"], cfg["block_ms"]) <= 0:
        raise AudioCaptureError(
            "retry_interval_s, diagnostics_period_s and block_ms must be positive"
        )


class AudioCaptureNode(Node):
    """Publishes one audio source as AudioChunks and its health on /diagnostics."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("audio_capture", **kwargs)
        self.config = self._declare_parameters()
        cfg = self.config
        _check_choices(cfg)
        self.pipeline = CapturePipeline(cfg["output_rate"], cfg["chunk_ms"], cfg["channel_select"])
        self.mic: MicSource | None = None
        self.wav: WavFileSource | None = None
        if cfg["source"] == "file":
            self.wav = WavFileSource(
                cfg["file"], cfg["block_ms"], cfg["realtime"], cfg["loop"], cfg["channel_select"]
            )
        else:
            self.mic = MicSource(
                cfg["device"], cfg["input_rate"], cfg["channels"], cfg["block_ms"],
                cfg["sample_format"], cfg["queue_ms"], cfg["stall_timeout_s"],
            )
        self.chunk_pub = self.create_publisher(AudioChunk, AUDIO_TOPIC, AUDIO_QOS)
        self.diag_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, EVENT_QOS)
        self.create_timer(cfg["diagnostics_period_s"], self.publish_diagnostics)
        self.finished = Future()
        self.exit_code = 0
        self.chunks_published = 0
        self.device_error: str | None = None
        self.device_label = ""
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._capture, name="audio_capture", daemon=True)
        self._reported: dict[str, int] = {}
        self._logged: dict[str, int] = {}

    def _declare_parameters(self) -> dict[str, Any]:
        config: dict[str, Any] = {}
        for name, (default, _text) in PARAMETERS.items():
            # Dynamic typing so `-p chunk_ms:=50` (an int) or `-p device:=2` is not a
            # type error; _coerce then accepts exactly the natural spellings.
            spec = _spec(name)
            descriptor = spec.descriptor()
            descriptor.dynamic_typing = True
            try:
                raw = self.declare_parameter(name, default, descriptor).value
            except ParameterException:
                raise AudioCaptureError(f"parameter {name} must be {spec.constraint()}; e.g. "
                                        f"-p {name}:={default}") from None
            value = _coerce(name, raw, type(default))
            problem = spec.problem(value)
            if problem and name not in CHOICES:  # choices: _check_choices names the fix
                raise AudioCaptureError(f"parameter {name}: {problem}; e.g. -p {name}:="
                                        f"{default}")
            config[name] = value
        problem = undeclared_overrides(self)
        if problem:
            raise AudioCaptureError(problem)
        return config

    # -- lifecycle ------------------------------------------------------------------

    def start(self) -> None:
        """Start the capture thread."""
        self._thread.start()

    def stop(self) -> None:
        """Stop capturing and wait for the capture thread."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)
        if self.mic is not None:
            self.mic.close()

    def _finish(self, code: int) -> None:
        self.exit_code = code
        if not self.finished.done():
            self.finished.set_result(code)

    def _capture(self) -> None:
        code = 1
        try:
            if self.wav is not None:
                self._replay_files(self.wav)
            else:
                self._capture_mic(self.mic)
            code = 0
        except AudioCaptureError as err:
            self.get_logger().fatal(str(err))
        except Exception as err:  # a bug: report it once, then let main() exit
            self.get_logger().fatal(f"capture failed: {type(err).__name__}: {err}")
            raise
        finally:
            if self.mic is not None and not self.mic.close():
                self.get_logger().fatal(self._hung_message())
                code = 1
            self._finish(code)

    def _hung_message(self) -> str:
        return (f"device {self.device_label or repr(self.config['device'])} did not close (its "
                "driver is stuck in a read); exiting so the node can be restarted")

    # -- sources --------------------------------------------------------------------

    def _subscribers_ready(self) -> bool:
        """Whether a file replay may start: ``wait_for_subscribers`` matched, and with
        ``wait_for_node`` that node among the topic's subscribers and every discovered
        subscriber matched. Why: a monitor or `topic echo` already on the topic would
        satisfy a bare count while the model's own subscription is still being
        discovered, and the first word would be spoken into the void."""
        cfg = self.config
        matched = self.chunk_pub.get_subscription_count()
        if matched < cfg["wait_for_subscribers"]:
            return False
        if not cfg["wait_for_node"]:
            return True
        found = self.get_subscriptions_info_by_topic(self.chunk_pub.topic_name)
        return (any(info.node_name == cfg["wait_for_node"] for info in found)
                and matched >= len(found))

    def _replay_files(self, source: WavFileSource) -> None:
        cfg = self.config
        if cfg["wait_for_node"]:
            self.get_logger().info(f"file replay waits for {cfg['wait_for_node']} to "
                                   f"subscribe to {self.chunk_pub.topic_name}")
        while not self._subscribers_ready():
            if self._stop.wait(0.05):
                return
        names = ", ".join(str(r.path) for r in source.readers[:3])
        more = f" (+{len(source.readers) - 3} more)" if len(source.readers) > 3 else ""
        self.device_label = names + more
        self.get_logger().info(
            f"replaying {len(source.readers)} file(s), {source.duration_s:.2f} s: {names}{more}"
            f" ({'real time' if source.realtime else 'as fast as possible'}"
            f"{', looping' if source.loop else ''}) -> {self.pipeline.output_rate} Hz"
        )
        for block in source.blocks(self._stop):
            self._publish(self.pipeline.push(block))
            self._log_losses()
        if self._stop.is_set():
            return
        self._publish(self.pipeline.finish())
        self.chunk_pub.wait_for_all_acked(Duration(seconds=2.0))
        self.get_logger().info(f"replay finished: {self.chunks_published} chunks published")

    def _capture_mic(self, mic: MicSource) -> None:
        cfg = self.config
        failures = 0
        gap_before_next = False
        while not self._stop.is_set():
            try:
                device = mic.open()
                self.device_label = f"{device.index} {device.name!r}"
                self.device_error = None
                self.get_logger().info(
                    f"capturing device {device.index} {device.name!r} at {mic.sample_rate} Hz, "
                    f"{mic.channels} ch, {mic.sample_format}, {mic.block_frames}-frame blocks "
                    f"-> {self.pipeline.output_rate} Hz, {cfg['chunk_ms']:g} ms chunks"
                )
                failures = 0
                for block in mic.blocks(self._stop):
                    if gap_before_next:
                        block = dataclasses.replace(block, discontinuity=True)
                        gap_before_next = False
                    self._publish(self.pipeline.push(block))
                    self._log_losses()
            except AudioCaptureError as mic_err:
                # The node's own alternative; `record` and the demo name theirs.
                err = AudioCaptureError(f"{mic_err} (or replay WAV files: source:=file)")
                gap_before_next = True
                self.device_error = str(err)
                if cfg["on_device_error"] == "exit":
                    raise err from None
                if not mic.close():
                    raise err from None  # the driver is stuck: no retry can work here
                if failures == 0:
                    self.get_logger().error(
                        f"{err} (retrying every {cfg['retry_interval_s']:g} s)"
                    )
                else:
                    self.get_logger().warning(
                        f"still no audio device after {failures} retries: {err}",
                        throttle_duration_sec=max(LOG_THROTTLE_S, 5 * cfg["retry_interval_s"]),
                    )
                failures += 1
                if self._stop.wait(cfg["retry_interval_s"]):
                    return
                rescan_devices(mic.backend)

    # -- publishing -----------------------------------------------------------------

    def _publish(self, chunks: list[Chunk]) -> None:
        frame_id = self.config["frame_id"]
        for chunk in chunks:
            msg = AudioChunk()
            msg.header.stamp = Time(
                sec=chunk.first_sample_ns // NS_PER_S, nanosec=chunk.first_sample_ns % NS_PER_S
            )
            msg.header.frame_id = frame_id
            msg.seq = chunk.seq & 0xFFFFFFFF
            msg.sample_rate = chunk.sample_rate
            msg.channels = 1
            msg.samples = chunk.samples
            try:
                self.chunk_pub.publish(msg)
            except Exception:
                if self.context.ok():
                    raise
                self._stop.set()  # Ctrl-C / SIGTERM shut ROS down under us: just stop
                return
            self.chunks_published += 1

    def counters(self) -> dict[str, int]:
        """Health counters since start."""
        mic = self.mic
        return {
            "chunks_published": self.chunks_published,
            "dropped_chunks": self.pipeline.dropped_chunks,
            "input_overflows": mic.input_overflows if mic else 0,
            "dropped_blocks": mic.dropped_blocks if mic else 0,
            "clipped_samples": self.pipeline.clipped_samples,
        }

    def _log_losses(self) -> None:
        counters = self.counters()
        for name in ("input_overflows", "dropped_blocks", "clipped_samples"):
            if counters[name] > self._logged.get(name, 0):
                self._logged[name] = counters[name]
                self.get_logger().warning(
                    f"audio trouble: {name} = {counters[name]} so far "
                    "(see /diagnostics; overflows/drops: the host is too slow or busy, "
                    "clipping: lower the input gain)",
                    throttle_duration_sec=LOG_THROTTLE_S,
                )

    def publish_diagnostics(self) -> None:
        """Timer: one DiagnosticStatus with the counters; WARN when any loss grew."""
        counters = self.counters()
        grew = [
            name for name in ("dropped_chunks", "input_overflows", "dropped_blocks",
                              "clipped_samples")
            if counters[name] > self._reported.get(name, 0)
        ]
        self._reported = counters
        status = DiagnosticStatus()
        status.name = f"{self.get_name()}: audio source"
        status.hardware_id = self.device_label or str(self.config["device"] or "default")
        if self.device_error:
            status.level, status.message = DiagnosticStatus.ERROR, self.device_error
        elif self.finished.done():
            status.level, status.message = DiagnosticStatus.OK, "source finished"
        elif grew:
            status.level = DiagnosticStatus.WARN
            status.message = "audio lost or clipped since last report: " + ", ".join(grew)
        else:
            status.level, status.message = DiagnosticStatus.OK, "capturing"
        values = {
            **counters,
            "source": self.config["source"],
            "output_rate": self.pipeline.output_rate,
            "chunk_ms": self.config["chunk_ms"],
        }
        if self.mic is not None:
            values["input_rate"] = self.mic.sample_rate
            values["queued_blocks"] = self.mic.queued_blocks
        elif self.wav is not None and self.wav.current_path is not None:
            values["file"] = str(self.wav.current_path)
        status.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        msg = DiagnosticArray()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.status = [status]
        self.diag_pub.publish(msg)


def main(args: list[str] | None = None) -> int:
    """Run the node until the source ends, a fatal error, or Ctrl-C; return the status."""
    built: list[AudioCaptureNode] = []

    def make_node() -> AudioCaptureNode:
        built.append(AudioCaptureNode())
        return built[-1]

    code = run_node(make_node, "audio_capture", (AudioCaptureError,), args=args)
    node = built[0] if built else None
    if node is not None and node.mic is not None and node.mic.hung:
        # PortAudio's exit handler would wait forever for the stuck stream.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


if __name__ == "__main__":
    sys.exit(main())
