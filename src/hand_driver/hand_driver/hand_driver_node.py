"""ROS 2 adapter of the low-level controller: `ros2 run hand_driver hand_driver_node`.

Every cycle (``rate_hz``, default 100 Hz, with the measured period as the PID's sample
time) it takes the newest accepted trajectory on ``/hand/trajectory``, limits it per
finger, smooths the stair through the setpoint profile, runs the five PIDs against the
measured positions and applies the commands: backend ``sim`` publishes
``/hand/motor_command`` and reads hand_sim's ``/hand/joint_states``; backend ``i2c``
writes the DACs and reads the ADCs of ``board_file`` (or hand_sim's emulated boards,
``i2c_bus: emulated``) and itself publishes ``/hand/joint_states``. It also publishes
``/hand/controller_state`` for tuning and status on ``/diagnostics``.

Threads: the control loop runs in its own thread on absolute deadlines; the executor
serves the inputs, parameters and diagnostics, so neither delays the other.
The safety rules are in :class:`HandDriverNode` and docs/safety.md; parameters and QoS
in docs/parameters.md#hand_driver.
"""

from __future__ import annotations

import math
import re
import sys
import threading
import time
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from hand_msgs.msg import FingerControllerState
from node_common.graph_qos import COMMAND_QOS, EVENT_QOS, STATE_QOS
from node_common.guards import Throttle, guarded
from node_common.hand_graph import (
    CONTROLLER_STATE_TOPIC,
    DIAGNOSTICS_TOPIC,
    FINGER_NAMES,
    JOINT_STATES_TOPIC,
    MOTOR_COMMAND_TOPIC,
    TRAJECTORY_TOPIC,
)
from node_common.parameters import LiveParameters, Param, declare_all
from node_common.spinning import run_node
from rclpy.duration import Duration
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.qos import LivelinessPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float32MultiArray

from hand_driver.errors import HandDriverError
from hand_driver.pid import DEFAULT_GAINS, HandPid, PidGains, gains_from_mapping
from hand_driver.sender_subscription import SenderSubscription
from hand_driver.setpoint_profile import HandSetpointProfile, ProfileLimits

# Data comes from a subscription every publisher matches (the default QoS of
# `ros2 topic pub` and of rclpy offers an infinite liveliness lease). A second,
# best-effort subscription requests the 1 s lease only to watch liveliness: it matches
# the publishers that offer one (traj_cnn) and reports when they die, even by SIGKILL.
TRAJECTORY_SUB_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
LIVELINESS_WATCH_QOS = QoSProfile(
    depth=1, reliability=ReliabilityPolicy.BEST_EFFORT,
    liveliness=LivelinessPolicy.AUTOMATIC, liveliness_lease_duration=Duration(seconds=1.0))
GAIN_KEYS = ("p", "i", "d", "d_filter_tau_s", "ff", "output_min", "output_max")
GAIN_RANGES = {"p": (0.0, 1000.0), "i": (0.0, 1000.0), "d": (0.0, 100.0),
               "d_filter_tau_s": (0.0, 10.0), "ff": (-10.0, 10.0),
               "output_min": (-1.0, 1.0), "output_max": (-1.0, 1.0)}
ANTIWINDUP = ("back_calculation", "clamping", "none")
RELAX = [0.0] * 5
NO_MEASUREMENT_WARN_S = 3.0
WRITE_FAILED = "I2C write failed"  # a safe state left only once a relax write succeeds
ANYONE = "*"
# A ROS node name, optionally behind namespaces: /traj_cnn, traj_cnn, /left/traj_cnn.
NODE_NAME = re.compile(r"/?([A-Za-z_][A-Za-z0-9_]*/)*[A-Za-z_][A-Za-z0-9_]*")
# What the graph says of an endpoint whose node's discovery data has not arrived yet.
UNKNOWN_NODE = ("_NODE_NAME_UNKNOWN_", "_NODE_NAMESPACE_UNKNOWN_")


