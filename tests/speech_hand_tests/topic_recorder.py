"""Record the hand's topics as JSON lines: the observer a test runs inside a namespace.

A test process outside a network namespace cannot see DDS traffic inside it, so this
runs there (``ip netns exec NS python -m speech_hand_tests.topic_recorder OUT``) and
writes every message, with its wall-clock receive time (one clock for all namespaces of
the machine), to OUT, one JSON object a line, flushed as it goes. ``RecordingFile``
reads it back.

Kinds: ``joints`` (positions), ``traj`` (trajectory data), ``ctrl`` (the driver's target,
setpoint, output and safe state), ``motor`` (commands), ``diag`` (status name, message,
values), ``utt`` (traj_cnn's decision, stamped when it was made), ``graph`` (every
0.25 s: publishers and other subscribers this host sees on /hand/trajectory).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path


def main(argv: list[str] | None = None) -> None:
    """Subscribe and write until SIGINT/SIGTERM."""
    import signal

    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from hand_msgs.msg import FingerControllerState, UtteranceEvent
    from rclpy.executors import ExternalShutdownException
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float32MultiArray

    args = sys.argv[1:] if argv is None else argv
    out = open(args[0], "w", buffering=1)  # noqa: SIM115 - lives as long as the process
    reliable = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    rclpy.init()
    signal.signal(signal.SIGTERM, lambda *_: rclpy.try_shutdown())
    node = rclpy.create_node("topic_recorder", start_parameter_services=False)

    def write(kind: str, **fields) -> None:
        out.write(json.dumps({"t": time.time(), "k": kind, **fields}) + "\n")

    def stamp(s) -> float:
        return s.sec + s.nanosec * 1e-9

    node.create_subscription(JointState, "/hand/joint_states", lambda m: write(
        "joints", pos=list(m.position)), reliable)
    node.create_subscription(Float32MultiArray, "/hand/trajectory", lambda m: write(
        "traj", data=list(m.data)), reliable)
    node.create_subscription(Float32MultiArray, "/hand/motor_command", lambda m: write(
        "motor", data=list(m.data)), reliable)
    node.create_subscription(FingerControllerState, "/hand/controller_state", lambda m: write(
        "ctrl", target=list(m.trajectory), setpoint=list(m.setpoint), output=list(m.output),
        safe=bool(m.safe_state)), reliable)
    node.create_subscription(UtteranceEvent, "/traj_cnn/utterance", lambda m: write(
        "utt", stamp=stamp(m.header.stamp), decision=m.decision, word=m.nearest_word,
        published=list(m.published)), reliable)

    def on_diag(m: DiagnosticArray) -> None:
        for s in m.status:
            write("diag", name=s.name, message=s.message,
                  values={kv.key: kv.value for kv in s.values})

    node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, reliable)
    node.create_timer(0.25, lambda: write(
        "graph", trajectory_publishers=node.count_publishers("/hand/trajectory"),
        trajectory_subscribers=node.count_subscribers("/hand/trajectory") - 1))
    write("ready")
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        out.close()
        node.destroy_node()
        rclpy.try_shutdown()


class RecordingFile:
    """What a topic_recorder wrote so far, re-read on each ``refresh``."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._offset = 0
        self._partial = ""
        self.rows: dict[str, list[dict]] = {}

    def refresh(self) -> RecordingFile:
        """Read the lines written since the last call."""
        if not self.path.exists():
            return self
        with open(self.path) as f:
            f.seek(self._offset)
            text = f.read()
            self._offset = f.tell()
        text = self._partial + text
        lines = text.split("\n")
        self._partial = lines.pop()
        for line in lines:
            if line:
                row = json.loads(line)
                self.rows.setdefault(row["k"], []).append(row)
        return self

    def of(self, kind: str, since: float = float("-inf")) -> list[dict]:
        """Rows of ``kind`` received at or after ``since``."""
        return [r for r in self.rows.get(kind, []) if r["t"] >= since]

    def last(self, kind: str) -> dict | None:
        """The newest row of ``kind``."""
        rows = self.rows.get(kind)
        return rows[-1] if rows else None

    def wait_until(self, predicate, timeout_s: float, interval_s: float = 0.05) -> bool:
        """Refresh and test ``predicate(self)`` until true or ``timeout_s`` passes."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if predicate(self.refresh()):
                return True
            time.sleep(interval_s)
        return bool(predicate(self.refresh()))


if __name__ == "__main__":
    main()
