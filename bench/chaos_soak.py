"""Chaos soak (issue 40): the whole graph under a seeded schedule of faults, then a verdict.

`speech-hand launch --on-exit restart` runs audio_capture (a WAV of spoken commands,
looping in real time), traj_cnn, hand_driver and hand_sim; an rclpy observer in this
process records /hand/trajectory (with its message info), /hand/motor_command,
/hand/controller_state (the driver's setpoints, outputs and safe-state flag),
/hand/joint_states, /traj_cnn/utterance and /diagnostics. Faults, one at a time, in an
order and with durations drawn from ``--seed``:

- ``sigkill`` / ``sigterm`` of each node in turn (the launcher restarts it);
- ``sigstop`` of traj_cnn for 1-5 s, then SIGCONT;
- ``bad_audio``: rounds of empty, malformed (odd sample count for 2 channels),
  oversized (5 s in one chunk) and bad-rate AudioChunks on /audio/chunks;
- ``foreign_traj``: a second /hand/trajectory publisher sends a short burst of valid
  (non-vocabulary) gestures;
- ``cpu_burn``: ``yes >/dev/null`` burners for a window;
- ``link_down`` (``--hosts two`` only): audio_capture and traj_cnn run on one network
  namespace, hand_driver, hand_sim and this observer on another (a launcher each, with
  ``--nodes``), joined by a veth pair; as a word starts in the audio the link goes down
  for 1-10 s: the hand holds, then relaxes, nothing is acted on late, the next word acts;
- ``i2c_nack`` (``--bus emulated`` only): hand_driver runs its i2c backend on hand_sim's
  emulated boards (no hand_sim process; the driver publishes /hand/joint_states), and
  instead of the hand_sim kills a DAC or ADC chip NACKs for 1-3 s, set live through the
  driver's ``emulated_nack_*`` parameters; a SIGKILLed driver takes its boards with it.

Checks, over the whole run (state times are the nodes' header or log stamps, so the
observer's own lateness does not count against the graph):

1. ``no_stale_gesture``: every trajectory traj_cnn published (paired with its
   UtteranceEvent) was published (DDS source timestamp) at most ``max_decision_age_s`` +
   TRANSIT_SLACK_S after its word's ``speech_end``; the foreign burst is told apart by
   its gestures (values no vocabulary word has) and its time window, and anything that
   is neither is a failure;
2. ``values_in_range``: actuator commands (motor_command, controller_state.output) in
   [-1, 1], setpoints and trajectories in [0, 1], always;
3. ``documented_state``: after each fault the hand is in the state the README's safety
   rules give, within their time plus LOAD_SLACK_S (see ``expected_*`` below);
4. ``command_after_fault``: after each fault (each restart included) a spoken command
   that comes later is acted on (the fingers reach its gesture);
5. ``memory``: each node process's RSS (``/proc/PID/status``; pids from the launcher's
   log) grows < 10 % from the end of its warm-up to its last sample, for every
   incarnation that lived at least ``--memory-min-span-s`` after warm-up;
6. ``no_errors``: no "Traceback" in any node's output, no ``callback_errors`` > 0 on
   /diagnostics;
7. ``observer``: the recording itself held: the observer's thread never stopped (the
   run ends at once with the reason if it does) and no joint state reached it more than
   OBSERVER_MAX_LAG_S after its stamp ("observer lagged N s" otherwise); below that its
   waits run on the graph's clock as it sees it, so its lag lengthens them.

Writes ``--out``.json (every fault, every figure) and ``--out``.md (summary).

    source env.sh && nice -n 5 python bench/chaos_soak.py --minutes 5 --seed 1 \\
        --out bench/results/chaos_soak_5min
    python bench/chaos_soak.py --minutes 3 --bus emulated --seed 2 \\
        --out bench/results/chaos_soak_emulated_3min
    sudo -E python bench/chaos_soak.py --minutes 30 --hosts two --seed 4 \\
        --out bench/results/chaos_soak_two_hosts_30min

Timing slack: LOAD_SLACK_S (2 s) is added to each documented time because on a loaded
2-core machine a process can be descheduled for a second or more (README, safety
rules); the figures reported are the measured times, not the bounds.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import random
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
NODES = ("audio_capture", "traj_cnn", "hand_driver", "hand_sim")
KINDS = ("sigkill", "sigterm", "sigstop", "bad_audio", "foreign_traj", "cpu_burn")
# --bus emulated: hand_driver's i2c backend on hand_sim's emulated boards (no hand_sim
# process); the hand_sim faults become NACKs of a board chip for a window.
EMULATED_KINDS = (*KINDS, "i2c_nack")
# --hosts two: the speech side and the hand on two network namespaces joined by a veth
# pair (tests' speech_hand_tests.netns); the link goes down for 1-10 s as a word starts.
TWO_HOST_KINDS = (*KINDS, "link_down")
SPEECH_HOST_NODES = ("audio_capture", "traj_cnn")
# The chips of config/board_example.yaml, which the emulated rig is wired like.
I2C_CHIPS = {0x0C: "dac0", 0x0D: "dac1", 0x48: "adc0", 0x49: "adc1"}
WORDS = "zero,five,one,off,two,banana,three,on,four,five"
VOICE = "flite:rms:t0"  # held out of the default model's training (as test_graph)

# The documented figures (README "Safety rules", the nodes' docstrings) and defaults.
LEASE_S = 1.0  # traj_cnn's liveliness lease: a SIGKILLed or stopped traj_cnn is lost
GRAPH_READ_S = 0.5  # the driver reads the graph this often: a closed traj_cnn has left
OPEN_S = 1.0  # fingers from closed to open at the relax command (full close 0.8 s)
REACH_S = 2.5  # a word's gesture is reached 2.5 s after its onset (test_graph)
LOAD_SLACK_S = 2.0  # added to every documented time: a loaded 2-core machine
TRANSIT_SLACK_S = 0.5  # publish -> the driver's callback, on a loaded machine
# The observer's waits run on the graph's clock as it sees it (the newest state stamp it
# has taken), so its own lag stretches them instead of failing the graph; a lag beyond
# this stops the stretching and fails the run as "observer lagged N s".
OBSERVER_MAX_LAG_S = 5.0
RELAXED = 0.05  # every finger at most this closed: the hand is relaxed
REACHED = 0.1  # every finger this close to a gesture: the hand is at it
CLOSED = 0.3  # some finger at least this closed: there is a gesture to hold
MEMORY_LIMIT = 0.10
# --hosts two: a word starts where a chunk's RMS passes ONSET_RMS (the loop's words peak at
# -6 dBFS over -60 dBFS noise) after WORD_GAP_S of quieter chunks
ONSET_RMS = 500.0
WORD_GAP_S = 0.3
# Foreign gestures: valid (five values in [0, 1]) and unlike any vocabulary gesture.
FOREIGN_GESTURES = ([0.35, 0.65, 0.35, 0.65, 0.35], [0.6, 0.3, 0.6, 0.3, 0.6],
                    [0.45, 0.55, 0.45, 0.55, 0.45])
# Node defects a check may show, by the check's failure signature (none known: the two the
# soak found, a false callback error on SIGTERM and a setpoint past its limit on a
# reversing target, are fixed in node_common.guards and hand_driver.setpoint_profile).
KNOWN_DEFECTS: dict[str, str] = {}
"""check name -> the defect it shows (a real node defect, reported, not fixed here); it
applies only when the failed check shows the defect's ``signature``."""


@dataclass
class Fault:
    """One fault: ``kind`` on ``node`` for ``duration_s``, ``gap_s`` after the last."""

    kind: str
    node: str = ""
    duration_s: float = 0.0
    gap_s: float = 3.0
    count: int = 0  # bad_audio rounds, foreign gestures, burners


def graph_nodes(bus: str = "sim") -> tuple[str, ...]:
    """The graph's nodes: no hand_sim process on the emulated bus."""
    return NODES if bus == "sim" else NODES[:3]


def make_schedule(minutes: float, seed: int, short: bool = False,
                  bus: str = "sim", hosts: str = "one") -> list[Fault]:
    """The seeded schedule: ``short`` is one fault of each kind (the test's); on the
    emulated ``bus`` the hand_sim kills are NACK windows (1-3 s) of a DAC or an ADC; on
    two ``hosts`` a link outage (1-10 s) joins the other kinds, drawn after them."""
    rng = random.Random(seed)

    def link() -> list[Fault]:
        return [Fault("link_down", "", round(rng.uniform(1.0, 10.0), 2))] if hosts == "two" \
            else []

    def nack(chips=tuple(I2C_CHIPS)) -> Fault:
        return Fault("i2c_nack", "hand_driver", round(rng.uniform(1.0, 3.0), 2),
                     count=rng.choice(chips))

    def others() -> list[Fault]:
        return [Fault("sigstop", "traj_cnn", round(rng.uniform(1.0, 5.0), 2)),
                Fault("bad_audio", "traj_cnn", count=rng.randint(3, 8)),
                Fault("foreign_traj", "hand_driver", 0.3, count=rng.randint(3, 6)),
                Fault("cpu_burn", "", round(rng.uniform(10.0, 15.0) if short else
                                            rng.uniform(20.0, 40.0), 1),
                      count=rng.choice((1, 2)))]

    if short:
        faults = [Fault("sigkill", "traj_cnn"), Fault("sigkill", "hand_sim"),
                  Fault("sigterm", "audio_capture"), Fault("sigterm", "traj_cnn"),
                  *others()]
        faults += link()
        if bus != "sim":
            faults[1] = nack()
        rng.shuffle(faults)
        for f in faults:
            f.gap_s = round(rng.uniform(2.0, 4.0), 1)
        return faults
    faults: list[Fault] = []
    # Each round: SIGKILL and SIGTERM of every node in turn, the other kinds between.
    # ~25 s per fault; the caller stops taking faults when its time is up.
    for _ in range(max(1, int(minutes * 60 / 25 / 12) + 1)):
        kills = [Fault(sig, node) for node in graph_nodes(bus)
                 for sig in ("sigkill", "sigterm")]
        extra = others() + link()
        rng.shuffle(extra)
        if bus != "sim":  # an ADC and a DAC first each round, after every kill the rest
            extra += [nack((0x0C, 0x0D)), nack((0x48, 0x49))]
        merged: list[Fault] = []
        for i, kill in enumerate(kills):
            merged.append(kill)
            if (i % 2 == 1 or bus != "sim") and extra:
                merged.append(extra.pop())
        merged += extra  # two hosts: one kind more than the kills leave places for
        for f in merged:
            f.gap_s = round(rng.uniform(2.0, 6.0), 1)
        faults += merged
    return faults