def _parameters() -> dict[str, Param]:
    """Every parameter of the node: default, description, allowed values, live or not."""
    specs = {
        "backend": Param("sim", "'sim' (hand_sim topics) or 'i2c' (boards)",
                         choices=("sim", "i2c")),
        "rate_hz": Param(100.0, "control loop rate", (1.0, 1000.0)),
        "measurement_timeout_s": Param(0.2, "no position measurement for this long: relax",
                                       (0.005, 10.0), live=True),
        "source_lost_hold_s": Param(2.0, "trajectory source gone: hold this long, then relax",
                                    (0.0, 600.0), live=True),
        "trajectory_timeout_s": Param(0.0, "relax when no trajectory for this long (0 = never;"
                                      " the stair trajectory holds until the next word)",
                                      (0.0, 86400.0), live=True),
        "limits.min": Param([0.0] * 5, "lowest setpoint per finger (thumb..pinky)",
                            (0.0, 1.0), live=True),
        "limits.max": Param([1.0] * 5, "highest setpoint per finger (thumb..pinky)",
                            (0.0, 1.0), live=True),
        "profile.max_velocity_per_s": Param(1.25, "setpoint rate limit", (0.01, 1000.0),
                                            live=True),
        "profile.max_acceleration_per_s2": Param(
            8.0, "setpoint acceleration limit (0 = rate limiter only)", (0.0, 100000.0),
            live=True),
        "diagnostics_period_s": Param(1.0, "diagnostics period", (0.05, 3600.0)),
        "accept_from": Param(
            [ANYONE], "nodes whose trajectories may move the hand: ['*'] = any publisher, or "
            "node names (/traj_cnn, or traj_cnn relative to the driver's namespace); a "
            "trajectory from any other node is refused, logged and counted "
            "(trajectories_refused). Names are self-declared: this stops an accident on a "
            "shared domain, not an attacker", live=True),
        "board_file": Param("", "i2c: board description YAML; '' = the installed example "
                                "config/board_example.yaml"),
        "i2c_bus": Param("real", "i2c: 'real' (/dev/i2c-N via smbus2) or 'emulated' "
                                 "(hand_sim's emulated boards, no hardware)",
                         choices=("real", "emulated")),
        "emulated_nack_address": Param(-1, "emulated bus: NACK this 7-bit address (-1 = none;"
                                       " a set restarts the fault window)", (-1, 127),
                                       live=True),
        "emulated_nack_after_s": Param(0.0, "emulated bus: start NACKing this long after the "
                                       "start or the last set of emulated_nack_address",
                                       (0.0, 3600.0), live=True),
        "emulated_nack_for_s": Param(0.0, "emulated bus: NACK for this long (0 = forever)",
                                     (0.0, 3600.0), live=True),
    }
    for group in ("default", *FINGER_NAMES):
        for key in GAIN_KEYS:
            specs[f"gains.{group}.{key}"] = Param(
                float(getattr(DEFAULT_GAINS, key)) if group == "default" else math.nan,
                f"PID {key} for {group}", GAIN_RANGES[key], live=True,
                nan_means="" if group == "default" else "use gains.default")
        specs[f"gains.{group}.antiwindup"] = Param(
            DEFAULT_GAINS.antiwindup.value if group == "default" else "",
            "anti-windup: back_calculation, clamping or none"
            + ("" if group == "default" else " ('' = use gains.default)"),
            choices=ANTIWINDUP if group == "default" else ("", *ANTIWINDUP), live=True)
    return specs


PARAMETERS = _parameters()


def valid_trajectory(values: list[float]) -> str | None:
    """Why ``values`` is not a trajectory (None when it is one)."""
    if len(values) != 5:
        return f"{len(values)} values, need 5 (thumb..pinky)"
    if not all(math.isfinite(v) for v in values):
        return "NaN or infinite value"
    if not all(0.0 <= v <= 1.0 for v in values):
        return "value outside [0, 1]"
    return None


def accept_from_problem(names: list[str] | None) -> str | None:
    """Why ``names`` is not an ``accept_from`` value (None when it is one)."""
    example = "e.g. -p accept_from:=[traj_cnn], or ['*'] for anyone"
    if not names:
        return f"accept_from is empty, so no node could move the hand ({example})"
    if ANYONE in names and len(names) > 1:
        return (f"accept_from {names}: '*' (anyone) cannot be mixed with node names; "
                "give either ['*'] or only names")
    for name in names:
        if name != ANYONE and not NODE_NAME.fullmatch(name):
            return (f"accept_from: {name!r} is not a node name (letters, digits and _, not "
                    f"starting with a digit, optionally /namespace/ before it; {example})")
    return None


def accepted_nodes(names: list[str], namespace: str) -> frozenset[str] | None:
    """The fully qualified node names of a valid ``accept_from`` (None = anyone).

    A plain name is relative to ``namespace`` (the driver's), as ROS resolves names.
    """
    if names == [ANYONE]:
        return None
    prefix = namespace.rstrip("/") + "/"
    return frozenset(n if n.startswith("/") else prefix + n for n in names)


def validate_settings(cfg: dict[str, Any]) -> None:
    """HandDriverError for a configuration the node cannot run with, at start or live."""
    control_settings(cfg)
    problem = accept_from_problem(cfg["accept_from"])
    if problem:
        raise HandDriverError(problem)


