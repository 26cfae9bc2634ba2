"""Watch the running graph from outside: what the demo prints and the graph tests assert.

A plain rclpy node spun in a background thread that records, with receive times, every
trajectory, joint state, utterance event and diagnostics status, plus the first audio
chunk's stamp (the moment a replayed file started).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from hand_msgs.msg import AudioChunk, UtteranceEvent
from node_common.hand_graph import (
    AUDIO_TOPIC,
    DIAGNOSTICS_TOPIC,
    JOINT_STATES_TOPIC,
    MOTOR_COMMAND_TOPIC,
    TRAJECTORY_TOPIC,
    UTTERANCE_TOPIC,
)
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float32MultiArray

RELIABLE = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)


def stamp_s(stamp) -> float:
    """builtin_interfaces/Time -> seconds."""
    return stamp.sec + stamp.nanosec * 1e-9


@dataclass
class Recording:
    """Everything seen so far; times are wall-clock seconds (time.time()); joint states
    at their header stamps."""

    trajectories: list[tuple[float, list[float]]] = field(default_factory=list)
    motor_commands: list[tuple[float, list[float]]] = field(default_factory=list)
    joint_states: list[tuple[float, list[float]]] = field(default_factory=list)
    events: list[tuple[float, UtteranceEvent]] = field(default_factory=list)
    diagnostics: dict[str, dict[str, str]] = field(default_factory=dict)
    diagnostic_levels: dict[str, int] = field(default_factory=dict)
    diagnostic_messages: dict[str, str] = field(default_factory=dict)
    first_audio_stamp_s: float | None = None  # capture time of the stream's sample 0
    audio_chunks: int = 0


class GraphMonitor:
    """Subscribe to the graph's topics in a background thread."""

    def __init__(self, name: str = "speech_hand_monitor", audio: bool = True) -> None:
        self._owns_context = not rclpy.ok()
        if self._owns_context:
            rclpy.init()
        self.node = rclpy.create_node(name, start_parameter_services=False)
        self.rec = Recording()
        self.lock = threading.Lock()
        n = self.node
        n.create_subscription(Float32MultiArray, TRAJECTORY_TOPIC, self._on_traj, RELIABLE)
        n.create_subscription(
            Float32MultiArray, MOTOR_COMMAND_TOPIC, self._on_motor, RELIABLE)
        n.create_subscription(JointState, JOINT_STATES_TOPIC, self._on_joints, RELIABLE)
        n.create_subscription(UtteranceEvent, UTTERANCE_TOPIC, self._on_event, RELIABLE)
        n.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, self._on_diag, RELIABLE)
        if audio:
            n.create_subscription(AudioChunk, AUDIO_TOPIC, self._on_audio, RELIABLE)
        self._executor = SingleThreadedExecutor()
        self._executor.add_node(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        from rclpy.executors import ExternalShutdownException

        try:
            while not self._stop.is_set():
                self._executor.spin_once(timeout_sec=0.05)
        except ExternalShutdownException:  # Ctrl-C shut the context down: just stop
            pass
        except Exception:
            # Ctrl-C can also shut the context down between the executor's own check and
            # its wait set, which then fails with an RCLError ("the given context is not
            # valid"): the same stop. Anything while the context is alive is a real error.
            if self.node.context.ok():
                raise

    def _on_traj(self, msg: Float32MultiArray) -> None:
        with self.lock:
            self.rec.trajectories.append((time.time(), list(msg.data)))

    def _on_motor(self, msg: Float32MultiArray) -> None:
        with self.lock:
            self.rec.motor_commands.append((time.time(), list(msg.data)))

    def _on_joints(self, msg: JointState) -> None:
        # at the hand's own stamp: 200 Hz can queue behind this executor, and receipt time
        # would draw the fingers moving later than they did
        stamped = stamp_s(msg.header.stamp)
        with self.lock:
            self.rec.joint_states.append((stamped or time.time(), list(msg.position)))

    def _on_event(self, msg: UtteranceEvent) -> None:
        with self.lock:
            self.rec.events.append((time.time(), msg))

    def _on_diag(self, msg: DiagnosticArray) -> None:
        with self.lock:
            for status in msg.status:
                self.rec.diagnostics[status.name] = {kv.key: kv.value for kv in status.values}
                self.rec.diagnostic_levels[status.name] = int.from_bytes(
                    status.level, "little") if isinstance(status.level, bytes) else int(
                    status.level)
                self.rec.diagnostic_messages[status.name] = status.message

    def _on_audio(self, msg: AudioChunk) -> None:
        with self.lock:
            self.rec.audio_chunks += 1
            if self.rec.first_audio_stamp_s is None and msg.sample_rate and msg.channels:
                # Discovery may hide the first chunks from us: count back by seq to the
                # capture time of the stream's first sample.
                chunk_s = len(msg.samples) / msg.channels / msg.sample_rate
                self.rec.first_audio_stamp_s = stamp_s(msg.header.stamp) - msg.seq * chunk_s

    def subscribers(self, topic: str) -> int:
        """How many subscriptions the graph has on ``topic`` (this monitor's excluded)."""
        mine = 1 if topic in (AUDIO_TOPIC, TRAJECTORY_TOPIC, JOINT_STATES_TOPIC,
                              UTTERANCE_TOPIC, DIAGNOSTICS_TOPIC, MOTOR_COMMAND_TOPIC) else 0
        return self.node.count_subscribers(topic) - mine

    def wait_until(self, predicate, timeout_s: float, interval_s: float = 0.05) -> bool:
        """Poll ``predicate(recording)`` under the lock until true or timeout."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                if predicate(self.rec):
                    return True
            time.sleep(interval_s)
        with self.lock:
            return bool(predicate(self.rec))

    def close(self) -> None:
        """Stop spinning and destroy the node."""
        self._stop.set()
        self._thread.join(timeout=2)
        self._executor.remove_node(self.node)
        self.node.destroy_node()
        if self._owns_context:
            rclpy.try_shutdown()
