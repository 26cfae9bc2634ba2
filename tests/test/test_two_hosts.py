"""The graph split over two hosts joined by a network link, and the hand when it fails.

The hosts are two network namespaces joined by a veth pair (speech_hand_tests.netns):
host A runs the speech side (audio_capture from a spoken file, traj_cnn), host B the hand
(hand_driver, hand_sim) and the observer (topic_recorder), each process with
``ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET`` so DDS discovers across the link by multicast,
as on two machines. The test process itself stays outside and reads the observer's
file; the machine's one clock times both hosts.

Link faults use a stand-in for traj_cnn on host A (speech_hand_tests.trajectory_source:
traj_cnn's trajectory QoS, publishing when told), so they exercise the driver's rules,
not the speech model: the veth is taken down for 0.5 s, 3 s and 30 s while the hand
holds a gesture. ``source_lost_hold_s`` is 1 s here (default 2 s) so that the 3 s outage
falls clearly after "lost + hold" (1 s lease + 1 s), not on it.

Needs root and iproute2; elsewhere it skips saying why. Figures are printed (and written
to ``$SPEECH_HAND_TWO_HOSTS_REPORT`` when set).
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rclpy")
from hand_bringup.graph_params import default_params_file, merged_params_file  # noqa: E402
from hand_bringup.launcher import NodeSpec, node_command  # noqa: E402
from speech_hand_tests.netns import (  # noqa: E402
    Host,
    TwoHosts,
    across_link_env,
    unavailable_reason,
)
from speech_hand_tests.processes import ManagedProcess  # noqa: E402
from speech_hand_tests.topic_recorder import RecordingFile  # noqa: E402

pytestmark = pytest.mark.graph

RELAXED = [0.0] * 5
TOLERANCE = 0.05  # fingers vs the command (the control loop's job, as in test_graph)
MOVED = 0.02  # a finger this far from where it was: the hand is moving
LEASE_S = 1.0  # traj_cnn's liveliness lease
HOLD_S = 1.0  # source_lost_hold_s in this test
DIAG_PERIOD_S = 0.1  # the driver's /diagnostics period here: resolution of "noticed"
# Generous bounds for a busy 2-core machine; the figures printed are what was measured.
NOTICE_BOUND_S = LEASE_S + 1.0
RELAX_BOUND_S = LEASE_S + HOLD_S + 1.5
RECONNECT_BOUND_S = 10.0
REPORT: dict = {}


@pytest.fixture(scope="module")
def hosts():
    reason = unavailable_reason()
    if reason:
        pytest.skip(f"two-host test needs network namespaces: {reason}")
    with TwoHosts() as made:
        yield made
    if REPORT:
        out = os.environ.get("SPEECH_HAND_TWO_HOSTS_REPORT")
        if out:
            Path(out).write_text(json.dumps(REPORT, indent=2) + "\n")


def host_env(**extra: str) -> dict[str, str]:
    """What a process on one of the hosts gets on top of this environment."""
    env = across_link_env()
    env.update(extra)
    return env


class Graph:
    """Processes started on the hosts; stops them all when leaving."""

    def __init__(self, tmp_path: Path, overrides: dict) -> None:
        self.tmp = tmp_path
        self.params = merged_params_file(default_params_file(), overrides)
        self.procs: list[ManagedProcess] = []

    def node(self, host: Host, name: str, package: str, executable: str,
             **env: str) -> ManagedProcess:
        argv = node_command(NodeSpec(name, package, executable), self.params)
        return self.start(host, name, argv, env)

    def module(self, host: Host, name: str, module: str, *args: str,
               stdin: bool = False, env: dict | None = None) -> ManagedProcess:
        return self.start(host, name, [sys.executable, "-u", "-m", module, *args],
                          env or {}, stdin=stdin)

    def start(self, host: Host, name: str, argv: list[str], env: dict,
              stdin: bool = False) -> ManagedProcess:
        proc = ManagedProcess(host.argv(argv), self.tmp, name, env=host_env(**env),
                              stdin=stdin)
        self.procs.append(proc)
        return proc

    def recorder(self, host: Host, name: str = "recorder",
                 env: dict | None = None) -> RecordingFile:
        path = self.tmp / f"{name}.jsonl"
        self.module(host, name, "speech_hand_tests.topic_recorder", str(path), env=env)
        return RecordingFile(path)

    def all_alive(self) -> bool:
        return all(p.alive() for p in self.procs)

    def logs(self) -> str:
        return "\n".join(f"--- {p.name}\n{p.output()[-3000:]}" for p in self.procs)

    def __enter__(self) -> Graph:
        return self

    def __exit__(self, *exc_info: object) -> None:
        for proc in reversed(self.procs):
            proc.stop()
        self.params.unlink(missing_ok=True)  # the merged copy in /tmp is this graph's


def near(a, b, tol: float = TOLERANCE) -> bool:
    return bool(np.max(np.abs(np.asarray(a, float) - np.asarray(b, float))) <= tol)


def positions(rec: RecordingFile, since: float = float("-inf")) -> list[tuple[float, list]]:
    return [(r["t"], r["pos"]) for r in rec.of("joints", since)]


def first_move(rec: RecordingFile, after: float) -> float | None:
    """When the fingers first moved MOVED from where they were at ``after``."""
    before = [p for t, p in positions(rec) if t <= after]
    if not before:
        return None
    start = np.asarray(before[-1])
    for t, p in positions(rec, after):
        if np.max(np.abs(np.asarray(p) - start)) > MOVED:
            return t
    return None


def values_in_range(rec: RecordingFile) -> list[str]:
    """Every finger command, setpoint and position outside [0, 1], every motor command
    outside [-1, 1], as readable lines (empty when all were in range)."""
    bad = []
    checks = [("traj", "data", 0.0), ("joints", "pos", 0.0), ("ctrl", "target", 0.0),
              ("ctrl", "setpoint", 0.0), ("motor", "data", -1.0)]
    for kind, key, lo in checks:
        for row in rec.of(kind):
            if not all(lo <= v <= 1.0 for v in row[key]):
                bad.append(f"{kind}.{key} {row[key]} at {row['t']:.3f}")
    return bad


def report(name: str, figures: dict) -> None:
    REPORT[name] = figures
    print(f"\n[two hosts] {name}: " + json.dumps(figures), flush=True)


# --- speech on host A, hand on host B ------------------------------------------------


@pytest.fixture(scope="module")
def spoken_file(tmp_path_factory):
    from hand_bringup.demo_audio import command_sequence, write_sequence
    from traj_cnn.datasets.synth import missing_engine_binaries

    sys.path.insert(0, str(Path(__file__).parent))
    from test_graph import VOICE, WORDS  # words the default model hears right

    if missing_engine_binaries(["flite"]):
        pytest.skip("flite is not installed; run 'make setup'")
    samples, spoken = command_sequence(WORDS, voice=VOICE, gap_s=2.5)
    path = write_sequence(tmp_path_factory.mktemp("two_hosts") / "commands.wav", samples)
    return path, spoken, samples.size / 16000


@pytest.mark.parametrize("layout", ["one_host", "two_hosts"])
def test_spoken_commands_on_host_a_move_the_hand_on_host_b(hosts, spoken_file, tmp_path,
                                                            layout, capsys):
    """As on one host: each word's gesture reaches the fingers; the decision -> fingers
    moving latency is measured with the hand on the same host as traj_cnn and across."""
    from traj_cnn.runtime.vocabulary import load_vocabulary

    wav, spoken, duration_s = spoken_file
    vocab = load_vocabulary()
    hand_host = hosts.a if layout == "one_host" else hosts.b
    overrides = {"audio_capture": {"source": "file", "file": str(wav), "realtime": True,
                                   "wait_for_subscribers": 1}}
    model = os.environ.get("SPEECH_HAND_TEST_MODEL", "")
    if model:
        overrides["traj_cnn"] = {"model_path": model}
    with Graph(tmp_path, overrides) as g:
        rec = g.recorder(hand_host)
        g.node(hand_host, "hand_sim", "hand_sim", "hand_sim_node")
        g.node(hand_host, "hand_driver", "hand_driver", "hand_driver_node")
        g.node(hosts.a, "traj_cnn", "traj_cnn", "traj_cnn_node")
        assert rec.wait_until(lambda r: len(r.of("joints")) > 10, 60), g.logs()
        # traj_cnn's trajectory publisher seen from the hand's host: discovery done.
        assert rec.wait_until(lambda r: any(
            row["trajectory_publishers"] >= 1 for row in r.of("graph")), 90), g.logs()
        g.node(hosts.a, "audio_capture", "audio_capture", "audio_capture_node")
        n_words = len(spoken)
        assert rec.wait_until(lambda r: len(r.of("utt")) >= n_words, duration_s + 60), (
            [u["word"] for u in rec.of("utt")], g.logs())
        last = rec.of("utt")[-1]
        rec.wait_until(lambda r: r.last("joints")["t"] > last["stamp"] + 2.5, 10)
        assert g.all_alive(), g.logs()

    events = rec.of("utt")
    assert len(events) == n_words, [e["word"] for e in events]
    latencies_ms, acting_ms = [], []
    for event, word in zip(events, spoken, strict=True):
        target = vocab.trajectory(word.word)
        assert event["published"], f"nothing published for '{word.word}': {event}"
        assert near(event["published"], target, 0.25), (word.word, event)
        after = [p for t, p in positions(rec) if t >= event["stamp"] + 2.0]
        assert after and near(after[0], event["published"]), (
            f"'{word.word}': fingers at {np.round(after[0], 2)} 2 s after the decision, "
            f"command {np.round(event['published'], 2)}")
        before = [p for t, p in positions(rec) if t <= event["stamp"]]
        if before and not near(before[-1], event["published"], 0.1):
            moved = first_move(rec, event["stamp"])
            assert moved is not None
            latencies_ms.append((moved - event["stamp"]) * 1000)
            acting = next(c["t"] for c in rec.of("ctrl", event["stamp"])
                          if near(c["target"], event["published"], 1e-6))
            acting_ms.append((acting - event["stamp"]) * 1000)
    assert not values_in_range(rec), values_in_range(rec)[:5]
    assert latencies_ms, "no word moved the hand"
    figures = {"words": [w.word for w in spoken],
               "decision_to_driver_target_ms": [round(v, 1) for v in acting_ms],
               "decision_to_fingers_moving_ms": [round(v, 1) for v in latencies_ms],
               "median_fingers_moving_ms": round(statistics.median(latencies_ms), 1)}
    with capsys.disabled():
        report(f"spoken commands, {layout}", figures)


# --- the link fails while the hand holds a gesture -----------------------------------

FIST = [1.0, 1.0, 1.0, 1.0, 1.0]
POINT = [1.0, 0.0, 1.0, 1.0, 1.0]
PINCH = [0.7, 0.7, 0.0, 0.0, 0.0]
# (outage, gesture held through it, the next command after the link returns)
OUTAGES = [(0.5, FIST, POINT), (3.0, POINT, PINCH), (30.0, PINCH, FIST)]


def csv(values) -> str:
    return ",".join(f"{v:g}" for v in values)


def lost_events(rec: RecordingFile, since: float = float("-inf")) -> list[tuple[float, int]]:
    return [(r["t"], int(r["values"].get("source_lost_events", 0))) for r in rec.of(
        "diag", since) if r["name"] == "hand_driver"]


def test_link_faults_hold_then_relax_and_the_next_command_acts(hosts, tmp_path, capsys):
    """The rules across a failing link: lost source noticed within about a second, the
    gesture held, relaxed after source_lost_hold_s, nothing stale replayed when the link
    returns, the next command acting without restarting a node, every value in range."""
    from node_common.graph_qos import TRAJECTORY_QOS
    from speech_hand_tests.trajectory_source import trajectory_qos

    assert trajectory_qos() == TRAJECTORY_QOS, "the stand-in no longer offers traj_cnn's QoS"
    overrides = {"hand_driver": {"source_lost_hold_s": HOLD_S,
                                 "diagnostics_period_s": DIAG_PERIOD_S}}
    results = []
    with Graph(tmp_path, overrides) as g:
        rec = g.recorder(hosts.b)
        g.node(hosts.b, "hand_sim", "hand_sim", "hand_sim_node")
        g.node(hosts.b, "hand_driver", "hand_driver", "hand_driver_node")
        source = g.module(hosts.a, "trajectory_source", "speech_hand_tests.trajectory_source",
                          stdin=True)
        assert rec.wait_until(lambda r: len(r.of("joints")) > 10 and lost_events(r), 60), \
            g.logs()
        assert rec.wait_until(lambda r: any(
            row["trajectory_publishers"] >= 1 for row in r.of("graph")), 60), g.logs()
        first = OUTAGES[0][1]
        source.send(f"repeat 0.2 {csv(first)}")  # until the driver has matched too
        assert rec.wait_until(lambda r: r.last("joints") and near(
            r.last("joints")["pos"], first), 15), g.logs()
        source.send("quiet")
        for outage_s, held, following in OUTAGES:
            time.sleep(0.5)  # the gesture settled; the source's liveliness asserted
            rec.refresh()
            lost_before = lost_events(rec)[-1][1]
            down = hosts.link_down()
            time.sleep(outage_s)
            up = hosts.link_up()
            source.send(f"repeat 0.2 {csv(following)}")  # the next command, until it acts
            acted = rec.wait_until(lambda r, f=following, u=up: any(
                near(c["target"], f, 1e-6) for c in r.of("ctrl", u)), RECONNECT_BOUND_S + 5)
            source.send("quiet")
            assert acted, f"{outage_s} s outage: the next command never acted\n{g.logs()}"
            assert rec.wait_until(lambda r, f=following: near(r.last("joints")["pos"], f), 5)
            results.append(check_outage(rec, outage_s, held, following, down, up,
                                        lost_before))
            assert g.all_alive(), g.logs()
    bad = values_in_range(rec)
    assert not bad, bad[:5]
    with capsys.disabled():
        for figures in results:
            report(f"link down {figures['outage_s']} s", figures)


def check_outage(rec: RecordingFile, outage_s: float, held, following, down: float,
                 up: float, lost_before: int) -> dict:
    """Assert the rules for one outage; its figures."""
    ctrl = rec.of("ctrl", down)
    acted_at = next(c["t"] for c in ctrl if c["t"] >= up and near(c["target"], following,
                                                                  1e-6))
    during = [c for c in ctrl if c["t"] < acted_at]
    relaxed_at = next((c["t"] for c in during if near(c["target"], RELAXED, 1e-6)), None)
    # Nothing stale: until the next command acts the driver's target is the held
    # gesture and then, once relaxed, the relaxed hand; never the held gesture again.
    targets = [("held" if near(c["target"], held, 1e-6) else
                "relaxed" if near(c["target"], RELAXED, 1e-6) else str(c["target"]))
               for c in during]
    squeezed = [k for i, k in enumerate(targets) if i == 0 or k != targets[i - 1]]
    assert squeezed in (["held"], ["held", "relaxed"]), (
        f"{outage_s} s outage: the driver's target went {squeezed} before the next command")
    replayed = [r for r in rec.of("traj", down) if not near(r["data"], following, 1e-6)]
    assert not replayed, f"{outage_s} s outage: stale trajectories delivered: {replayed}"
    noticed = [t for t, n in lost_events(rec, down) if n > lost_before]
    noticed_at = noticed[0] if noticed else None
    hold_end = relaxed_at if relaxed_at is not None else acted_at
    held_ok = all(near(p, held) for t, p in positions(rec, down) if t < hold_end)
    assert held_ok, f"{outage_s} s outage: the fingers did not hold the gesture"
    moving_at = first_move(rec, acted_at)
    figures = {"outage_s": outage_s,
               "noticed_after_s": None if noticed_at is None else round(noticed_at - down, 2),
               "relaxed_after_s": None if relaxed_at is None else round(relaxed_at - down, 2),
               "next_command_acting_after_link_up_s": round(acted_at - up, 2),
               "fingers_moving_after_link_up_s": None if moving_at is None else round(
                   moving_at - up, 2)}
    if relaxed_at is not None:
        opened = next((t for t, p in positions(rec, relaxed_at) if max(p) <= TOLERANCE),
                      None)
        figures["fingers_open_after_s"] = None if opened is None else round(opened - down, 2)
    if outage_s > LEASE_S + HOLD_S:
        assert noticed_at is not None and noticed_at - down <= NOTICE_BOUND_S, figures
        assert relaxed_at is not None, f"{outage_s} s outage: the hand never relaxed"
        assert relaxed_at < up, figures
        assert HOLD_S - DIAG_PERIOD_S <= relaxed_at - noticed_at, figures  # it held
        assert relaxed_at - down <= RELAX_BOUND_S, figures
    elif outage_s < LEASE_S:
        assert relaxed_at is None, f"relaxed during a {outage_s} s outage: {figures}"
    return figures


def test_a_command_given_during_an_outage_is_not_replayed_when_the_link_returns(
        hosts, tmp_path, capsys):
    """A word heard while the link is down for 3 s must not move the hand when the link
    comes back, after the driver has already relaxed for the lost source."""
    overrides = {"hand_driver": {"source_lost_hold_s": HOLD_S}}
    with Graph(tmp_path, overrides) as g:
        rec = g.recorder(hosts.b)
        g.node(hosts.b, "hand_sim", "hand_sim", "hand_sim_node")
        g.node(hosts.b, "hand_driver", "hand_driver", "hand_driver_node")
        source = g.module(hosts.a, "trajectory_source", "speech_hand_tests.trajectory_source",
                          stdin=True)
        assert rec.wait_until(lambda r: any(
            row["trajectory_publishers"] >= 1 for row in r.of("graph")), 60), g.logs()
        source.send(f"repeat 0.2 {csv(FIST)}")
        assert rec.wait_until(lambda r: r.last("joints") and near(
            r.last("joints")["pos"], FIST), 15), g.logs()
        source.send("quiet")
        time.sleep(0.5)
        down = hosts.link_down()
        time.sleep(LEASE_S + HOLD_S + 0.5)  # noticed, held, relaxed
        source.send(f"once {csv(POINT)}")  # said while the link is down
        time.sleep(0.5)
        up = hosts.link_up()
        # A writer repairs what a reader missed on its heartbeat (3 s by default).
        rec.wait_until(lambda r: r.last("ctrl")["t"] > up + 5.0, 15)
        assert g.all_alive(), g.logs()
    late = [c["t"] for c in rec.of("ctrl", up) if near(c["target"], POINT, 1e-6)]
    with capsys.disabled():
        report("command given during a 3 s outage", {
            "acted_after_link_up_s": round(late[0] - up, 2) if late else None,
            "given_before_acting_s": round(late[0] - (up - 0.5), 2) if late else None})
    assert any(near(c["target"], RELAXED, 1e-6) for c in rec.of("ctrl", down)), \
        "the driver did not relax during the outage"
    # The RELIABLE writer would keep it and deliver it once the link is back (VOLATILE
    # only spares late joiners); the trajectory's 1 s lifespan drops it instead.
    assert not late, (f"the command given during the outage acted {late[0] - up:.2f} s "
                      "after the link returned")


@pytest.mark.parametrize("discovery", ["static_peers", "localhost_only"])
def test_static_peers_discover_across_the_link_and_localhost_does_not(hosts, tmp_path,
                                                                      discovery):
    """ROS_STATIC_PEERS (unicast to the other host) with the range LOCALHOST: the hosts
    find each other; the range alone keeps them apart (so the link, not this machine's
    shared memory, is what joins them)."""
    def env(peer: Host) -> dict:
        e = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
        if discovery == "static_peers":
            e["ROS_STATIC_PEERS"] = peer.address
        return e

    with Graph(tmp_path, {}) as g:
        rec = g.recorder(hosts.b, env=env(hosts.a))
        source = g.module(hosts.a, "trajectory_source", "speech_hand_tests.trajectory_source",
                          stdin=True, env=env(hosts.b))
        assert rec.wait_until(lambda r: r.of("graph"), 30), g.logs()
        source.send(f"repeat 0.2 {csv(POINT)}")
        if discovery == "static_peers":
            assert rec.wait_until(lambda r: r.of("traj"), 30), g.logs()
            assert near(rec.of("traj")[0]["data"], POINT, 1e-6)
        else:  # with static peers they meet within ~2.5 s here; allow three times that
            assert rec.wait_until(lambda r: source.output().count("published") >= 10, 30)
            assert not rec.wait_until(lambda r: r.of("traj"), 8), g.logs()


def test_recording_file_reads_each_line_once_and_only_when_complete(tmp_path):
    path = tmp_path / "rec.jsonl"
    rec = RecordingFile(path).refresh()  # no file yet: nothing
    assert rec.rows == {}
    with open(path, "w") as f:
        f.write('{"t": 1.0, "k": "joints", "pos": [0, 0, 0, 0, 0]}\n{"t": 2.0, "k": "jo')
        f.flush()
        assert len(rec.refresh().of("joints")) == 1
        f.write('ints", "pos": [1, 1, 1, 1, 1]}\n')
        f.flush()
        assert [r["t"] for r in rec.refresh().of("joints")] == [1.0, 2.0]
        assert rec.of("joints", since=1.5)[0]["pos"] == [1] * 5
        assert rec.last("joints")["t"] == 2.0 and rec.last("ctrl") is None