def control_settings(cfg: dict[str, Any]) -> tuple[list[tuple[float, float]],
                                                    dict[str, PidGains], ProfileLimits]:
    """Limits, per-finger gains and profile limits of a configuration (or HandDriverError).

    One function for the start and for every run-time set, so a value the node would
    refuse at start is refused live too.
    """
    lows, highs = cfg["limits.min"], cfg["limits.max"]
    if any(not lo < hi for lo, hi in zip(lows, highs, strict=True)):
        raise HandDriverError("limits.min / limits.max need min < max per finger "
                              f"(thumb..pinky), got min {lows}, max {highs}")
    tree: dict[str, dict[str, Any]] = {}
    for group in ("default", *FINGER_NAMES):
        entry: dict[str, Any] = {k: cfg[f"gains.{group}.{k}"] for k in GAIN_KEYS
                                 if not math.isnan(cfg[f"gains.{group}.{k}"])}
        if cfg[f"gains.{group}.antiwindup"]:
            entry["antiwindup"] = cfg[f"gains.{group}.antiwindup"]
        if entry:
            tree[group] = entry
    gains = gains_from_mapping(tree)
    per_finger = gains if isinstance(gains, dict) else dict.fromkeys(FINGER_NAMES, gains)
    a_max = cfg["profile.max_acceleration_per_s2"]
    profile = ProfileLimits(cfg["profile.max_velocity_per_s"], a_max if a_max > 0 else None)
    return list(zip(lows, highs, strict=True)), per_finger, profile