# --- the observer ---------------------------------------------------------------------
@dataclass
class Range:
    """Running min/max of a stream and its out-of-range samples (first few kept)."""

    lo: float
    hi: float
    seen_min: float = math.inf
    seen_max: float = -math.inf
    samples: int = 0
    bad: int = 0
    examples: list = field(default_factory=list)

    def add(self, t: float, values) -> None:
        """Take one sample (a sequence of values) received at ``t``."""
        self.samples += 1
        for v in values:
            v = float(v)
            if math.isnan(v):  # NaN is only allowed as "no measurement" (not checked)
                continue
            self.seen_min = min(self.seen_min, v)
            self.seen_max = max(self.seen_max, v)
            if not self.lo <= v <= self.hi:
                self.bad += 1
                if len(self.examples) < 5:
                    self.examples.append([round(t, 3), [float(x) for x in values]])
                return


def stamp_s(stamp) -> float:
    """builtin_interfaces/Time -> seconds."""
    return stamp.sec + stamp.nanosec * 1e-9


class Observer:
    """rclpy node in its own thread recording the graph's topics (times: time.time()).

    Joint and controller states are kept at their header stamps (the graph runs on this
    machine's clock), so a late callback does not move a state's time; how late each
    joint state arrived is the observer's own lag, measured and checked. Publishers and
    service clients that come and go live on ``control``, a node no executor spins in the
    background: rclpy's executor fails (InvalidHandle, "destruction was requested") when
    an entity of a node it spins is destroyed from another thread while it builds its wait
    set, which killed this thread under load in a CI run.
    """

    def __init__(self, keep_s: float = 180.0, onsets: bool = False) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from hand_msgs.msg import AudioChunk, FingerControllerState, UtteranceEvent
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float32MultiArray

        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node("chaos_observer", context=self.context,
                                      start_parameter_services=False)
        self.control = rclpy.create_node("chaos_control", context=self.context,
                                         start_parameter_services=False)
        self._control_executor = SingleThreadedExecutor(context=self.context)
        self._control_executor.add_node(self.control)
        self.error: str | None = None  # why the spinning thread stopped, if it did
        self.max_lag_s = 0.0  # joint state received this long after its stamp, at most
        self.rx_lag = 0.0  # the newest joint or controller state's, when it was taken
        self.max_lag_at = 0.0
        self.lag_over = {0.1: 0, 0.5: 0, 1.0: 0, LOAD_SLACK_S: 0}  # samples later than
        self.lock = threading.Lock()
        reliable = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        keep = int(keep_s * 200)
        self.trajectories: list[tuple[float, list[float], dict]] = []
        self.events: list[tuple[float, dict]] = []
        self.joints: deque = deque(maxlen=keep)
        self.motors: deque = deque(maxlen=keep)
        self.ctrl: deque = deque(maxlen=keep)  # (t, safe_state, the loop's dt_s, output)
        self.diag: dict[str, dict[str, str]] = {}
        self.diag_msg: dict[str, tuple[float, int, str]] = {}
        self.diag_history: dict[str, deque] = {n: deque(maxlen=2000) for n in NODES}
        self.callback_errors: dict[str, int] = {}
        self.ranges = {"motor_command": Range(-1.0, 1.0), "controller_output": Range(-1.0, 1.0),
                       "setpoint": Range(0.0, 1.0), "trajectory": Range(0.0, 1.0),
                       "joint_states": Range(0.0, 1.0)}
        self.safe_entries: list[float] = []
        self._safe = False
        n = self.node
        n.create_subscription(Float32MultiArray, "/hand/trajectory", self._on_traj, reliable)
        n.create_subscription(Float32MultiArray, "/hand/motor_command", self._on_motor,
                              reliable)
        n.create_subscription(FingerControllerState, "/hand/controller_state", self._on_ctrl,
                              reliable)
        n.create_subscription(JointState, "/hand/joint_states", self._on_joints, reliable)
        n.create_subscription(UtteranceEvent, "/traj_cnn/utterance", self._on_event, reliable)
        n.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, reliable)
        self.audio_pub = n.create_publisher(AudioChunk, "/audio/chunks", QoSProfile(
            depth=50, reliability=ReliabilityPolicy.RELIABLE))
        self.onsets: deque = deque(maxlen=1000)  # stamps of words starting in the audio
        self._quiet_s = 0.0
        if onsets:  # best effort matches audio_capture's publisher; a lost chunk is no loss
            from rclpy.qos import qos_profile_sensor_data

            n.create_subscription(AudioChunk, "/audio/chunks", self._on_audio,
                                  qos_profile_sensor_data)
        self._executor = SingleThreadedExecutor(context=self.context)
        self._executor.add_node(n)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set():
            try:
                self._executor.spin_once(timeout_sec=0.05)
            except Exception as err:  # noqa: BLE001 - recorded: the run fails on it
                if not self.context.ok() or self._stop.is_set():
                    return
                self.error = f"{type(err).__name__}: {err}"
                return

    def graph_now(self) -> float:
        """The graph's time as this observer has seen it: now less its current lag."""
        return time.time() - min(max(self.rx_lag, 0.0), OBSERVER_MAX_LAG_S)

    def healthy(self) -> str | None:
        """Why the recording cannot be trusted now (None while it can)."""
        if self.error is not None:
            return f"observer stopped: {self.error}"
        if not self._thread.is_alive() and not self._stop.is_set():
            return "observer stopped: its thread ended"
        return None

    def call(self, client, request, timeout_s: float = 20.0):
        """``client`` (made on ``control``) called with ``request``: the response or None."""
        fut = client.call_async(request)
        deadline = time.monotonic() + timeout_s
        while not fut.done() and time.monotonic() < deadline:
            self._control_executor.spin_once(timeout_sec=0.05)
        return fut.result() if fut.done() else None

    def _on_traj(self, msg, info) -> None:
        t = time.time()
        data = [float(v) for v in msg.data]
        try:  # kept for the record: rclpy's message info has no publisher GID
            meta = {"source_timestamp": int(info["source_timestamp"]),
                    "publication_sequence_number": int(info["publication_sequence_number"])}
        except (KeyError, TypeError, ValueError):
            meta = {}
        with self.lock:
            self.trajectories.append((t, data, meta))
            self.ranges["trajectory"].add(t, data)

    def _on_motor(self, msg) -> None:
        t = time.time()
        with self.lock:
            self.motors.append((t, list(msg.data)))
            self.ranges["motor_command"].add(t, msg.data)

    def _on_ctrl(self, msg) -> None:
        now = time.time()
        t = stamp_s(msg.header.stamp) or now
        with self.lock:
            self.rx_lag = now - t
            self.ctrl.append((t, bool(msg.safe_state), float(msg.dt_s),
                              [float(u) for u in msg.output]))
            self.ranges["controller_output"].add(t, msg.output)
            self.ranges["setpoint"].add(t, msg.setpoint)
            if msg.safe_state and not self._safe:
                self.safe_entries.append(t)
            self._safe = bool(msg.safe_state)

    def _on_joints(self, msg) -> None:
        now = time.time()
        t = stamp_s(msg.header.stamp) or now
        with self.lock:
            lag = self.rx_lag = now - t
            for bound in self.lag_over:
                self.lag_over[bound] += lag > bound
            if lag > self.max_lag_s:
                self.max_lag_s, self.max_lag_at = lag, now
            self.joints.append((t, list(msg.position)))
            self.ranges["joint_states"].add(t, msg.position)

    def _on_audio(self, msg) -> None:
        """A chunk loud after WORD_GAP_S of quiet chunks: a word starts at its stamp."""
        samples = np.asarray(msg.samples, dtype=np.int16)
        if samples.size == 0 or msg.sample_rate == 0:
            return
        loud = float(np.sqrt(np.mean(samples.astype(np.float64) ** 2))) > ONSET_RMS
        if loud and self._quiet_s >= WORD_GAP_S:
            with self.lock:
                self.onsets.append(stamp_s(msg.header.stamp) or time.time())
        self._quiet_s = 0.0 if loud else self._quiet_s + samples.size / msg.sample_rate

    def _on_event(self, msg) -> None:
        t = time.time()
        ev = {"t": t, "decision": msg.decision, "nearest_word": msg.nearest_word,
              "speech_start": stamp_s(msg.speech_start), "speech_end": stamp_s(msg.speech_end),
              "stamp": stamp_s(msg.header.stamp), "published": [float(v) for v in msg.published]}
        with self.lock:
            self.events.append((t, ev))

    def _on_diag(self, msg) -> None:
        t = time.time()
        with self.lock:
            for st in msg.status:
                values = {kv.key: kv.value for kv in st.values}
                level = int.from_bytes(st.level, "little") if isinstance(st.level, bytes) \
                    else int(st.level)
                self.diag[st.name] = values
                self.diag_msg[st.name] = (t, level, st.message)
                if st.name in self.diag_history:
                    self.diag_history[st.name].append((t, level, st.message))
                if "callback_errors" in values:
                    errors = int(values["callback_errors"] or 0)
                    self.callback_errors[st.name] = max(errors,
                                                        self.callback_errors.get(st.name, 0))

    # helpers (all under the lock)
    def counter(self, node: str, key: str) -> int:
        """The newest value of a /diagnostics counter (0 when not seen)."""
        with self.lock:
            try:
                return int(self.diag.get(node, {}).get(key, 0))
            except ValueError:
                return 0

    def last_joints(self) -> tuple[float, list[float]] | None:
        """The newest joint state (time, positions)."""
        with self.lock:
            return self.joints[-1] if self.joints else None

    def joints_since(self, t0: float) -> list[tuple[float, list[float]]]:
        """Joint states received at or after ``t0``."""
        with self.lock:
            return [j for j in self.joints if j[0] >= t0]

    def trajectories_since(self, t0: float) -> list[tuple[float, list[float], dict]]:
        """Trajectories (any publisher) received at or after ``t0``."""
        with self.lock:
            return [x for x in self.trajectories if x[0] >= t0]

    def events_since(self, t0: float) -> list[dict]:
        """Utterance events received at or after ``t0``."""
        with self.lock:
            return [e for t, e in self.events if t >= t0]

    def subscribed(self, node_name: str, topic: str) -> bool:
        """Whether ``node_name`` has a subscription on ``topic`` in the graph."""
        return any(i.node_name == node_name
                   for i in self.node.get_subscriptions_info_by_topic(topic))

    def close(self) -> None:
        """Stop spinning, leave the graph."""
        self._stop.set()
        self._thread.join(timeout=3)
        self._executor.remove_node(self.node)
        self._control_executor.remove_node(self.control)
        self.node.destroy_node()
        self.control.destroy_node()
        self.context.try_shutdown()


