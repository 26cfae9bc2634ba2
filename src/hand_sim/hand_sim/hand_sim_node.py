"""ROS 2 adapter around the simulated hand: `ros2 run hand_sim hand_sim_node`.

Subscribes ``/hand/motor_command`` (std_msgs/Float32MultiArray, five normalised actuator
commands in [-1, 1], thumb..pinky), integrates the first-order finger plant
(:mod:`hand_sim.plant`) at ``rate_hz`` with the measured loop period, and publishes
``/hand/joint_states`` (sensor_msgs/JointState: names thumb..pinky, positions in [0, 1],
velocities per second).

Safety behaviour mirrors a real driver board: a command older than
``command_timeout_s`` (the driver died or its link broke) decays the actuators to zero
with time constant ``stale_decay_s``, so the hand relaxes instead of holding the last
voltage. Malformed commands (not five finite numbers) are rejected, logged at a rate
limit and counted; out-of-range values are clamped to [-1, 1] and counted. No exception
in a callback ends the node. Parameters and QoS: docs/parameters.md#hand_sim.
"""

from __future__ import annotations

import math
import sys
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from node_common.graph_qos import COMMAND_QOS, EVENT_QOS, STATE_QOS
from node_common.guards import Throttle, guarded
from node_common.hand_graph import (
    DIAGNOSTICS_TOPIC,
    FINGER_NAMES,
    JOINT_STATES_TOPIC,
    MOTOR_COMMAND_TOPIC,
)
from node_common.parameters import LiveParameters, Param, declare_all
from node_common.spinning import run_node
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float32MultiArray

from hand_sim.errors import HandSimError
from hand_sim.plant import FingerPlantParams, FirstOrderHand, tau_for_full_close

PARAMETERS: dict[str, Param] = {
    "rate_hz": Param(200.0, "integration and publish rate", (1.0, 2000.0)),
    "command_timeout_s": Param(0.2, "a command older than this is stale: actuators decay",
                               (0.005, 10.0), live=True),
    "stale_decay_s": Param(0.05, "time constant of the decay of stale actuator commands",
                           (0.001, 10.0), live=True),
    "full_close_s": Param(0.8, "open-to-closed time at full command", (0.01, 60.0)),
    "gain": Param(1.25, "static gain K of tau*dx/dt = -x + K*u", (0.01, 100.0)),
    "tau_s": Param(0.0, "time constant; 0 = derived from full_close_s and gain", (0.0, 60.0)),
    "dead_time_s": Param(0.0, "actuator dead time", (0.0, 5.0)),
    "friction_band": Param(0.0, "Coulomb-like dead band (position)", (0.0, 0.5)),
    "noise_std": Param(0.0, "measurement noise std (position units)", (0.0, 0.5)),
    "adc_bits": Param(16, "sensor ADC resolution; 0 = no quantisation", (0, 32)),
    "initial_positions": Param([0.0] * 5, "finger positions at start (thumb..pinky)",
                               (0.0, 1.0)),
    "seed": Param(0, "noise seed", (0, 2 ** 31 - 1)),
}