class HandDriverNode(Node):
    """Five PIDs between the trajectory and the hand's actuators.

    Backends: ``sim`` publishes ``/hand/motor_command`` (std_msgs/Float32MultiArray, five
    commands in [-1, 1]) and reads ``/hand/joint_states`` from hand_sim; ``i2c`` writes
    the AD5696R DACs and reads the ADS1115 ADCs of the board file over ``/dev/i2c-N``
    with smbus2, or over hand_sim's emulated boards. ``/hand/controller_state``
    (hand_msgs/FingerControllerState) carries trajectory, setpoint, measurement, error
    and output per finger.

    Safety (the watchdog rules):

    - a trajectory that is not five finite values in [0, 1] is rejected with a log line
      and counted; the previous command stays;
    - no fresh position measurement for ``measurement_timeout_s`` (default 0.2 s), or a
      failing I2C bus after its bounded retries -> the actuators get the relax command
      (0: motors off, the hand opens), the PIDs are reset, and ``/diagnostics`` says why;
      I2C keeps being retried every cycle and control resumes bumplessly when it answers;
    - the trajectory source (traj_cnn) disappearing (its publisher leaves the graph or
      misses its 1 s liveliness lease, e.g. killed) makes the hand hold its gesture for
      ``source_lost_hold_s`` (default 2 s) and then relax, until a new trajectory arrives;
    - every command is checked finite and clamped to [-1, 1] before it is written.

    Who may move the hand (DDS here is unauthenticated: any process on the domain can
    publish ``/hand/trajectory``):

    - every publisher on ``/hand/trajectory`` is logged once when it appears (node name
      and namespace from the graph, and whether ``accept_from`` accepts it) and when it
      goes; ``/diagnostics`` carries how many there are now and their nodes
      (``trajectory_publishers``, ``trajectory_publisher_nodes``) and the counters
      ``trajectory_publishers_appeared`` / ``_gone``. The graph is read every 0.5 s;
    - ``accept_from`` (default ``['*']``: anyone, so a manual ``topic pub`` works) names
      the nodes whose trajectories are used, e.g. ``[traj_cnn]``. Each message's
      publisher GID (taken with
      :class:`~hand_driver.sender_subscription.SenderSubscription`, as rclpy drops it) is
      mapped to its node by the graph, read again when the GID is new; a trajectory from
      any other node, or from one not in the graph yet, is refused: the target, the
      source's liveness and the hand stay as they were, ``trajectories_refused`` counts
      it and a warning (at most one a second) names the sender. Node names are
      self-declared, so this prevents accidents on a shared domain, not attacks (SROS2
      is for those; see docs/safety.md);
    - with names, the source of the lost-source rule is the accepted publishers only: it
      has left the graph when none of them is in it, and since a liveliness event does
      not say whose lease it is, a missed lease of any trajectory publisher counts as the
      source lost (the safe side) and only a regain with no lease missing ends that; a
      foreign publisher, alive or talking, never keeps the hand from relaxing.

    Parameters: every one is declared with its range or choices; a bad start value is one
    FATAL line and exit status 2. Gains, limits, the setpoint profile, the timeouts,
    ``accept_from`` and the emulated faults are live: a run-time set is validated as a
    whole configuration (the same ``validate_settings`` as at start) and then applied
    bumplessly, or refused with the reason; everything else is read-only.
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("hand_driver", **kwargs)
        cfg = declare_all(self, PARAMETERS)
        validate_settings(cfg)
        self.cfg = cfg
        self.backend = cfg["backend"]
        self.rate_hz = cfg["rate_hz"]
        self.measurement_timeout_s = cfg["measurement_timeout_s"]
        self.source_lost_hold_s = cfg["source_lost_hold_s"]
        self.trajectory_timeout_s = cfg["trajectory_timeout_s"]
        self.limits, gains, profile_limits = control_settings(cfg)
        self.pid = HandPid(gains)
        self.profile = HandSetpointProfile(profile_limits)
        self.lock = threading.Lock()  # the control thread against the executor's callbacks

        self.target = list(RELAX)
        self.target_time: float | None = None
        self.positions: list[float] | None = None
        self.positions_time: float | None = None
        self.latest_measurement: tuple[list[float], float] | None = None
        self.safe_reason = "waiting for the first position measurement"
        self.source_lost_since: float | None = None
        self.source_seen = False
        self.source_relaxed = False
        self.source_lost_by = ""  # "graph" or "liveliness": what may end the loss
        self.last_output = list(RELAX)
        self.counters = {k: 0 for k in (
            "trajectories", "rejected_trajectories", "trajectories_refused",
            "trajectory_publishers_appeared", "trajectory_publishers_gone",
            "safe_state_entries", "cycles", "i2c_failed_cycles", "source_lost_events",
            "late_cycles", "callback_errors")}
        # who may move the hand: None = anyone, else fully qualified node names
        self.accepted = accepted_nodes(cfg["accept_from"], self.get_namespace())
        # every publisher on /hand/trajectory by GID: its node ('' while undiscovered)
        self.trajectory_publishers: dict[bytes, str] = {}
        self._entered_safe = True
        self._deferred = False
        self._log = Throttle(1.0)
        self._slow_log = Throttle(10.0)

        self.boards = None
        self.rig = None
        self.nack_address = cfg["emulated_nack_address"]
        self.nack_active = False
        self._nack_epoch = time.monotonic()
        if self.backend == "i2c":
            self._open_boards()
        else:
            self.create_subscription(JointState, JOINT_STATES_TOPIC,
                                     self._guard(self.on_joint_states), STATE_QOS)
            self.motor_pub = self.create_publisher(
                Float32MultiArray, MOTOR_COMMAND_TOPIC, COMMAND_QOS)
        self.joint_pub = (self.create_publisher(JointState, JOINT_STATES_TOPIC, STATE_QOS)
                          if self.backend == "i2c" else None)
        self.state_pub = self.create_publisher(
            FingerControllerState, CONTROLLER_STATE_TOPIC, EVENT_QOS)
        self.diag_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, EVENT_QOS)
        # rclpy's own subscription does not say who sent a message; this one does
        self.trajectory_sub = SenderSubscription(
            self, Float32MultiArray, TRAJECTORY_TOPIC, TRAJECTORY_SUB_QOS,
            self._guard(self.on_trajectory), wrap=self._guard)
        self.create_subscription(
            Float32MultiArray, TRAJECTORY_TOPIC, lambda _msg: None, LIVELINESS_WATCH_QOS,
            event_callbacks=SubscriptionEventCallbacks(
                liveliness=self._guard(self.on_liveliness),
                incompatible_qos=lambda _info: None))  # a lease-less publisher: data only
        self.live = LiveParameters(self, PARAMETERS, cfg, validate_settings, self._apply_params,
                                   (HandDriverError,))
        self._last_cycle = time.monotonic()
        self._start = self._last_cycle
        self.create_timer(cfg["diagnostics_period_s"], self._guard(self.publish_diagnostics))
        # Graph queries can be slow during discovery (a peer was just killed): they run
        # here in the executor, never in the control thread.
        self.create_timer(0.5, self._guard(self.watch_trajectory_publishers))
        self._stop = threading.Event()
        self._loop = threading.Thread(target=self._control_loop, name="control", daemon=True)
        self.get_logger().info(f"backend {self.backend}, {self.rate_hz:.0f} Hz control loop "
                               "(own thread)")

    # --- parameters --------------------------------------------------------------------
    def _guard(self, callback):
        return guarded(self, callback, self.counters)

    def _apply_params(self, cfg: dict[str, Any], changed: set[str]) -> None:
        """Use an accepted run-time configuration (validated by ``validate_settings``)."""
        limits, gains, profile_limits = control_settings(cfg)
        if "accept_from" in changed:
            self.accepted = accepted_nodes(cfg["accept_from"], self.get_namespace())
            for node in filter(None, self.trajectory_publishers.values()):
                self.get_logger().info(f"trajectory publisher {self._describe(node)}")
        with self.lock:
            self.limits = limits
            self.measurement_timeout_s = cfg["measurement_timeout_s"]
            self.source_lost_hold_s = cfg["source_lost_hold_s"]
            self.trajectory_timeout_s = cfg["trajectory_timeout_s"]
            for controller, name in zip(self.pid.controllers, FINGER_NAMES, strict=True):
                if controller.gains != gains[name]:
                    controller.set_gains(gains[name])  # bumpless
            for profile in self.profile.profiles:
                profile.limits = profile_limits
            if "emulated_nack_address" in changed:
                self.nack_address = cfg["emulated_nack_address"]
                self._nack_epoch = time.monotonic()
            self.cfg = cfg

    def _open_boards(self) -> None:
        from hand_driver.board import HandBoards, load_board

        board_file = self.cfg["board_file"]
        if not board_file:
            from ament_index_python.packages import get_package_share_directory

            board_file = f"{get_package_share_directory('hand_driver')}/config/board_example.yaml"
        bus_kind = self.cfg["i2c_bus"]
        board = load_board(board_file)
        if bus_kind == "emulated":
            from hand_sim.emulated_i2c import EmulatedHandRig

            self.rig = EmulatedHandRig(bus_number=board.bus)
            self.boards = HandBoards(board, self.rig.bus)
            self.boards.initialise()
        else:
            self.boards = HandBoards.open(board)
        self.get_logger().info(f"I2C boards from {board_file} on bus {board.bus} ({bus_kind})")

    # --- inputs (executor thread) -----------------------------------------------------
    def on_trajectory(self, msg: Float32MultiArray, publisher_gid: bytes | None) -> None:
        """Accept a valid trajectory from an accepted publisher as the new target.

        A refused one changes nothing: not the target, not the source's liveness.
        """
        refusal = self._refusal(publisher_gid)
        if refusal:
            self.counters["trajectories_refused"] += 1
            if self._log.ready("refused"):
                self.get_logger().warn(
                    f"refused trajectory from {refusal}: accept_from is "
                    f"{sorted(self.accepted or [])} ({self.counters['trajectories_refused']}"
                    " refused so far)")
            return
        values = [float(v) for v in msg.data]
        problem = valid_trajectory(values)
        if problem:
            self.counters["rejected_trajectories"] += 1
            if self._log.ready("rejected"):
                self.get_logger().warn(f"rejected trajectory {values[:8]}: {problem}")
            return
        with self.lock:
            self.counters["trajectories"] += 1
            self.target = values
            self.target_time = time.monotonic()
            self.source_seen = True
            self.source_lost_since = None
            self.source_relaxed = False

    def _refusal(self, gid: bytes | None) -> str:
        """Who sent a trajectory that accept_from refuses ('' when it is accepted).

        A GID not in the map is a publisher that has just appeared: the graph is read
        again before deciding, and a sender still unknown then is refused.
        """
        if self.accepted is None:
            return ""
        if gid is None:
            return "a publisher this rmw does not identify"
        if not self.trajectory_publishers.get(gid):
            self.refresh_trajectory_publishers()
        node = self.trajectory_publishers.get(gid)
        if not node:
            return "a publisher not (yet) in the graph"
        return "" if node in self.accepted else node

    def on_liveliness(self, info) -> None:
        """A trajectory publisher that offers a liveliness lease lost (or regained) it.

        The event does not say which publisher. With ``accept_from`` ['*'] every
        publisher is the source: none alive is the loss, any alive ends it. With names, a
        foreign publisher must not keep the hand from relaxing, so any lease missed counts
        as the source lost (the safe side), and only a regain that leaves none missing
        ends a loss that liveliness started.
        """
        with self.lock:
            if self.accepted is None:
                if info.alive_count == 0 and self.source_seen and \
                        self.source_lost_since is None:
                    self._source_lost("lost liveliness", "liveliness")
                elif info.alive_count > 0:
                    self.source_lost_since = None
                return
            if info.alive_count == 0 or info.not_alive_count > 0:
                if self.source_seen and self.source_lost_since is None:
                    self._source_lost("lost liveliness" if info.alive_count == 0 else
                                      "may have lost liveliness (a trajectory publisher "
                                      "missed its lease; the event does not say which)",
                                      "liveliness")
            elif info.not_alive_count_change < 0 < info.alive_count_change and \
                    self.source_lost_by == "liveliness":
                self.source_lost_since = None

    def watch_trajectory_publishers(self) -> None:
        """Follow the trajectory publishers; the source left the graph (closed, or its
        participant expired): with accept_from names, the source is an accepted one."""
        self.refresh_trajectory_publishers()
        if not self.source_seen or self.source_lost_since is not None:
            return
        nodes = self.trajectory_publishers.values()
        present = len(self.trajectory_publishers) if self.accepted is None else \
            sum(1 for node in nodes if node in self.accepted)
        if present == 0:
            with self.lock:
                if self.source_lost_since is None:
                    self._source_lost("left the graph", "graph")

    def refresh_trajectory_publishers(self) -> None:
        """Read the trajectory publishers from the graph; log each one that comes or goes.

        An endpoint can show up before its node's name does (discovery): it is counted at
        once and logged as appeared when its node is known.
        """
        now: dict[bytes, str] = {}
        for info in self.get_publishers_info_by_topic(TRAJECTORY_TOPIC):
            known = (info.node_name, info.node_namespace) != UNKNOWN_NODE
            namespace = info.node_namespace.rstrip("/")
            now[bytes(info.endpoint_gid)] = f"{namespace}/{info.node_name}" if known else ""
        before = self.trajectory_publishers
        self.trajectory_publishers = now
        for gid, node in now.items():
            if gid not in before:
                self.counters["trajectory_publishers_appeared"] += 1
            if node and not before.get(gid):
                self.get_logger().info(f"trajectory publisher appeared: "
                                       f"{self._describe(node)}; {len(now)} now")
        for gid, node in before.items():
            if gid not in now:
                self.counters["trajectory_publishers_gone"] += 1
                who = node or f"{_short(gid)} (its node never discovered)"
                self.get_logger().info(f"trajectory publisher gone: {who}; {len(now)} now")

    def _describe(self, node: str) -> str:
        if self.accepted is None:
            return f"{node} (accepted: accept_from is ['*'])"
        verdict = "accepted" if node in self.accepted else "REFUSED: not in accept_from"
        return f"{node} ({verdict})"

    def _source_lost(self, why: str, by: str) -> None:
        self.source_lost_since = time.monotonic()
        self.source_lost_by = by
        self.counters["source_lost_events"] += 1
        self.get_logger().warn(
            f"trajectory source {why}: holding for {self.source_lost_hold_s} s, then relaxing")

    def on_joint_states(self, msg: JointState) -> None:
        """Measured positions from hand_sim (sim backend)."""
        if len(msg.position) != 5 or not all(math.isfinite(x) for x in msg.position):
            return
        by_name = dict(zip(msg.name, msg.position, strict=False)) if msg.name else {}
        if by_name and set(FINGER_NAMES) <= set(by_name):
            positions = [float(by_name[n]) for n in FINGER_NAMES]
        else:
            positions = [float(x) for x in msg.position]
        # One atomic assignment, no lock: a cycle that holds the lock (an I2C transfer,
        # a publish) must never delay the arrival of a measurement.
        self.latest_measurement = (positions, time.monotonic())

    # --- the loop (its own thread) -------------------------------------------------------
    def start(self) -> None:
        """Start the control thread (after the node is fully built)."""
        self._loop.start()

    def stop(self) -> None:
        """Stop the control thread; the caller then relaxes the actuators."""
        self._stop.set()
        if self._loop.is_alive():
            self._loop.join(timeout=2.0)

    def _control_loop(self) -> None:
        """``on_cycle`` every 1/rate_hz on absolute deadlines, apart from the executor.

        The executor serves parameters, diagnostics and the inputs; a slow callback there
        cannot delay a control cycle, and the cycle's I2C transfers do not delay them.
        """
        period = 1.0 / self.rate_hz
        deadline = time.monotonic()
        while not self._stop.is_set():
            deadline += period
            delay = deadline - time.monotonic()
            if delay > 0:
                if self._stop.wait(delay):
                    break
            else:
                deadline = time.monotonic()  # overran: no burst of catch-up cycles
            try:
                with self.lock:
                    self.on_cycle()
            except Exception as err:  # noqa: BLE001 - the loop must outlive any bug
                if not self.context.ok():
                    # Ctrl-C: rclpy shut the context down before main() could stop this
                    # thread, so the publishers are gone; main() relaxes the actuators
                    break
                self._cycle_failed(err)

    def _cycle_failed(self, err: Exception) -> None:
        """A cycle raised: count it, log it (rate-limited), enter the safe state and send
        the relax command. That send may fail too (the simulator's publisher); the loop
        must go on either way, so it is caught and counted here as well."""
        self.counters["callback_errors"] += 1
        if self._log.ready("cycle"):
            self.get_logger().error(f"control cycle failed ({type(err).__name__}: {err}); "
                                    "actuators at the relax command")
        self._enter_safe(f"control cycle failed: {type(err).__name__}")
        try:
            self._apply(list(RELAX))
        except Exception as again:  # noqa: BLE001 - the loop must outlive any bug
            self.counters["callback_errors"] += 1
            if self._log.ready("relax"):
                self.get_logger().error(f"sending the relax command failed too "
                                        f"({type(again).__name__}: {again})")

    def _measure_i2c(self, now: float, dt: float) -> None:
        assert self.boards is not None
        if self.rig is not None:
            self.rig.bus.clear_log()  # a log for the tests: in a running node it only grows
            self._emulated_faults(now)
            self.rig.advance(dt)
        try:
            self.positions = list(self.boards.read_positions())
            self.positions_time = now
        except HandDriverError as err:
            self.counters["i2c_failed_cycles"] += 1
            if self._log.ready("i2c_read"):
                self.get_logger().error(f"I2C read failed: {err}")

    def _emulated_faults(self, now: float) -> None:
        if self.rig is None:
            return
        elapsed = now - self._nack_epoch
        after, lasting = self.cfg["emulated_nack_after_s"], self.cfg["emulated_nack_for_s"]
        should = self.nack_address >= 0 and elapsed >= after and (
            lasting <= 0 or elapsed < after + lasting)
        if should and not self.nack_active:
            self.rig.bus.inject_nack(self.nack_address)
            self.get_logger().warn(f"emulated bus: NACKing address 0x{self.nack_address:02X}")
        elif not should and self.nack_active:
            self.rig.bus.clear_faults()
            self.get_logger().info("emulated bus: faults cleared")
        self.nack_active = should

    def _apply(self, commands: list[float]) -> bool:
        commands = [min(1.0, max(-1.0, u)) if math.isfinite(u) else 0.0 for u in commands]
        if self.backend == "sim":
            self.motor_pub.publish(Float32MultiArray(data=commands))
            return True
        assert self.boards is not None
        try:
            if commands == RELAX:
                self.boards.relax()
            else:
                self.boards.write_commands(commands)
            return True
        except HandDriverError as err:
            self.counters["i2c_failed_cycles"] += 1
            if self._log.ready("i2c_write"):
                self.get_logger().error(f"I2C write failed: {err}")
            return False

    def _enter_safe(self, reason: str) -> None:
        if not self._entered_safe:
            self.counters["safe_state_entries"] += 1
            self.get_logger().warn(f"safe state: {reason}; actuators at the relax command")
        self._entered_safe = True
        self.safe_reason = reason

    def _fresh(self, now: float, dt: float) -> bool:
        """Whether the newest measurement is within ``measurement_timeout_s``.

        When this cycle itself woke late (the process was not scheduled), a measurement
        may be waiting in the executor's queue: the verdict is deferred by one cycle,
        once, so a stall of this process does not count as a silent sensor. A second
        stale cycle in a row always relaxes, so the deferral costs at most one period.
        """
        if self.positions_time is not None and \
                now - self.positions_time <= self.measurement_timeout_s:
            self._deferred = False
            return True
        if dt > 2.0 / self.rate_hz and not self._deferred and not self._entered_safe:
            self._deferred = True
            self.counters["late_cycles"] += 1
            return True
        self._deferred = False
        return False

    def on_cycle(self) -> None:
        """One control cycle (called with ``self.lock`` held)."""
        now = time.monotonic()
        dt = now - self._last_cycle
        self._last_cycle = now
        if dt <= 0.0:
            return
        self.counters["cycles"] += 1
        if self.backend == "i2c":
            self._measure_i2c(now, dt)
        elif self.latest_measurement is not None:
            self.positions, self.positions_time = self.latest_measurement
        if self.source_lost_since is not None and not self.source_relaxed and \
                now - self.source_lost_since >= self.source_lost_hold_s:
            self.source_relaxed = True
            self.target = list(RELAX)
            self.get_logger().warn("trajectory source still gone: relaxing the hand")
        if self.trajectory_timeout_s > 0 and self.target_time is not None and \
                now - self.target_time > self.trajectory_timeout_s and self.target != RELAX:
            self.target = list(RELAX)
            self.get_logger().warn("no trajectory within trajectory_timeout_s: relaxing")

        if not self._fresh(now, dt) or self.positions is None:
            self._enter_safe("no fresh position measurement for "
                             f"{self.measurement_timeout_s} s" if self.positions_time
                             else "waiting for the first position measurement")
            if self.positions_time is None and now - self._start > NO_MEASUREMENT_WARN_S \
                    and self._slow_log.ready("no_measurement"):
                source = ("hand_sim on /hand/joint_states" if self.backend == "sim"
                          else "the ADCs of the board file")
                self.get_logger().warn(
                    f"no position measurement in {now - self._start:.0f} s since start: is "
                    f"{source} running? Actuators stay at the relax command")
            self._apply(list(RELAX))
            self.last_output = list(RELAX)
            self._publish_state(dt, list(RELAX))
            return
        if self._entered_safe and self.safe_reason == WRITE_FAILED \
                and not self._apply(list(RELAX)):
            # the DAC still refuses writes: stay relaxed, not back to control every cycle
            self.last_output = list(RELAX)
            self._publish_state(dt, list(RELAX))
            self._publish_joints()
            return
        if self._entered_safe:  # leave the safe state bumplessly from where the hand is
            self._entered_safe = False
            self.safe_reason = ""
            self.profile.reset(self.positions)
            self.pid.reset(self.positions, self.positions, RELAX)
            self.get_logger().info("position measurements fresh: control active")
        limited = [min(hi, max(lo, t)) for t, (lo, hi) in zip(self.target, self.limits,
                                                              strict=True)]
        if self.boards is not None:
            limited = [f.calibration.limit(t) for f, t in zip(self.boards.board.fingers,
                                                              limited, strict=True)]
        setpoints = self.profile.update(limited, dt, self.limits)
        try:
            outputs = self.pid.update(setpoints, self.positions, dt)
        except HandDriverError as err:
            if self._log.ready("pid"):
                self.get_logger().error(f"PID update failed: {err}")
            outputs = list(RELAX)
        if not self._apply(outputs):
            self._enter_safe(WRITE_FAILED)
            self._apply(list(RELAX))
            outputs = list(RELAX)
        self.last_output = outputs
        self._publish_state(dt, setpoints)
        self._publish_joints()

    def _publish_joints(self) -> None:
        """The measured positions on /hand/joint_states (i2c backend: the driver reads them)."""
        if self.joint_pub is not None:
            js = JointState()
            js.header.stamp = self.get_clock().now().to_msg()
            js.name = list(FINGER_NAMES)
            js.position = [float(x) for x in self.positions]
            self.joint_pub.publish(js)

    def _publish_state(self, dt: float, setpoints: list[float]) -> None:
        msg = FingerControllerState()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.name = list(FINGER_NAMES)
        pos = self.positions or [math.nan] * 5
        msg.trajectory = [float(v) for v in self.target]
        msg.setpoint = [float(v) for v in setpoints]
        msg.measurement = [float(v) for v in pos]
        msg.error = [float(s - m) for s, m in zip(setpoints, pos, strict=True)]
        msg.output = [float(u) for u in self.last_output]
        msg.dt_s = float(dt)
        msg.safe_state = self._entered_safe
        msg.safe_reason = self.safe_reason
        self.state_pub.publish(msg)

    def publish_diagnostics(self) -> None:
        """Safe state, counters and (i2c) bus health on /diagnostics."""
        status = DiagnosticStatus()
        status.name = "hand_driver"
        status.hardware_id = self.backend
        if self._entered_safe:
            status.level = DiagnosticStatus.ERROR
            status.message = f"safe state: {self.safe_reason}"
        elif self.source_relaxed:
            status.level = DiagnosticStatus.WARN
            status.message = "trajectory source gone: hand relaxed"
        else:
            status.level = DiagnosticStatus.OK
            status.message = "control active"
        values = {k: str(v) for k, v in self.counters.items()}
        values["safe_state"] = str(self._entered_safe)
        values["trajectory_publishers"] = str(len(self.trajectory_publishers))
        values["trajectory_publisher_nodes"] = ", ".join(
            sorted(node or _short(gid) for gid, node in self.trajectory_publishers.items()))
        values["accept_from"] = ", ".join(sorted(self.accepted)) if self.accepted else ANYONE
        if self.boards is not None:
            with self.lock:
                health = self.boards.health()
            values.update({f"i2c.{k}": v for k, v in health.key_values().items()})
            if health.level == "error" and status.level == DiagnosticStatus.OK:
                status.level = DiagnosticStatus.ERROR
                status.message = health.message
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        array.status = [status]
        self.diag_pub.publish(array)

    def destroy_node(self) -> None:
        """Destroy the trajectory subscription (not one of rclpy's), then the node."""
        if getattr(self, "trajectory_sub", None) is not None:
            self.trajectory_sub.destroy()
            self.trajectory_sub = None
        super().destroy_node()

    def relax_now(self) -> None:
        """Best effort on shutdown: leave the actuators at the relax command."""
        try:
            self._apply(list(RELAX))
        except Exception:  # noqa: BLE001 - shutting down; nothing better to do
            pass


def _short(gid: bytes) -> str:
    return "publisher " + gid.hex()[:12]


def _stop_relaxed(node: HandDriverNode) -> None:
    node.stop()
    node.relax_now()  # the last command any actuator gets is "relax"


def main(args: list[str] | None = None) -> int:
    """Spin the controller until Ctrl-C; bad configuration exits with status 2."""
    return run_node(HandDriverNode, "hand_driver", (HandDriverError,), args=args,
                    stop=_stop_relaxed)


if __name__ == "__main__":
    sys.exit(main())
