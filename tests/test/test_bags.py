"""`speech-hand bag record|info|play` against live nodes, read back by a second library.

The bag is written with ``mcap`` (rosbag2 + MCAP); the independent check reads the
.mcap file with ``mcap_ros2`` (Foxglove's reader, its own CDR decoder and schema parser)
and compares what it decodes with what rclpy deserializes.
"""

from __future__ import annotations

import math
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml

pytest.importorskip("rclpy")
import rclpy  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from rclpy.serialization import deserialize_message  # noqa: E402
from speech_hand_tests.processes import ManagedProcess, node_process, wait_for  # noqa: E402

RELIABLE = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)


def cli(*argv: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    """Run ``speech-hand ARGV`` to completion."""
    return subprocess.run([sys.executable, "-m", "speech_hand_cli.cli", *argv],
                          capture_output=True, text=True, timeout=timeout)


def cli_process(tmp_path: Path, name: str, *argv: str) -> ManagedProcess:
    """Start ``speech-hand ARGV`` in the background."""
    return ManagedProcess([sys.executable, "-m", "speech_hand_cli.cli", *argv], tmp_path, name)


class SpinningNode:
    """A test-side node; ``self.node`` is made by the subclass."""

    node: rclpy.node.Node

    def spin_until(self, predicate, timeout_s: float) -> bool:
        def step() -> bool:
            rclpy.spin_once(self.node, timeout_sec=0.05)
            return predicate()
        return wait_for(step, timeout_s, interval_s=0.0)

    def spin_during(self, *argv: str, timeout_s: float = 120.0) -> subprocess.CompletedProcess:
        """Run ``speech-hand ARGV`` while taking messages.

        A reader left unspun through a slow start-up at 50 Hz would overflow its queue and
        lose the very messages the command sees.
        """
        proc = subprocess.Popen([sys.executable, "-m", "speech_hand_cli.cli", *argv],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        output: dict[str, str] = {}

        def collect() -> None:
            output["stdout"], output["stderr"] = proc.communicate()

        reader = threading.Thread(target=collect, daemon=True)
        reader.start()
        if not self.spin_until(lambda: not reader.is_alive(), timeout_s):
            proc.kill()
            reader.join()
        return subprocess.CompletedProcess(proc.args, proc.returncode, output["stdout"],
                                           output["stderr"])

    def close(self) -> None:
        self.node.destroy_node()
        rclpy.try_shutdown()


class Listener(SpinningNode):
    """A test-side node keeping the raw CDR of every message on some topics."""

    def __init__(self, topics: dict[str, type]) -> None:
        rclpy.init()
        self.node = rclpy.create_node("test_bag_listener", start_parameter_services=False)
        self.got: dict[str, list[bytes]] = {t: [] for t in topics}
        for topic, cls in topics.items():
            self.node.create_subscription(
                cls, topic, lambda data, t=topic: self.got[t].append(data), RELIABLE,
                raw=True)


def bag_messages(bag: Path, topic: str) -> list[bytes]:
    from speech_hand_cli.bag_io import read_messages

    return [m.data for m in read_messages(bag, [topic])]


def test_record_info_play_gives_back_the_same_messages(tmp_path):
    from sensor_msgs.msg import JointState

    bag = tmp_path / "joints"
    sim = node_process("hand_sim", "hand_sim_node", tmp_path, "hand_sim",
                       ros_args=["-p", "rate_hz:=50.0"])
    listener = Listener({"/hand/joint_states": JointState})
    try:
        assert listener.spin_until(lambda: len(listener.got["/hand/joint_states"]) > 5, 60), (
            sim.output())
        result = listener.spin_during("bag", "record", "/hand/joint_states", "-o", str(bag),
                                      "--max-messages", "100")
        assert result.returncode == 0, result.stderr
        assert "recording /hand/joint_states [sensor_msgs/msg/JointState]" in result.stderr
        listener.spin_until(lambda: False, 0.5)
    finally:
        sim.stop()
    try:
        info = cli("bag", "info", str(bag))
        assert info.returncode == 0, info.stderr
        assert "Storage id:        mcap" in info.stdout
        assert ("Topic: /hand/joint_states | Type: sensor_msgs/msg/JointState | Count: 100"
                in info.stdout), info.stdout
        recorded = bag_messages(bag, "/hand/joint_states")
        live = listener.got["/hand/joint_states"]
        assert len(recorded) == 100
        start = live.index(recorded[0])  # what the bag holds is what the node published
        assert live[start:start + 100] == recorded
        listener.got["/hand/joint_states"].clear()  # hand_sim is gone: only the replay now
        result = listener.spin_during("bag", "play", str(bag))
        assert result.returncode == 0, result.stderr
        got = listener.got["/hand/joint_states"]
        # Samples hand_sim sent before it stopped can still be waiting in this reader's
        # queue: they come first, and are live ones.
        assert listener.spin_until(lambda: got[-100:] == recorded, 30), (len(got), result.stderr)
        assert all(message in live for message in got[:-100])
    finally:
        listener.close()


def test_a_recorded_bag_reads_back_with_mcap_ros2_and_its_metadata_is_rosbag2(tmp_path):
    """The second, independent reader: mcap_ros2 decodes what the recorder wrote."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from sensor_msgs.msg import JointState

    bag = tmp_path / "joints"
    sim = node_process("hand_sim", "hand_sim_node", tmp_path, "hand_sim")
    try:
        result = cli("bag", "record", "-a", "-o", str(bag), "--max-messages", "50")
        assert result.returncode == 0, result.stderr + sim.output()
    finally:
        sim.stop()
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["storage_identifier"] == "mcap" and meta["version"] >= 8
    (mcap_file,) = bag.glob("*.mcap")
    assert meta["relative_file_paths"] == [mcap_file.name]
    topics = {t["topic_metadata"]["name"]: t["topic_metadata"]
              for t in meta["topics_with_message_count"]}
    joint = topics["/hand/joint_states"]
    assert joint["type"] == "sensor_msgs/msg/JointState"
    assert joint["type_description_hash"].startswith("RIHS01_")
    assert joint["offered_qos_profiles"], "the publisher's QoS is kept for replay"

    ours = [deserialize_message(d, JointState) for d in bag_messages(bag, "/hand/joint_states")]
    with mcap_file.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        theirs = list(reader.iter_decoded_messages(topics=["/hand/joint_states"]))
    assert len(theirs) == len(ours) > 0
    for a, (schema, channel, _, decoded) in zip(ours, theirs, strict=True):
        assert schema.name == "sensor_msgs/msg/JointState"
        assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
        assert list(decoded.name) == list(a.name) == ["thumb", "index", "middle", "ring",
                                                      "pinky"]
        assert list(decoded.position) == list(a.position)
        assert (decoded.header.stamp.sec, decoded.header.stamp.nanosec) == (
            a.header.stamp.sec, a.header.stamp.nanosec)


def _decisions(raw: list[bytes]) -> list[tuple]:
    from hand_msgs.msg import UtteranceEvent

    out = []
    for data in raw:
        e = deserialize_message(data, UtteranceEvent)
        # Published values to 2 decimals: the streaming front end's mel is computed per
        # arriving block, and a replay may split the same samples differently (float
        # rounding of ~1e-6, far below a finger's resolution).
        out.append((e.decision, e.nearest_word, [round(float(v), 2) for v in e.published],
                    (e.speech_start.sec, e.speech_start.nanosec),
                    (e.speech_end.sec, e.speech_end.nanosec)))
    return out


def test_replaying_recorded_audio_through_traj_cnn_reproduces_its_decisions(tmp_path):
    from hand_bringup.demo_audio import command_sequence, write_sequence
    from hand_msgs.msg import AudioChunk, UtteranceEvent
    from traj_cnn.datasets.synth import missing_engine_binaries

    if missing_engine_binaries(["flite"]):
        pytest.skip("flite is not installed; run 'make setup'")
    samples, _ = command_sequence(["zero", "banana", "off"], voice="flite:rms:t0", gap_s=2.0)
    wav = write_sequence(tmp_path / "words.wav", samples)
    chunks = math.ceil(samples.size / 1600)
    bag = tmp_path / "words"
    listener = Listener({"/audio/chunks": AudioChunk, "/traj_cnn/utterance": UtteranceEvent})
    procs = []
    try:
        cnn = node_process("traj_cnn", "traj_cnn_node", tmp_path, "traj_cnn")
        procs.append(cnn)
        recorder = cli_process(tmp_path, "record", "bag", "record", "/audio/chunks",
                               "/traj_cnn/utterance", "-o", str(bag))
        procs.append(recorder)
        assert listener.spin_until(
            lambda: listener.node.count_subscribers("/audio/chunks") >= 2, 120), cnn.output()
        # traj_cnn, the recorder and this test: the file starts when all three listen.
        procs.append(node_process("audio_capture", "audio_capture_node", tmp_path, "audio",
                                  ros_args=["-p", "source:=file", "-p", f"file:={wav}",
                                            "-p", "realtime:=true",
                                            "-p", "wait_for_subscribers:=3"]))
        assert listener.spin_until(lambda: len(listener.got["/audio/chunks"]) >= chunks,
                                   samples.size / 16000 + 60), procs[-1].output()
        listener.spin_until(lambda: False, 3.0)  # the last word's decision
        assert recorder.stop() == 0, recorder.output()
        live = _decisions(listener.got["/traj_cnn/utterance"])
        assert len(live) >= 2, cnn.output()
        assert bag_messages(bag, "/audio/chunks") == listener.got["/audio/chunks"]
        assert _decisions(bag_messages(bag, "/traj_cnn/utterance")) == live
        cnn.stop()

        # A fresh traj_cnn hears the bag instead of the microphone: same decisions.
        listener.got["/traj_cnn/utterance"].clear()
        procs.append(node_process("traj_cnn", "traj_cnn_node", tmp_path, "traj_cnn_replay"))
        assert listener.spin_until(
            lambda: listener.node.count_subscribers("/audio/chunks") >= 2, 120)
        # Both the replaying traj_cnn and this test must hear the bag from its first chunk.
        result = cli("bag", "play", str(bag), "--topics", "/audio/chunks",
                     "--min-subscribers", "2", "--wait-for-subscribers-s", "60", timeout=300)
        assert result.returncode == 0, result.stderr
        assert "fewer than" not in result.stderr, result.stderr
        assert listener.spin_until(
            lambda: len(listener.got["/traj_cnn/utterance"]) >= len(live), 30), (
            f"live {live}, replay {_decisions(listener.got['/traj_cnn/utterance'])}\n"
            + procs[-1].output())
        listener.spin_until(lambda: False, 2.0)
        assert _decisions(listener.got["/traj_cnn/utterance"]) == live
    finally:
        for proc in reversed(procs):
            proc.stop()
        listener.close()


def _string_bag(path: Path, count: int, period_s: float) -> Path:
    """A bag of ``count`` std_msgs/String messages ``period_s`` apart, made without nodes."""
    from rclpy.serialization import serialize_message
    from speech_hand_cli.bag_io import BagWriter
    from std_msgs.msg import String

    writer = BagWriter(path)
    writer.add_topic("/bag_signals/words", "std_msgs/msg/String")
    for i in range(count):
        writer.write("/bag_signals/words", 1_000_000_000 + int(i * period_s * 1e9),
                     serialize_message(String(data=f"word {i}")))
    writer.close()
    return path


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_ends_bag_play_with_status_0_and_no_traceback(tmp_path, sig):
    """Issue 41, item 3: SIGINT during play gave RCLError (context is invalid) and status 1."""
    bag = _string_bag(tmp_path / "words", 200, 0.5)  # 100 s of playing: the signal comes first
    play = cli_process(tmp_path, "play", "bag", "play", str(bag),
                       "--wait-for-subscribers-s", "0")
    try:
        assert wait_for(lambda: "[bag] playing 200 messages" in play.output(), 60), (
            play.output())
        # A progress line ("[bag] N/200 messages"): publishing is under way.
        assert wait_for(lambda: "/200 messages" in play.output(), 60), play.output()
    finally:
        status = play.stop(sig, timeout_s=30)
    log = play.log_path.read_text()
    assert status == 0 and "Traceback" not in log and "Error" not in log, log
    assert "[bag] played " in log


def test_bag_record_without_o_writes_rosbag2_and_a_timestamp(tmp_path):
    """Issue 41, item 7: -o was required; ros2 bag names the folder rosbag2_<time>."""
    result = subprocess.run([sys.executable, "-m", "speech_hand_cli.cli", "bag", "record",
                             "/bag_default/none", "--duration-s", "1", "--quiet"],
                            capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    (bag,) = tmp_path.iterdir()
    assert re.fullmatch(r"rosbag2_\d{4}_\d\d_\d\d-\d\d_\d\d_\d\d", bag.name), bag.name
    assert (bag / "metadata.yaml").is_file()


class NumberedStream(SpinningNode):
    """This test's publisher: std_msgs/String "0", "1", ... at ``rate_hz``, each padded to
    ``pad_bytes``, with the monotonic time each one left (``sent_s``)."""

    def __init__(self, topic: str, rate_hz: float = 20.0, pad_bytes: int = 0) -> None:
        from std_msgs.msg import String

        rclpy.init()
        self.node = rclpy.create_node("test_bag_stream", start_parameter_services=False)
        self.topic, self.period_s, self.pad = topic, 1.0 / rate_hz, "x" * pad_bytes
        self.pub = self.node.create_publisher(String, topic, RELIABLE)
        self.sent_s: list[float] = []
        self.got: list[bytes] = []

    def run_until(self, predicate, timeout_s: float, check_every_s: float = 0.25) -> bool:
        """Keep publishing until ``predicate()`` (asked every ``check_every_s``) is true."""
        from std_msgs.msg import String

        start = due = next_check = time.monotonic()
        while (now := time.monotonic()) < start + timeout_s:
            if now >= due:
                self.pub.publish(String(data=f"{len(self.sent_s)} {self.pad}"))
                self.sent_s.append(time.monotonic())
                due = max(due + self.period_s, now)
            rclpy.spin_once(self.node, timeout_sec=0.005)
            if now >= next_check:
                if predicate():
                    return True
                next_check = now + check_every_s
        return bool(predicate())

    def listen(self) -> None:
        """Keep the raw messages arriving on the topic (a replay) in ``got``."""
        from std_msgs.msg import String

        self.node.create_subscription(String, self.topic, self.got.append, RELIABLE, raw=True)


def _numbers(raw: list[bytes]) -> list[int]:
    from std_msgs.msg import String

    return [int(deserialize_message(d, String).data.split()[0]) for d in raw]


def _recorded(bag: Path, topic: str) -> list[int]:
    """The numbers in the bag so far (the recorder may still be writing it)."""
    from speech_hand_cli.bag_io import BagError

    try:
        return _numbers(bag_messages(bag, topic))
    except BagError:  # no bag folder, file or topic yet
        return []


def test_a_sigkilled_recorder_loses_under_a_second_and_reindex_completes_its_bag(tmp_path):
    """Issue 40: chunks reach the disk every 0.5 s; info, play and reindex read what did."""
    from mcap.reader import make_reader

    topic, bag = "/bag_crash/count", tmp_path / "killed"
    stream = NumberedStream(topic)
    recorder = cli_process(tmp_path, "record", "bag", "record", topic, "-o", str(bag))
    try:
        assert stream.spin_until(lambda: stream.node.count_subscribers(topic) >= 1, 120), (
            recorder.output())
        # 2 s of the stream are on disk, the recorder still running: it flushes by itself.
        assert stream.run_until(lambda: len(_recorded(bag, topic)) >= 40, 120), (
            recorder.output())
        stream.run_until(lambda: False, 1.3)  # then kill at no particular point of a chunk
        killed_at = time.monotonic()
        recorder.stop(signal.SIGKILL)
        got = _recorded(bag, topic)
        assert got == list(range(got[0], got[0] + len(got))), got  # in order, none missing
        old_enough = [i for i, t in enumerate(stream.sent_s) if t <= killed_at - 1.0]
        assert got[-1] >= old_enough[-1], (got[-1], old_enough[-1])
        lost_s = killed_at - stream.sent_s[got[-1] + 1] if got[-1] + 1 < len(stream.sent_s) else 0
        print(f"SIGKILL lost the messages of the last {lost_s:.2f} s")

        info = cli("bag", "info", str(bag))
        assert info.returncode == 0, info.stderr
        assert "Indexed:           no, the file has no summary" in info.stdout, info.stdout
        assert f"`speech-hand bag reindex {bag}`" in info.stdout
        assert f"Topic: {topic} | Type: std_msgs/msg/String | Count: {len(got)}" in info.stdout

        stream.listen()
        play = cli("bag", "play", str(bag), "-r", "4", "--wait-for-subscribers-s", "60")
        assert play.returncode == 0, play.stderr
        assert "is not a complete bag" in play.stderr, play.stderr
        assert stream.spin_until(lambda: _numbers(stream.got) == got, 30), (
            _numbers(stream.got), got)

        result = cli("bag", "reindex", str(bag))
        assert result.returncode == 0, result.stderr
        assert f"[bag] reindexed {bag} (the file has no summary" in result.stderr, result.stderr
        assert sorted(p.name for p in bag.iterdir()) == ["killed.mcap", "metadata.yaml"]
        meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        assert meta["message_count"] == len(got)
        assert meta["topics_with_message_count"][0]["topic_metadata"][
            "type_description_hash"].startswith("RIHS01_")
        info = cli("bag", "info", str(bag))
        assert "Indexed" not in info.stdout and f"Count: {len(got)}" in info.stdout, info.stdout
        assert _recorded(bag, topic) == got
        with (bag / "killed.mcap").open("rb") as f:  # a complete MCAP file to a second reader
            assert make_reader(f).get_summary().statistics.message_count == len(got)
    finally:
        recorder.stop()
        stream.close()


# `speech-hand bag record ARGS` with its file size limited, as `ulimit -f` would.
_SIZE_LIMITED = ("import os, resource, sys; resource.setrlimit(resource.RLIMIT_FSIZE, ({0}, {0}));"
                 " os.execv(sys.executable, [sys.executable, '-m', 'speech_hand_cli.cli', "
                 "*sys.argv[1:]])")


def test_a_full_disk_stops_the_recorder_with_one_error_line_and_a_readable_bag(tmp_path):
    """Issue 40: EFBIG (RLIMIT_FSIZE, as ENOSPC would) ends `record` with status 1."""
    from speech_hand_cli.bag_io import summarize

    topic, bag, limit = "/bag_full/count", tmp_path / "full", 1 << 20
    stream = NumberedStream(topic, pad_bytes=16 << 10)  # 1 MiB in about 3 s
    recorder = ManagedProcess([sys.executable, "-c", _SIZE_LIMITED.format(limit), "bag",
                               "record", topic, "-o", str(bag)], tmp_path, "record")
    try:
        assert stream.run_until(lambda: not recorder.alive(), 120), recorder.output()
    finally:
        status = recorder.stop()
        stream.close()
    log = recorder.log_path.read_text()
    errors = [line for line in log.splitlines() if line.startswith("speech-hand bag record:")]
    assert status == 1 and "Traceback" not in log, log
    assert len(errors) == 1 and "File too large" in errors[0], log
    assert f"`speech-hand bag reindex {bag}`" in errors[0]
    assert (bag / "full.mcap").stat().st_size <= limit
    summary = summarize(bag)
    assert not summary.complete and summary.messages > 0, summary
    got = _recorded(bag, topic)
    assert got == list(range(got[0], got[0] + len(got))) and len(got) == summary.messages
    info = cli("bag", "info", str(bag))
    assert info.returncode == 0 and "Indexed:           no" in info.stdout, info.stdout