class HandSimNode(Node):
    """Integrates the simulated hand and publishes its joint states."""

    def __init__(self, **kwargs) -> None:
        super().__init__("hand_sim", **kwargs)
        cfg = declare_all(self, PARAMETERS)
        self.rate_hz = cfg["rate_hz"]
        self.command_timeout_s = cfg["command_timeout_s"]
        self.stale_decay_s = cfg["stale_decay_s"]
        gain = cfg["gain"]
        params = FingerPlantParams(
            tau_s=cfg["tau_s"] if cfg["tau_s"] > 0 else tau_for_full_close(
                cfg["full_close_s"], gain),
            gain=gain,
            dead_time_s=cfg["dead_time_s"],
            friction_band=cfg["friction_band"],
            noise_std=cfg["noise_std"],
            adc_bits=cfg["adc_bits"] or None,
        )
        self.hand = FirstOrderHand(params, positions=cfg["initial_positions"], seed=cfg["seed"])
        self.commands = [0.0] * 5
        self.last_command_time: float | None = None
        self.stale = True
        self.counters = {"commands": 0, "rejected": 0, "clamped": 0, "stale_events": 0,
                         "callback_errors": 0}
        self._throttle = Throttle(1.0)

        self.state_pub = self.create_publisher(JointState, JOINT_STATES_TOPIC, STATE_QOS)
        self.diag_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, EVENT_QOS)
        self.create_subscription(Float32MultiArray, MOTOR_COMMAND_TOPIC,
                                 guarded(self, self.on_command, self.counters), COMMAND_QOS)
        self._last_step = time.monotonic()
        self.create_timer(1.0 / self.rate_hz, guarded(self, self.on_step, self.counters,
                                                      on_error=self._relax))
        self.create_timer(1.0, guarded(self, self.publish_diagnostics, self.counters))
        self.live = LiveParameters(self, PARAMETERS, cfg, lambda _cfg: None, self._apply_params)
        self.get_logger().info(
            f"simulating 5 fingers: tau {params.tau_s:.3f} s, gain {params.gain}, "
            f"full close {params.full_close_s:.2f} s, {self.rate_hz:.0f} Hz")

    def _apply_params(self, cfg: dict, _changed: set[str]) -> None:
        """The live timeouts (their ranges are all the validation they need)."""
        self.command_timeout_s = cfg["command_timeout_s"]
        self.stale_decay_s = cfg["stale_decay_s"]

    def _relax(self) -> None:
        self.commands = [0.0] * 5

    def on_command(self, msg: Float32MultiArray) -> None:
        """Validate and store a motor command; malformed ones are rejected."""
        values = list(msg.data)
        if len(values) != 5 or not all(math.isfinite(v) for v in values):
            self.counters["rejected"] += 1
            if self._throttle.ready("rejected"):
                self.get_logger().warn(
                    f"rejected motor command {values[:8]}: need 5 finite values (thumb..pinky)")
            return
        clamped = [min(1.0, max(-1.0, v)) for v in values]
        if clamped != values:
            self.counters["clamped"] += 1
        self.commands = clamped
        self.counters["commands"] += 1
        self.last_command_time = time.monotonic()
        if self.stale:
            self.stale = False
            self.get_logger().info("motor commands arriving")

    def on_step(self) -> None:
        """Advance the plant by the measured period and publish the joint states."""
        now = time.monotonic()
        dt = now - self._last_step
        self._last_step = now
        if dt <= 0.0:
            return
        dt = min(dt, 0.1)  # a stalled process must not teleport the fingers
        fresh = (self.last_command_time is not None
                 and now - self.last_command_time <= self.command_timeout_s)
        if not fresh:
            if not self.stale and self.last_command_time is not None:
                self.counters["stale_events"] += 1
                self.get_logger().warn(
                    f"no motor command for {self.command_timeout_s} s: actuators decay to 0")
            self.stale = True
            decay = math.exp(-dt / self.stale_decay_s)
            self.commands = [u * decay for u in self.commands]
        try:
            self.hand.step(self.commands, dt)
        except HandSimError as err:  # cannot happen with validated commands; stay safe
            self.get_logger().error(f"plant step failed: {err}; relaxing")
            self.commands = [0.0] * 5
            return
        msg = JointState()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.name = list(FINGER_NAMES)
        msg.position = [float(x) for x in self.hand.measure()]
        msg.velocity = [float(v) for v in self.hand.velocities_per_s]
        msg.effort = [float(u) for u in self.commands]
        self.state_pub.publish(msg)

    def publish_diagnostics(self) -> None:
        """Counters and the stale state on /diagnostics."""
        status = DiagnosticStatus()
        status.name = "hand_sim"
        status.hardware_id = "simulated_hand"
        status.level = DiagnosticStatus.WARN if self.stale else DiagnosticStatus.OK
        status.message = "no fresh motor command: relaxing" if self.stale else "running"
        status.values = [KeyValue(key=k, value=str(v)) for k, v in self.counters.items()]
        status.values += [KeyValue(key=f"position.{n}", value=f"{x:.4f}")
                          for n, x in zip(FINGER_NAMES, self.hand.positions, strict=True)]
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        array.status = [status]
        self.diag_pub.publish(array)


def main(args: list[str] | None = None) -> int:
    """Spin the simulator until Ctrl-C; a bad parameter exits with status 2."""
    return run_node(HandSimNode, "hand_sim", (HandSimError,), args=args)


if __name__ == "__main__":
    sys.exit(main())