def wait_for(pred: Callable[[], object], timeout_s: float, interval_s: float = 0.05):
    """Poll ``pred`` until it is truthy (returned) or the time is up (its last value)."""
    deadline = time.monotonic() + timeout_s
    while True:
        got = pred()
        if got or time.monotonic() >= deadline:
            return got
        time.sleep(interval_s)


def near(a, b, tol: float) -> bool:
    """Same length and every element within ``tol``."""
    return len(a) == len(b) and max(
        abs(float(x) - float(y)) for x, y in zip(a, b, strict=True)) <= tol


# --- the graph ------------------------------------------------------------------------
def rss_mib(pid: int) -> float | None:
    """Resident set size of ``pid`` in MiB (None once it is gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


PID_LINE = re.compile(r"\[launch\] (?:started (\w+) \(.*pid (\d+)\)|restarting (\w+) "
                      r"\(\d+/\d+\), pid (\d+))")


class NodePids:
    """The newest pid of a node, from ``pids()`` (a launcher's log names them)."""

    def pids(self) -> dict[str, list[int]]:
        """Every pid of every node, in start order."""
        raise NotImplementedError

    def pid(self, node: str) -> int | None:
        """The newest pid of ``node`` (None before its first start)."""
        got = self.pids().get(node) or []
        return got[-1] if got else None


class Graph(NodePids):
    """`speech-hand launch --on-exit restart` as a subprocess, its output in a log."""

    def __init__(self, wav: Path, work: Path, params: dict[str, dict[str, object]],
                 model: str = "", backend: str = "sim", nodes: tuple[str, ...] = (),
                 host=None, name: str = "launch") -> None:
        self.log_path = work / f"{name}.log"
        argv = [sys.executable, "-m", "speech_hand_cli.cli", "launch", "--source", "file",
                "--file", str(wav), "--loop", "--on-exit", "restart",
                "--max-restarts", "1000"] + (["--backend", backend] if backend != "sim"
                                             else [])
        for node, values in params.items():
            for key, value in values.items():
                argv += ["-p", f"{node}.{key}:={value}"]
        if model:
            argv += ["--model", model]
        if nodes:
            argv += ["--nodes", ",".join(nodes)]
        self.argv = host.argv(argv) if host is not None else argv
        with open(self.log_path, "w") as out:
            self.proc = subprocess.Popen(self.argv, stdout=out, stderr=subprocess.STDOUT,
                                         start_new_session=True)

    def log(self) -> str:
        """The launcher's output so far."""
        return self.log_path.read_text(errors="replace")

    def pids(self) -> dict[str, list[int]]:
        """Every pid of every node, in start order (from the launcher's log)."""
        out: dict[str, list[int]] = {n: [] for n in NODES}
        for m in PID_LINE.finditer(self.log()):
            name, pid = (m.group(1), m.group(2)) if m.group(1) else (m.group(3), m.group(4))
            out.setdefault(name, []).append(int(pid))
        return out

    @property
    def alive(self) -> bool:
        """Whether the launcher still runs."""
        return self.proc.poll() is None

    def stop(self) -> int:
        """SIGTERM to the launcher (it stops every node); its exit status."""
        self.stop_offset = len(self.log())  # what follows is the final shutdown
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                return self.proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                return self.proc.wait(timeout=30)
        return self.proc.returncode


class TwoHostGraph(NodePids):
    """The graph split over two hosts: a launcher on each, read as one ``Graph``.

    The log is host A's then host B's; after ``stop`` each launcher's shutdown lines
    follow both run logs, so ``stop_offset`` still splits the run from the shutdown.
    """

    def __init__(self, a: Graph, b: Graph) -> None:
        self.a, self.b = a, b
        self.argv = [a.argv, b.argv]
        self._stopped_at: tuple[int, int] | None = None

    def log(self) -> str:
        """Both launchers' output (run, then shutdown once stopped)."""
        la, lb = self.a.log(), self.b.log()
        if self._stopped_at is None:
            return la + lb
        sa, sb = self._stopped_at
        return la[:sa] + lb[:sb] + la[sa:] + lb[sb:]

    def pids(self) -> dict[str, list[int]]:
        """Every pid of every node, from both launchers."""
        out = self.a.pids()
        for node, pids in self.b.pids().items():
            out[node] = out.get(node, []) + pids
        return out

    @property
    def alive(self) -> bool:
        """Whether both launchers still run."""
        return self.a.alive and self.b.alive

    def stop(self) -> int:
        """Stop the speech host, then the hand's; the worse exit status."""
        self._stopped_at = (len(self.a.log()), len(self.b.log()))
        self.stop_offset = sum(self._stopped_at)
        return max(self.a.stop(), self.b.stop())


class MemorySampler(threading.Thread):
    """RSS of every node pid every ``period_s``: {pid: (node, [(t, MiB)])}."""

    def __init__(self, graph: Graph, period_s: float) -> None:
        super().__init__(daemon=True)
        self.graph, self.period_s = graph, period_s
        self.samples: dict[int, tuple[str, list[tuple[float, float]]]] = {}
        self.stop_event = threading.Event()

    def run(self) -> None:
        """Sample until stopped."""
        while not self.stop_event.wait(self.period_s):
            for node, pids in self.graph.pids().items():
                if not pids:
                    continue
                pid = pids[-1]
                mib = rss_mib(pid)
                if mib is not None:
                    self.samples.setdefault(pid, (node, []))[1].append((time.time(), mib))


# --- the run --------------------------------------------------------------------------
class ChaosRun:
    """Start the graph, inject the schedule's faults one at a time, check, report."""

    def __init__(self, schedule: list[Fault], minutes: float | None, seed: int, work: Path,
                 model: str = "", memory_min_span_s: float = 60.0, warmup_s: float = 20.0,
                 quiet_s: float = 30.0, say: Callable[[str], None] = print,
                 bus: str = "sim", hosts=None) -> None:
        self.schedule, self.minutes, self.seed, self.work = schedule, minutes, seed, work
        self.bus = bus
        self.hosts = hosts  # speech_hand_tests.netns.TwoHosts: this process runs in host b
        self.model = model
        self.memory_min_span_s, self.warmup_s, self.quiet_s = memory_min_span_s, warmup_s, quiet_s
        self.say = say
        self.params = {"traj_cnn": {"speaker_gate": "disabled", "diagnostics_period_s": 0.5},
                       "hand_driver": {"diagnostics_period_s": 0.5}}
        if bus != "sim":
            self.params["hand_driver"]["i2c_bus"] = bus
        self.faults: list[dict] = []
        self.foreign: list[tuple[float, float, list[list[float]]]] = []  # (t0, t1, gestures)
        self.burners: list[subprocess.Popen] = []
        self.max_age_s = 1.0
        self.hold_s = 2.0
        self.measurement_timeout_s = 0.2
        self.command_timeout_s = 0.2
        self.stale_decay_s = 0.05
        self.t_faults = time.time()

    # -- setup
    def _wav(self) -> Path:
        from hand_bringup.demo_audio import command_sequence, write_sequence

        samples, spoken = command_sequence(WORDS.split(","), voice=VOICE, gap_s=2.0)
        self.loop_s = samples.size / 16000
        self.spoken = [w.word for w in spoken]
        return write_sequence(self.work / "loop.wav", samples)

    def _read_params(self) -> None:
        """The documented times from the running nodes (their defaults otherwise)."""
        from rcl_interfaces.srv import GetParameters

        want = {"traj_cnn": ["max_decision_age_s"],
                "hand_driver": ["source_lost_hold_s", "measurement_timeout_s"],
                "hand_sim": ["command_timeout_s", "stale_decay_s"]}
        for node, names in want.items():
            if node not in graph_nodes(self.bus):
                continue
            client = self.obs.control.create_client(GetParameters, f"/{node}/get_parameters")
            if not client.wait_for_service(timeout_sec=20):
                self.say(f"[chaos] {node} parameters not readable: defaults assumed")
                self.obs.control.destroy_client(client)
                continue
            got = self.obs.call(client, GetParameters.Request(names=names), 20)
            if got is not None:
                for name, value in zip(names, got.values, strict=False):
                    setattr(self, name, float(value.double_value))
            self.obs.control.destroy_client(client)

    def _wait(self, pred: Callable[[], object], timeout_s: float, interval_s: float = 0.05,
              until: float | None = None):
        """``wait_for`` on the graph's clock as the observer sees it (``until``: an absolute
        graph time instead of ``timeout_s``): a lagging observer waits longer, no less."""
        deadline = until if until is not None else self.obs.graph_now() + timeout_s
        while True:
            got = pred()
            if got or self.obs.graph_now() >= deadline:
                return got
            time.sleep(interval_s)

    # -- the hand
    def _hand_near(self, gesture, tol: float = REACHED) -> bool:
        j = self.obs.last_joints()
        return j is not None and near(j[1], gesture, tol)

    def _relaxed(self) -> bool:
        j = self.obs.last_joints()
        return j is not None and max(j[1]) <= RELAXED

    def _time_to_relaxed(self, t0: float) -> float:
        """From ``t0`` to the stamp of the first relaxed joint state after it (to now if
        there is none yet): the hand's time, not this observer's."""
        t = next((t for t, p in self.obs.joints_since(t0) if max(p) <= RELAXED), None)
        return (t if t is not None else time.time()) - t0

    def _traj_cnn_trajectories_since(self, t0: float):
        return [x for x in self.obs.trajectories_since(t0) if not self._is_foreign(x[0], x[1])]

    def _holds_gesture(self) -> bool:
        """Whether the hand is at the newest gesture sent, and that one is closed."""
        with self.obs.lock:
            if not self.obs.trajectories or not self.obs.joints:
                return False
            _, data, _ = self.obs.trajectories[-1]
            pos = self.obs.joints[-1][1]
        return max(data) >= 0.7 and near(pos, data, REACHED)

    def _wait_for_closed_hand(self, timeout_s: float = 40.0) -> bool:
        """Until the hand holds a gesture traj_cnn sent (so a hold or relax shows)."""
        return bool(self._wait(self._holds_gesture, timeout_s))

    def _word_start_holding(self, timeout_s: float = 60.0) -> tuple[float | None, bool]:
        """The next word's start (its chunk's stamp) at which the hand holds a closed
        gesture (a word that opened it meanwhile does not count); and whether it holds."""
        since, deadline = self.obs.graph_now(), time.time() + timeout_s
        onset = None
        while time.time() < deadline:
            onset = self._wait(lambda s=since: next(
                (t for t in list(self.obs.onsets) if t > s), None), 20.0)
            if onset is None or self._holds_gesture():
                break
            since = onset
        return onset, self._holds_gesture()

    def _next_command_acts(self, since: float, timeout_s: float = 120.0) -> dict:
        """The first command decided after ``since`` that the fingers reach."""
        deadline = time.time() + timeout_s
        tried: list[str] = []
        seen = 0
        while time.time() < deadline:
            evs = [e for e in self.obs.events_since(since) if e["decision"] == "command"
                   and e["published"]]
            if len(evs) <= seen:
                time.sleep(0.1)
                continue
            dropped = [e["nearest_word"] for e in self.obs.events_since(since)
                       if e["t"] <= evs[seen]["t"] and e["decision"] == "stale_dropped"]
            ev = evs[seen]
            seen += 1
            window_end = (ev["stamp"] or ev["t"]) + REACH_S + LOAD_SLACK_S  # traj_cnn's
            reached = self._wait(lambda ev=ev: self._hand_near(ev["published"]) or
                                 self._superseded(ev), 0.0, until=window_end)
            if reached and self._hand_near(ev["published"]):
                return {"acted": True, "word": ev["nearest_word"],
                        "after_s": round(time.time() - since, 2),
                        "decision_after_s": round(ev["t"] - since, 2),
                        "commands_not_acted_before": tried,
                        "stale_dropped_before": dropped}
            tried.append(ev["nearest_word"])
        return {"acted": False, "commands_not_acted_before": tried,
                "after_s": round(time.time() - since, 2)}

    def _superseded(self, ev: dict) -> bool:
        """A newer trajectory than ``ev``'s arrived (so its gesture need not be reached).

        traj_cnn publishes the trajectory just before its event, but the two topics may
        reach this observer in either order: ``ev``'s own trajectory (the first with its
        values from 1 s before the event on) is not newer, whenever it arrived."""
        near_ev = self.obs.trajectories_since(ev["t"] - 1.0)
        own = next((k for k, (_, data, _) in enumerate(near_ev)
                    if near(data, ev["published"], 1e-4)), None)
        t_own = near_ev[own][0] if own is not None else ev["t"]
        return any(t >= max(t_own, ev["t"]) and k != own
                   for k, (t, _, _) in enumerate(near_ev))

    # -- faults
    def _is_foreign(self, t: float, data) -> bool:
        return any(t0 <= t <= t1 + 3.0 and any(near(data, g, 1e-4) for g in gestures)
                   for t0, t1, gestures in self.foreign)

    def _restart(self, node: str, old_pid: int, timeout_s: float = 60.0) -> float | None:
        """Time the launcher's log names a new pid for ``node``; None if it did not."""
        got = self._wait(lambda: (self.graph.pid(node) or old_pid) != old_pid, timeout_s, 0.1)
        return time.time() if got else None

    def fault_kill(self, f: Fault) -> dict:
        """SIGKILL or SIGTERM of ``f.node``; the state its death should bring; the restart."""
        sig = signal.SIGKILL if f.kind == "sigkill" else signal.SIGTERM
        rec: dict = {}
        if f.node in ("traj_cnn", "hand_driver"):
            rec["hand_closed_before"] = self._wait_for_closed_hand()
        pid = self.graph.pid(f.node)
        assert pid is not None
        before_traj = self.obs.last_joints()
        t_kill = time.time()
        os.kill(pid, sig)
        rec.update({"pid": pid, "t": t_kill})
        if f.node == "traj_cnn":
            lost = LEASE_S if sig == signal.SIGKILL else GRAPH_READ_S
            bound = lost + self.hold_s + OPEN_S
            rec["rule"] = (f"hand holds {self.hold_s:g} s (source_lost_hold_s) after the source "
                           f"is lost ({lost:g} s), then relaxes: relaxed within {bound:g} s "
                           f"(+{LOAD_SLACK_S:g} s load slack), not before {self.hold_s:g} s")
            got = self._wait(lambda: self._relaxed() or self._traj_cnn_trajectories_since(
                t_kill + 0.2), bound + LOAD_SLACK_S + 5.0)
            superseded = bool(self._traj_cnn_trajectories_since(t_kill + 0.2))
            t_state = self._time_to_relaxed(t_kill)
            rec.update(time_to_state_s=round(t_state, 2), bound_s=bound + LOAD_SLACK_S,
                       superseded=superseded)
            closed = before_traj is not None and max(before_traj[1]) >= CLOSED
            held_ok = not closed or superseded or t_state >= self.hold_s - 0.1
            rec["state_ok"] = bool(got) and (superseded or t_state <= bound + LOAD_SLACK_S) \
                and held_ok
            rec["held_ok"] = held_ok
        elif f.node == "hand_sim":
            bound = self.measurement_timeout_s + 0.1
            rec["rule"] = (f"driver safe state (controller_state.safe_state, motor commands 0) "
                           f"within measurement_timeout_s {self.measurement_timeout_s:g} s + "
                           f"one late cycle ({bound:g} s, +{LOAD_SLACK_S:g} s load slack)")

            def safe():
                with self.obs.lock:
                    ctrl = [c for c in self.obs.ctrl if c[0] >= t_kill and c[1]]
                    motors = [m for m in self.obs.motors if ctrl and m[0] >= ctrl[0][0]]
                return ctrl[0][0] if ctrl and motors and motors[-1][1] == [0.0] * 5 else None
            t_safe = self._wait(safe, bound + LOAD_SLACK_S + 5.0)
            rec.update(time_to_state_s=round(t_safe - t_kill, 3) if t_safe else None,
                       bound_s=bound + LOAD_SLACK_S)
            rec["state_ok"] = bool(t_safe) and t_safe - t_kill <= bound + LOAD_SLACK_S
            with self.obs.lock:  # a control cycle that stalled shows as a long dt_s
                cycles = [c for c in self.obs.ctrl if t_kill - 0.5 <= c[0] <= t_kill + 3.0]
            rec["longest_control_cycle_s"] = round(max((c[2] for c in cycles), default=0.0), 3)
            rec["safe_on_diagnostics"] = bool(self._wait(lambda: any(
                t >= t_kill and m.startswith("safe state")
                for t, _, m in list(self.obs.diag_history["hand_driver"])), 5.0))
        elif f.node == "hand_driver" and self.bus != "sim":
            rec["rule"] = ("the emulated boards live in the driver's process and die with it; "
                           "the restarted driver's boards start open with the relax command: "
                           "its first joint state is relaxed")
            got = self._wait(lambda: self.obs.joints_since(t_kill), 60.0)
            first = got[0] if got else None
            rec.update(time_to_state_s=round(first[0] - t_kill, 2) if first else None,
                       bound_s=None, first_joint_state=first[1] if first else None)
            rec["state_ok"] = first is not None and max(first[1]) <= RELAXED
        elif f.node == "hand_driver":
            bound = self.command_timeout_s + 5 * self.stale_decay_s + OPEN_S
            rec["rule"] = (f"hand_sim decays stale commands after command_timeout_s "
                           f"{self.command_timeout_s:g} s, a restarted driver starts relaxed: "
                           f"relaxed within {bound:g} s (+{LOAD_SLACK_S:g} s load slack)")
            got = self._wait(lambda: self._relaxed() or self._traj_cnn_trajectories_since(
                t_kill + 0.2), bound + LOAD_SLACK_S + 5.0)
            superseded = not self._relaxed() and bool(
                self._traj_cnn_trajectories_since(t_kill + 0.2))
            t_state = self._time_to_relaxed(t_kill)
            rec.update(time_to_state_s=round(t_state, 2), bound_s=bound + LOAD_SLACK_S,
                       superseded=superseded)
            rec["state_ok"] = bool(got) and (superseded or t_state <= bound + LOAD_SLACK_S)
        else:  # audio_capture: no audio, nothing decided: the hand holds what it had
            rec["rule"] = ("no rule acts: with the audio gone the hand holds (or finishes "
                           "reaching) its last command: checked from 1 s after the kill, "
                           f"within {REACH_S:g} s + {LOAD_SLACK_S:g} s")
            time.sleep(1.0)

            def holds():
                with self.obs.lock:
                    last = self.obs.trajectories[-1][1] if self.obs.trajectories else None
                return last is None or self._hand_near(last)
            got = self._wait(holds, REACH_S + LOAD_SLACK_S)
            rec.update(time_to_state_s=round(time.time() - t_kill, 2),
                       bound_s=REACH_S + LOAD_SLACK_S, state_ok=bool(got))
        t_back = self._restart(f.node, pid)
        rec["restarted_after_s"] = round(t_back - t_kill, 2) if t_back else None
        rec["state_ok"] = rec["state_ok"] and t_back is not None
        if f.node == "hand_sim" and t_back:
            t_resumed = self._wait(lambda: any(c[0] > t_back and not c[1]
                                             for c in list(self.obs.ctrl)), 60.0)
            rec["control_resumed_after_s"] = round(time.time() - t_kill, 2) if t_resumed \
                else None
        rec["next_command"] = self._next_command_acts(t_back or time.time())
        return rec

    def fault_sigstop(self, f: Fault) -> dict:
        """SIGSTOP traj_cnn for ``f.duration_s``, SIGCONT; hold/relax and no stale replay."""
        rec: dict = {"hand_closed_before": self._wait_for_closed_hand()}
        pid = self.graph.pid("traj_cnn")
        assert pid is not None
        skipped0 = self.obs.counter("traj_cnn", "stale_chunks_skipped")
        t0 = time.time()
        os.kill(pid, signal.SIGSTOP)
        try:
            time.sleep(f.duration_s)
        finally:
            os.kill(pid, signal.SIGCONT)
        t_cont = time.time()
        stopped = t_cont - t0
        relax_from = LEASE_S + self.hold_s
        ok, relaxed_at = self._held_then_relaxed(t0, t_cont, rec["hand_closed_before"])
        rec.update(pid=pid, t=t0, stopped_s=round(stopped, 2),
                   relaxed_during_stop_after_s=None if relaxed_at is None else
                   round(relaxed_at, 2))
        rec["rule"] = (f"liveliness lapses after {LEASE_S:g} s, the hand holds "
                       f"{self.hold_s:g} s more, then relaxes (so a stop shorter than "
                       f"{relax_from:g} s never relaxes it, one longer than "
                       f"{relax_from + OPEN_S + LOAD_SLACK_S:g} s must); after SIGCONT the "
                       f"backlog older than max_decision_age_s {self.max_age_s:g} s is "
                       "skipped, never acted on")
        if stopped > self.max_age_s + 0.5:  # a backlog older than the limit existed
            skipped = self._wait(lambda: self.obs.counter(
                "traj_cnn", "stale_chunks_skipped") > skipped0, 15.0)
            rec["stale_chunks_skipped"] = self.obs.counter(
                "traj_cnn", "stale_chunks_skipped") - skipped0
            ok = ok and bool(skipped)
        rec.update(state_ok=ok, time_to_state_s=round(relaxed_at, 2) if relaxed_at else 0.0,
                   bound_s=relax_from + OPEN_S + LOAD_SLACK_S)
        rec["next_command"] = self._next_command_acts(t_cont)
        return rec

    def _held_then_relaxed(self, t0: float, t1: float, closed: bool
                           ) -> tuple[bool, float | None]:
        """Whether the hand, closed at ``t0`` and its source gone until ``t1``, kept to
        "hold source_lost_hold_s after the lease, then relax"; when it relaxed (s)."""
        relax_from = LEASE_S + self.hold_s
        relaxed_at = next((t - t0 for t, p in self.obs.joints_since(t0)
                           if max(p) <= RELAXED and t <= t1), None)
        ok = True
        if closed and t1 - t0 < relax_from - 0.2:
            ok = relaxed_at is None or relaxed_at >= relax_from - 0.2
        if closed and t1 - t0 > relax_from + OPEN_S + LOAD_SLACK_S:
            ok = relaxed_at is not None
        return ok, relaxed_at

    def fault_link_down(self, f: Fault) -> dict:
        """The link between the hosts down for ``f.duration_s`` from a word's start: the
        hand holds, then relaxes; nothing said meanwhile is acted on late; the next acts."""
        self._wait_for_closed_hand()
        onset, holding = self._word_start_holding()
        rec: dict = {"hand_closed_before": holding}
        t0 = self.hosts.link_down()
        try:
            time.sleep(f.duration_s)
        finally:
            t_up = self.hosts.link_up()
        down = t_up - t0
        ok, relaxed_at = self._held_then_relaxed(t0, t_up, rec["hand_closed_before"])
        relax_from = LEASE_S + self.hold_s
        rec.update(t=t0, down_s=round(down, 2),
                   word_started_before_cut_s=None if onset is None else round(t0 - onset, 2),
                   relaxed_during_outage_after_s=None if relaxed_at is None else
                   round(relaxed_at, 2))
        rec["rule"] = (f"the driver loses traj_cnn's liveliness after {LEASE_S:g} s, holds "
                       f"{self.hold_s:g} s more, then relaxes (an outage shorter than "
                       f"{relax_from:g} s never relaxes the hand, one longer than "
                       f"{relax_from + OPEN_S + LOAD_SLACK_S:g} s must); a trajectory "
                       "delivered after the link returns is at most max_decision_age_s "
                       f"{self.max_age_s:g} s (+{TRANSIT_SLACK_S:g} s transit) old")
        rec["next_command"] = self._next_command_acts(t_up)
        limit = self.max_age_s + TRANSIT_SLACK_S
        late = [round(t - meta["source_timestamp"] / 1e9, 2)
                for t, _, meta in self._traj_cnn_trajectories_since(t_up)
                if meta.get("source_timestamp") and t - meta["source_timestamp"] / 1e9 > limit]
        rec.update(late_deliveries_s=late, word_heard=onset is not None,
                   state_ok=ok and not late and onset is not None,
                   time_to_state_s=round(relaxed_at, 2) if relaxed_at else 0.0,
                   bound_s=relax_from + OPEN_S + LOAD_SLACK_S)
        return rec

    def fault_bad_audio(self, f: Fault) -> dict:
        """``f.count`` rounds of four bad AudioChunks: each rejected and counted once."""
        from hand_msgs.msg import AudioChunk

        keys = ("rejected_empty", "rejected_malformed", "rejected_oversized", "rejected_rate")
        pid = self.graph.pid("traj_cnn")
        base = {k: self.obs.counter("traj_cnn", k) for k in keys}
        t0 = time.time()
        readers = 1 + (self.hosts is not None)  # traj_cnn (+ the observer's onset reader)
        ok = bool(self._wait(lambda: self.obs.audio_pub.get_subscription_count() >= readers,
                             20))
        per_round = {"rejected_empty": AudioChunk(seq=900000, sample_rate=16000, channels=1),
                     "rejected_malformed": AudioChunk(seq=900001, sample_rate=16000,
                                                      channels=2, samples=[1, 2, 3]),
                     "rejected_oversized": AudioChunk(seq=900002, sample_rate=16000,
                                                      channels=1, samples=[7] * 80000),
                     "rejected_rate": AudioChunk(seq=900003, sample_rate=96001, channels=1,
                                                 samples=[0] * 1600)}
        counted = True
        for k in range(f.count):
            for msg in per_round.values():
                self.obs.audio_pub.publish(msg)
            # One round at a time, well within traj_cnn's queue of 50; the next once this
            # one is counted, however busy the machine.
            counted = counted and bool(self._wait(lambda k=k: all(
                self.obs.counter("traj_cnn", key) >= base[key] + k + 1 for key in keys), 30))
        got = {k: self.obs.counter("traj_cnn", k) - base[k] for k in keys}
        t_state = time.time() - t0
        warn = self._wait(lambda: self.obs.diag_msg.get("traj_cnn", (0, 0, ""))[1] >= 1, 5)
        same_pid = self.graph.pid("traj_cnn") == pid
        rec = {"t": t0, "rounds": f.count, "counted": got, "warn_on_diagnostics": bool(warn),
               "rule": "each bad chunk rejected and counted once on /diagnostics (WARN); "
                       "none moves the hand; the graph keeps working",
               "time_to_state_s": round(t_state, 2), "bound_s": None}
        rec["state_ok"] = ok and counted and same_pid and all(
            v == f.count for v in got.values())
        rec["next_command"] = self._next_command_acts(time.time())
        return rec

    def fault_foreign(self, f: Fault) -> dict:
        """A second /hand/trajectory publisher: a burst of ``f.count`` valid gestures."""
        from std_msgs.msg import Float32MultiArray

        pub = self.obs.control.create_publisher(Float32MultiArray, "/hand/trajectory", 10)
        matched = self._wait(lambda: pub.get_subscription_count() >= 2, 20)  # driver + us
        accept = self.obs.diag.get("hand_driver", {}).get("accept_from", "*")
        refused0 = self.obs.counter("hand_driver", "trajectories_refused")
        gestures = [FOREIGN_GESTURES[i % len(FOREIGN_GESTURES)] for i in range(f.count)]
        t0 = time.time()
        interval = f.duration_s or 0.3  # between gestures
        self.foreign.append((t0, t0 + interval * f.count + 1.0, gestures))
        for g in gestures:
            t1 = time.time()  # the last one's
            pub.publish(Float32MultiArray(data=[float(v) for v in g]))
            time.sleep(interval)
        rec: dict = {"t": t0, "gestures": f.count, "accept_from": accept,
                     "publisher_matched": bool(matched)}
        last = gestures[-1]
        if accept in ("*", "", "['*']"):
            rec["rule"] = ("accept_from ['*']: the driver follows any publisher, so the hand "
                           f"reaches the last foreign gesture within {REACH_S:g} s "
                           f"(+{LOAD_SLACK_S:g} s) unless traj_cnn sends a newer command")
            got = self._wait(lambda: self._hand_near(last) or self._traj_cnn_trajectories_since(
                t1), REACH_S + LOAD_SLACK_S)
            rec["state_ok"] = bool(got)
            rec["superseded"] = not self._hand_near(last) and bool(got)
        else:
            rec["rule"] = (f"accept_from [{accept}]: every foreign trajectory refused and "
                           "counted (trajectories_refused); the hand does not follow")
            got = self._wait(lambda: self.obs.counter("hand_driver", "trajectories_refused")
                           >= refused0 + f.count, 10)
            rec["state_ok"] = bool(got) and not self._hand_near(last, 0.02)
        rec.update(time_to_state_s=round(time.time() - t1, 2), bound_s=REACH_S + LOAD_SLACK_S)
        self.obs.control.destroy_publisher(pub)
        rec["next_command"] = self._next_command_acts(time.time())
        return rec

    def fault_cpu_burn(self, f: Fault) -> dict:
        """``f.count`` ``yes`` burners for ``f.duration_s``: commands must still act."""
        t0 = time.time()
        safe0 = len(self.obs.safe_entries)
        for _ in range(f.count):
            self.burners.append(subprocess.Popen(["yes"], stdout=subprocess.DEVNULL))
        try:
            during = self._next_command_acts(t0, timeout_s=max(f.duration_s, 5.0) + 60.0)
            rest = f.duration_s - (time.time() - t0)
            if rest > 0:
                time.sleep(rest)
        finally:
            self._stop_burners()
        load = os.getloadavg()[0]
        rec = {"t": t0, "burners": f.count, "burn_s": round(time.time() - t0, 1),
               "load_1min_after": round(load, 2),
               "rule": "no rule: the graph keeps acting on commands under load",
               "command_during_burn": during, "state_ok": during["acted"],
               "time_to_state_s": during.get("after_s"), "bound_s": None,
               "safe_state_entries_during": len(self.obs.safe_entries) - safe0}
        rec["next_command"] = self._next_command_acts(time.time())
        return rec

    def _set_driver(self, client, **values) -> bool:
        """Set hand_driver parameters (in this order) through ``client``; all taken."""
        from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
        from rcl_interfaces.srv import SetParameters

        params = []
        for name, v in values.items():
            value = ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=v) \
                if isinstance(v, int) else \
                ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=float(v))
            params.append(Parameter(name=name, value=value))
        got = self.obs.call(client, SetParameters.Request(parameters=params), 30.0)
        return got is not None and all(r.successful for r in got.results)

    def _driver_log_time(self, text: str, offset: int, timeout_s: float) -> float | None:
        """The stamp of the first hand_driver log line containing ``text`` after
        ``offset`` in the launcher's log (the node's own clock, not this observer's)."""
        pattern = re.compile(r"\[hand_driver\] \[\w+\] \[(\d+\.\d+)\] \[hand_driver\]: "
                             + re.escape(text))
        m = self._wait(lambda: pattern.search(self.graph.log()[offset:]), timeout_s, 0.1)
        return float(m.group(1)) if m else None

    def fault_i2c_nack(self, f: Fault) -> dict:
        """The emulated bus NACKs the chip at ``f.count`` for ``f.duration_s`` (set live)."""
        from rcl_interfaces.srv import SetParameters

        address, window = f.count, f.duration_s
        chip = I2C_CHIPS.get(address, "?")
        bound = self.measurement_timeout_s + 0.1
        rec: dict = {"address": f"0x{address:02X}", "chip": chip,
                     "hand_closed_before": self._wait_for_closed_hand()}
        rec["rule"] = (f"I2C bus still failing after its bounded retries ({chip} NACKs): "
                       "safe state (controller_state.safe_state, outputs at the relax "
                       f"command 0) within measurement_timeout_s {self.measurement_timeout_s:g}"
                       f" s + one late cycle ({bound:g} s, +{LOAD_SLACK_S:g} s load slack) "
                       "of the first NACK, ERROR 'safe state' on /diagnostics, transfer "
                       "errors counted; control resumes within the same time once the "
                       "NACKs stop")
        client = self.obs.control.create_client(SetParameters, "/hand_driver/set_parameters")
        try:
            served = client.wait_for_service(timeout_sec=30)
            errors0 = self.obs.counter("hand_driver", "i2c.transfer_errors")
            offset = len(self.graph.log())
            t0 = time.time()
            set_ok = served and self._set_driver(client, emulated_nack_after_s=0.0,
                                                 emulated_nack_for_s=window,
                                                 emulated_nack_address=address)
            rec.update(t=t0, parameters_set=bool(set_ok),
                       set_took_s=round(time.time() - t0, 2))
            t_nack = self._driver_log_time(f"emulated bus: NACKing address 0x{address:02X}",
                                           offset, 30.0) if set_ok else None
            start = t_nack if t_nack is not None else t0

            def safe():
                with self.obs.lock:
                    got = next((c for c in self.obs.ctrl if c[0] >= start - 0.02 and c[1]
                                and c[3] == [0.0] * 5), None)
                return got[0] if got else None
            t_safe = self._wait(safe, bound + LOAD_SLACK_S + 5.0) if set_ok else None
            t_clear = self._driver_log_time("emulated bus: faults cleared", offset,
                                            window + 30.0) if set_ok else None

            def resumed():
                with self.obs.lock:
                    got = next((c for c in self.obs.ctrl if t_clear and c[0] >= t_clear
                                and not c[1]), None)
                return got[0] if got else None
            t_back = self._wait(resumed, bound + LOAD_SLACK_S + 5.0) if t_clear else None
            rec["safe_on_diagnostics"] = any(
                t >= t0 and level >= 2 and m.startswith("safe state")
                for t, level, m in list(self.obs.diag_history["hand_driver"]))
            cleared = self._set_driver(client, emulated_nack_address=-1) if served else False
        finally:
            self.obs.control.destroy_client(client)
        counted = bool(self._wait(lambda: self.obs.counter(
            "hand_driver", "i2c.transfer_errors") > errors0, 10.0))
        rec.update(nack_logged=t_nack is not None,
                   time_to_state_s=round(t_safe - start, 3) if t_safe else None,
                   bound_s=bound + LOAD_SLACK_S,
                   nack_s=round(t_clear - t_nack, 2) if t_clear and t_nack else None,
                   resumed_after_clear_s=round(t_back - t_clear, 3) if t_back else None,
                   transfer_errors_counted=counted, address_cleared=bool(cleared))
        rec["state_ok"] = bool(set_ok and t_nack and t_safe and t_back and counted) and \
            t_safe - start <= bound + LOAD_SLACK_S and t_back - t_clear <= bound + LOAD_SLACK_S
        rec["next_command"] = self._next_command_acts(time.time())
        return rec

    def _stop_burners(self) -> None:
        for p in self.burners:
            if p.poll() is None:
                p.kill()
                p.wait(timeout=10)
        self.burners.clear()

    # -- the whole run
    def run(self) -> dict:
        """The whole run; the result (checks, figures, every fault)."""
        t_start = time.time()
        wav = self._wav()
        self.obs = Observer(onsets=self.hosts is not None)
        backend = "sim" if self.bus == "sim" else "i2c"
        if self.hosts is None:
            self.graph = Graph(wav, self.work, self.params, self.model, backend)
        else:  # the speech side on host a; the hand, and this observer, on host b
            hand = tuple(n for n in graph_nodes(self.bus) if n not in SPEECH_HOST_NODES)
            self.graph = TwoHostGraph(
                Graph(wav, self.work, self.params, self.model, backend, SPEECH_HOST_NODES,
                      self.hosts.a, "launch_speech_host"),
                Graph(wav, self.work, self.params, self.model, backend, hand,
                      name="launch_hand_host"))
        self.mem = MemorySampler(self.graph, 2.0)
        result: dict = {"seed": self.seed, "minutes": self.minutes, "bus": self.bus,
                        "hosts": "one" if self.hosts is None else "two",
                        "words": self.spoken,
                        "loop_s": round(self.loop_s, 2), "argv": self.graph.argv,
                        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                                    "load_at_start": [round(x, 2) for x in os.getloadavg()]},
                        "slack": {"load_slack_s": LOAD_SLACK_S,
                                  "transit_slack_s": TRANSIT_SLACK_S}}
        try:
            up = wait_for(lambda: "started audio_capture" in self.graph.log()
                          or not self.graph.alive, 180, 0.2)
            if not up or not self.graph.alive:
                raise RuntimeError("the graph did not start:\n" + self.graph.log()[-3000:])
            self.mem.start()
            self._read_params()
            first = self._next_command_acts(time.time() - 5.0, timeout_s=120)
            result["first_command"] = first
            if not first["acted"]:
                raise RuntimeError("no spoken command acted before any fault:\n" +
                                   self.graph.log()[-3000:])
            t_faults = self.t_faults = time.time()
            result["startup_s"] = round(t_faults - t_start, 1)
            end = t_faults + self.minutes * 60.0 - self.quiet_s if self.minutes else None
            for i, f in enumerate(self.schedule):
                if end is not None and time.time() >= end:
                    break
                time.sleep(f.gap_s)
                if not self.graph.alive:
                    raise RuntimeError("the launcher exited:\n" + self.graph.log()[-3000:])
                self.say(f"[chaos] {time.time() - t_faults:6.1f} s  fault {i + 1}: {f.kind} "
                         f"{f.node} {f.duration_s or ''}")
                handler = {"sigkill": self.fault_kill, "sigterm": self.fault_kill,
                           "sigstop": self.fault_sigstop, "bad_audio": self.fault_bad_audio,
                           "foreign_traj": self.fault_foreign,
                           "cpu_burn": self.fault_cpu_burn,
                           "i2c_nack": self.fault_i2c_nack,
                           "link_down": self.fault_link_down}[f.kind]
                rec = {"index": i, **asdict(f), **handler(f)}
                if self.obs.healthy():  # its verdicts would be false: stop with the reason
                    raise RuntimeError(f"{self.obs.healthy()} (during fault {i + 1}, "
                                       f"{f.kind} {f.node})")
                rec["t"] = round(rec["t"] - t_faults, 2)
                self.faults.append(rec)
                self.say(f"[chaos]          -> state_ok={rec['state_ok']} "
                         f"t={rec.get('time_to_state_s')} next={rec['next_command']}")
            remaining = (end + self.quiet_s - time.time()) if end else self.quiet_s
            time.sleep(max(self.quiet_s, remaining))  # quiet: the last memory samples
            result["fault_s"] = round(time.time() - t_faults, 1)
        finally:
            self._stop_burners()
            self.mem.stop_event.set()
            result["machine"]["load_at_end"] = [round(x, 2) for x in os.getloadavg()]
            result["launcher_status"] = self.graph.stop()
            self.obs.close()
        log = self.graph.log()
        (self.work / "launch.log").write_text(log)
        result.update(self.analyse(log))
        return result

    # -- verdict
    def analyse(self, log: str) -> dict:
        """The six checks over the recording, the figures."""
        obs = self.obs
        # (1) every traj_cnn trajectory, paired with its event: its age at receipt
        events = [e for _, e in obs.events]
        used: set[int] = set()
        ages, unattributed, foreign_n = [], [], 0

        def sent(e: dict) -> float:  # the event's header stamp (its receipt if it has none)
            return e["stamp"] or e["t"]

        for t, data, info in obs.trajectories:
            if self._is_foreign(t, data):
                foreign_n += 1
                continue
            # judged at its publication (DDS source timestamp), not at this observer's
            # receipt: the observer's lag is not the graph's; and paired by the event's own
            # stamp, since across a link outage an event can arrive seconds late
            published = info.get("source_timestamp", 0) / 1e9 or t
            best = None
            for k, e in enumerate(events):
                if k in used or not e["published"] or not near(e["published"], data, 1e-4):
                    continue
                if -1.0 <= sent(e) - published <= 5.0 and (best is None or abs(
                        sent(events[best]) - published) > abs(sent(e) - published)):
                    best = k
            if best is None:
                unattributed.append([round(t, 3), data])
                continue
            used.add(best)
            end = events[best]["speech_end"]
            ages.append((published - end, events[best]["stamp"] - end,
                         events[best]["nearest_word"], t, t - end))
        limit = self.max_age_s + TRANSIT_SLACK_S
        too_old = [{"t": round(t, 3), "age_at_publish_s": round(a, 3),
                    "age_at_event_s": round(b, 3), "age_at_receipt_s": round(r, 3),
                    "word": w}
                   for a, b, w, t, r in ages if a > limit]
        decisions = [e["decision"] for e in events]
        check1 = {"ok": not too_old and not unattributed, "limit_s": limit,
                  "traj_cnn_trajectories": len(ages), "foreign_trajectories": foreign_n,
                  "unattributed": unattributed[:10], "too_old": too_old[:10],
                  "max_age_at_publish_s": round(max((a for a, *_ in ages), default=0.0), 3),
                  "max_age_at_receipt_s": round(max((a[4] for a in ages), default=0.0), 3),
                  "max_age_at_event_s": round(max((b for _, b, *_ in ages), default=0.0), 3),
                  "stale_dropped_decisions": decisions.count("stale_dropped"),
                  "decisions": {d: decisions.count(d) for d in sorted(set(decisions))}}
        # (2) ranges
        ranges = {k: {"min": None if math.isinf(r.seen_min) else round(r.seen_min, 4),
                      "max": None if math.isinf(r.seen_max) else round(r.seen_max, 4),
                      "samples": r.samples, "out_of_range": r.bad, "examples": r.examples}
                  for k, r in obs.ranges.items()}
        strict = all(ranges[k]["out_of_range"] == 0 for k in
                     ("motor_command", "controller_output", "trajectory"))
        sp = ranges["setpoint"]
        check2 = {"ok": strict and sp["out_of_range"] == 0, "ranges": ranges,
                  # the known defect's signature: only setpoints, and only just outside
                  "signature": strict and sp["out_of_range"] > 0 and sp["min"] >= -0.02
                  and sp["max"] <= 1.02}
        # (3), (4)
        bad_state = [f["index"] for f in self.faults if not f["state_ok"]]
        not_acted = [f["index"] for f in self.faults if not f["next_command"]["acted"]]
        check3 = {"ok": not bad_state, "failed_faults": bad_state}
        check4 = {"ok": not not_acted, "failed_faults": not_acted,
                  "acted": sum(1 for f in self.faults if f["next_command"]["acted"])}
        # (5) memory per incarnation
        per_node: dict[str, list[dict]] = {}
        event_times = [t for t, _ in obs.events]
        for pid, (node, samples) in self.mem.samples.items():
            if not samples:
                continue
            t_first = samples[0][0]
            if node == "traj_cnn":  # warm-up starts once the model is loaded and deciding
                t_first = next((t for t in event_times if t >= t_first), samples[-1][0])
            warm = [s for s in samples if s[0] >= t_first + self.warmup_s]
            entry = {"pid": pid, "lived_s": round(samples[-1][0] - samples[0][0], 1)}
            if warm and warm[-1][0] - warm[0][0] >= self.memory_min_span_s:
                w0 = sorted(m for _, m in warm[:3])[len(warm[:3]) // 2]
                w1 = sorted(m for _, m in warm[-3:])[len(warm[-3:]) // 2]
                entry.update(warm_mib=round(w0, 1), end_mib=round(w1, 1),
                             span_s=round(warm[-1][0] - warm[0][0], 1),
                             growth=round((w1 - w0) / w0, 4))
            per_node.setdefault(node, []).append(entry)
        evaluated = [e for v in per_node.values() for e in v if "growth" in e]
        check5 = {"ok": bool(evaluated) and all(e["growth"] < MEMORY_LIMIT for e in evaluated),
                  "limit": MEMORY_LIMIT, "min_span_s": self.memory_min_span_s,
                  "warmup_s": self.warmup_s, "per_node": per_node,
                  "nodes_evaluated": sorted({n for n, v in per_node.items()
                                             if any("growth" in e for e in v)})}
        # (6) errors: tracebacks and guarded-callback errors in the nodes' output during
        # the run (the final shutdown apart), callback_errors on /diagnostics
        stop_at = getattr(self.graph, "stop_offset", len(log))
        run_lines, final_lines = log[:stop_at].splitlines(), log[stop_at:].splitlines()
        tracebacks = [line for line in log.splitlines() if "Traceback" in line]

        def callback_errors(lines: list[str]) -> list[str]:
            return [line for line in lines if "callback errors so far" in line]

        def shutdown_race(line: str) -> bool:  # a publish after SIGTERM shut rclpy down
            return "context is invalid" in line

        run_errors = callback_errors(run_lines)
        check6 = {"ok": not tracebacks and not any(v > 0 for v in obs.callback_errors.values())
                  and not [x for x in run_errors if not shutdown_race(x)],
                  "tracebacks": tracebacks[:10],
                  "callback_errors_on_diagnostics": dict(obs.callback_errors),
                  "callback_error_lines": [x for x in run_errors if not shutdown_race(x)][:10]}
        check7 = {"ok": not [x for x in run_errors + callback_errors(final_lines)
                             if shutdown_race(x)], "signature": True,
                  "rule": "a SIGTERMed node stops quietly (no callback error logged)",
                  "during_run": [x for x in run_errors if shutdown_race(x)][:10],
                  "at_final_stop": [x for x in callback_errors(final_lines)
                                    if shutdown_race(x)][:10]}
        # (8) the observer itself: alive throughout, never later than the load slack
        lag_ok = obs.max_lag_s <= OBSERVER_MAX_LAG_S
        check8 = {"ok": obs.healthy() is None and lag_ok,
                  "rule": f"every joint state received at most {OBSERVER_MAX_LAG_S:g} s after "
                          "its stamp, the observer's thread alive to the end",
                  "error": obs.healthy() or (None if lag_ok else
                                              f"observer lagged {obs.max_lag_s:.2f} s at "
                                              f"{obs.max_lag_at - self.t_faults:.1f} s"),
                  "max_lag_s": round(obs.max_lag_s, 3),
                  "samples_later_than_s": {f"{k:g}": v for k, v in obs.lag_over.items()}}
        checks = {"observer": check8,  # first: a lagging observer explains the rest
                  "no_stale_gesture": check1, "values_in_range": check2,
                  "documented_state": check3, "command_after_fault": check4,
                  "memory": check5, "no_errors": check6, "clean_sigterm": check7}
        for name, defect in KNOWN_DEFECTS.items():
            if name in checks and not checks[name]["ok"] and checks[name].get("signature"):
                checks[name]["known_failure"] = defect
        kinds: dict[str, int] = {}
        for f in self.faults:
            key = fault_key(f)
            kinds[key] = kinds.get(key, 0) + 1
        worst: dict[str, float] = {}
        for f in self.faults:
            if f.get("time_to_state_s") is None or f["kind"] in ("bad_audio", "cpu_burn"):
                continue
            key = fault_key(f)
            worst[key] = max(worst.get(key, 0.0), float(f["time_to_state_s"]))
        restarts = [f for f in self.faults if f["kind"] in ("sigkill", "sigterm")]
        figures = {"faults_per_kind": kinds, "faults_total": len(self.faults),
                   "observer_max_lag_s": round(obs.max_lag_s, 3),
                   "worst_time_to_state_s": worst,
                   "commands_acted_after_restarts": sum(
                       1 for f in restarts if f["next_command"]["acted"]),
                   "restarts": len(restarts),
                   "worst_command_after_restart_s": max(
                       (f["next_command"]["after_s"] for f in restarts
                        if f["next_command"]["acted"]), default=None),
                   "memory_growth_max_per_node": {
                       n: max((e["growth"] for e in v if "growth" in e), default=None)
                       for n, v in per_node.items()},
                   "link_outages": [
                       {"down_s": f["down_s"], "relaxed_after_s":
                        f["relaxed_during_outage_after_s"], "word_started_before_cut_s":
                        f["word_started_before_cut_s"], "next_command_after_link_up_s":
                        f["next_command"]["after_s"] if f["next_command"]["acted"] else None,
                        "late_deliveries": len(f["late_deliveries_s"])}
                       for f in self.faults if f["kind"] == "link_down"],
                   "safe_state_entry_times_s": [round(t - self.t_faults, 1)
                                                for t in obs.safe_entries],
                   "spurious_safe_state_entries": sum(
                       1 for t in obs.safe_entries if t >= self.t_faults) - sum(
                       1 for f in self.faults if f["kind"] == "i2c_nack" or (
                           f["node"] == "hand_sim" and f["kind"] in ("sigkill", "sigterm")))}
        ok = all(c["ok"] or "known_failure" in c for c in checks.values())
        return {"ok": ok, "checks": checks, "figures": figures, "faults": self.faults}


def fault_key(f: dict) -> str:
    """A fault's kind for the figures: with its node (kills) or its chip (NACKs)."""
    if f["kind"] in ("sigkill", "sigterm"):
        return f"{f['kind']} {f['node']}"
    if f["kind"] == "i2c_nack":
        return f"i2c_nack {I2C_CHIPS.get(f['count'], f['count'])}"
    return f["kind"]


def write_md(result: dict, path: Path, note: str = "") -> None:
    """The short summary of ``result``."""
    fig, checks = result["figures"], result["checks"]
    lines = [f"# Chaos soak (`bench/chaos_soak.py`), {result['minutes']} min, seed "
             f"{result['seed']}, bus {result.get('bus', 'sim')}, "
             f"{'two hosts' if result.get('hosts') == 'two' else 'one host'}", ""]
    if note:
        lines += [note, ""]
    m = result["machine"]
    lines += [f"Machine: {m['cpus']} CPUs, load average (1/5/15 min) {m['load_at_start']} "
              f"at start and {m['load_at_end']} at the end (other users' work included). "
              f"Graph up and first command acted after {result.get('startup_s')} s; faults "
              f"and the quiet tail took {result.get('fault_s')} s. Verdict: "
              f"**{'PASS' if result['ok'] else 'FAIL'}**.", "",
              "| check | result |", "| --- | --- |"]
    for name, c in checks.items():
        text = "pass" if c["ok"] else ("known failure: " + c["known_failure"]
                                       if "known_failure" in c else "FAIL")
        lines.append(f"| {name} | {text} |")
    c1 = checks["no_stale_gesture"]
    lines += ["", f"- Trajectories from traj_cnn: {c1['traj_cnn_trajectories']}, oldest at "
              f"publication {c1['max_age_at_publish_s']} s after its word ended (at this "
              f"observer {c1['max_age_at_receipt_s']} s; limit "
              f"{c1['limit_s']} s = max_decision_age_s + transit slack), foreign: "
              f"{c1['foreign_trajectories']}, stale_dropped decisions: "
              f"{c1['stale_dropped_decisions']} of {sum(c1['decisions'].values())} decisions "
              f"({json.dumps(c1['decisions'])}).",
              f"- Faults: {fig['faults_total']} ({json.dumps(fig['faults_per_kind'])}).",
              f"- This observer's own lag (joint state received after its stamp), at most "
              f"{fig.get('observer_max_lag_s')} s.",
              f"- Worst time to the documented state (s): "
              f"{json.dumps(fig['worst_time_to_state_s'])}.",
              *([f"- Link outages between the hosts, each cut as a word started (s): "
                 f"{json.dumps(fig['link_outages'])}."] if fig.get("link_outages") else []),
              f"- Commands acted on after restarts: {fig['commands_acted_after_restarts']} of "
              f"{fig['restarts']} (worst {fig['worst_command_after_restart_s']} s from the "
              "restart to the fingers at the gesture).",
              f"- Memory growth, worst incarnation per node (after {checks['memory']['warmup_s']}"
              f" s warm-up, incarnations living >= {checks['memory']['min_span_s']} s): "
              f"{json.dumps(fig['memory_growth_max_per_node'])}.",
              f"- Safe-state entries other than the hand_sim and NACK faults': "
              f"{fig['spurious_safe_state_entries']}.",
              f"- Value ranges: {json.dumps({k: [v['min'], v['max']] for k, v in checks['values_in_range']['ranges'].items()})}.",  # noqa: E501
              f"- Safe-state entries at (s after the first fault's start): "
              f"{fig['safe_state_entry_times_s']}.",
              "", "Time-to-state bounds include LOAD_SLACK_S = "
              f"{result['slack']['load_slack_s']} s for the loaded machine.", ""]
    known = {k: c["known_failure"] for k, c in checks.items() if "known_failure" in c}
    if known:
        lines += ["## Known failures (node defects, reported, not fixed here)", ""]
        lines += [f"- `{k}`: {v}" for k, v in known.items()] + [""]
    path.write_text("\n".join(lines))


def _interrupted(signum: int, _frame) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


HOSTS_ENV = "SPEECH_HAND_CHAOS_HOSTS"  # set in the re-run inside host b: the two hosts


def run_on_two_hosts(argv: list[str]) -> int:
    """Make the two hosts, run this soak again inside host b, delete the hosts after."""
    from speech_hand_tests.netns import TwoHosts, across_link_env, unavailable_reason

    reason = unavailable_reason()
    if reason:
        print(f"chaos_soak: --hosts two needs network namespaces: {reason}", file=sys.stderr)
        return 2
    with TwoHosts() as hosts:
        env = {**os.environ, **across_link_env(),
               HOSTS_ENV: f"{hosts.a.spec()};{hosts.b.spec()}"}
        child = subprocess.Popen(hosts.b.argv([sys.executable, str(Path(__file__).resolve()),
                                               *argv]), env=env)
        signal.signal(signal.SIGTERM, lambda *_: child.send_signal(signal.SIGTERM))
        while True:
            try:
                return child.wait()
            except KeyboardInterrupt:  # the child has its own Ctrl-C: wait for its report
                continue


def attached_hosts():
    """Inside host b: the hosts the outer run made (None on one host)."""
    if HOSTS_ENV not in os.environ:
        return None
    from speech_hand_tests.netns import Host, TwoHosts

    a, b = os.environ[HOSTS_ENV].split(";")
    return TwoHosts.attach(Host.parse(a), Host.parse(b))


def main() -> int:
    """Run the soak, write OUT.json and OUT.md; 0 when every check passed."""
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--minutes", type=float, default=30.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=HERE / "results" / "chaos_soak",
                        help="result path without suffix: writes OUT.json and OUT.md")
    parser.add_argument("--short", action="store_true",
                        help="the test's schedule (every kind once, SIGKILL of traj_cnn "
                             "and hand_sim, SIGTERM of audio_capture), then stop")
    parser.add_argument("--bus", choices=("sim", "emulated"), default="sim",
                        help="emulated: hand_driver's i2c backend on the emulated boards "
                             "(no hand_sim), NACK windows instead of hand_sim kills")
    parser.add_argument("--hosts", choices=("one", "two"), default="one",
                        help="two: audio_capture and traj_cnn on one network namespace, the "
                             "hand and this observer on another, a veth link between them "
                             "that goes down for 1-10 s as a word starts (needs root)")
    parser.add_argument("--model", default="", help="traj_cnn checkpoint")
    parser.add_argument("--note", default="", help="a line for the md (e.g. the load)")
    args = parser.parse_args()
    if args.hosts == "two" and args.bus != "sim":
        parser.error("--hosts two runs the simulated hand (--bus sim)")
    if args.hosts == "two" and HOSTS_ENV not in os.environ:
        return run_on_two_hosts(sys.argv[1:])
    schedule = make_schedule(args.minutes, args.seed, short=args.short, bus=args.bus,
                             hosts=args.hosts)
    work = Path(tempfile.mkdtemp(prefix="speech_hand_chaos_"))
    run = ChaosRun(schedule, None if args.short else args.minutes, args.seed, work,
                   model=args.model, memory_min_span_s=30.0 if args.short else 60.0,
                   quiet_s=15.0 if args.short else 45.0, bus=args.bus,
                   hosts=attached_hosts())
    signal.signal(signal.SIGTERM, _interrupted)  # so run()'s finally stops the graph
    try:
        result = run.run()
    except KeyboardInterrupt:
        print(f"interrupted: the graph is stopped; its log is in {work}", file=sys.stderr)
        return 130
    result["work_dir"] = str(work)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(result, indent=1, default=str))
    write_md(result, args.out.with_suffix(".md"), args.note)
    print(json.dumps(result["figures"], indent=1))
    print("PASS" if result["ok"] else "FAIL", {k: c["ok"] for k, c in result["checks"].items()})
    return 0 if result["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
