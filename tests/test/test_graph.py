"""The whole graph as four processes over real DDS, with a replayed spoken file.

Speech comes from a synthetic voice held out of the default model's training (no clip of
its voice family was trained on): the first test says every vocabulary word and an
everyday word that must not move the hand; the fault tests use a short sequence. Timing
bounds follow the plant and the gains: a full close takes 0.8 s at full command and the
PIDs settle any step within 1 s (hand_driver's closed-loop test), the detector waits
0.25 s of silence after a word, so 2.5 s after a word's onset the fingers must be at its
gesture.
"""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest

pytest.importorskip("rclpy")
from hand_bringup.demo_audio import command_sequence, write_sequence  # noqa: E402
from hand_bringup.graph_monitor import stamp_s  # noqa: E402
from hand_bringup.graph_session import GraphSession  # noqa: E402
from traj_cnn.datasets.synth import missing_engine_binaries  # noqa: E402
from traj_cnn.runtime.vocabulary import load_vocabulary  # noqa: E402

pytestmark = pytest.mark.graph

VOICE = "flite:rms:t0"  # held out of training (traj_cnn/data/MODEL_CARD.md)
EVERY_WORD = ["one", "two", "three", "four", "five", "zero", "on", "off", "banana"]
# Words the default model gets wrong for VOICE (its card's demo-voice check: none since
# round two). Spoken and checked for a decision in range that the hand follows, but not
# for the gesture.
VOICE_MISSES: set[str] = set()
WORDS = ["zero", "banana", "zero", "five"]  # fault tests, two hosts: a closed hand first
GAP_S = 3.0
# Onset -> fingers at the gesture: the word, the decision (0.5-0.8 s after the speech
# under load, the word network's compute) and the 0.83 s step; with two busy-loop
# burners beside the graph the fingers were at 0.84 of 1 after 2.5 s. The next word's
# trajectory comes at least 3.5 s after this onset.
REACH_S = 3.2
TOLERANCE = 0.05  # fingers vs the published trajectory (the control loop's job)
GESTURE = 0.25  # published trajectory vs the vocabulary gesture (gesture accuracy)
WATCHDOG_S = 1.0  # sensor and command watchdogs in the every-word test (defaults 0.2 s)
MODEL = os.environ.get("SPEECH_HAND_TEST_MODEL", "")


@pytest.fixture(scope="module")
def spoken_file(tmp_path_factory):
    if missing_engine_binaries(["flite"]):
        pytest.skip("flite is not installed; run 'make setup'")
    samples, spoken = command_sequence(WORDS, voice=VOICE, gap_s=GAP_S)
    path = write_sequence(tmp_path_factory.mktemp("graph") / "commands.wav", samples)
    return path, spoken, samples.size / 16000


@pytest.fixture(scope="module")
def every_word_file(tmp_path_factory):
    if missing_engine_binaries(["flite"]):
        pytest.skip("flite is not installed; run 'make setup'")
    samples, spoken = command_sequence(EVERY_WORD, voice=VOICE, gap_s=GAP_S)
    path = write_sequence(tmp_path_factory.mktemp("graph") / "every_word.wav", samples)
    return path, spoken, samples.size / 16000


def overrides(wav, **extra):
    o = {"audio_capture": {"source": "file", "file": str(wav), "realtime": True},
         # not the home folder's voice profile: the test voice must move the hand
         "traj_cnn": {"speaker_gate": "disabled"}}
    if MODEL:
        o["traj_cnn"]["model_path"] = MODEL
    for node, values in extra.items():
        o.setdefault(node, {}).update(values)
    return o


def published_between(rec, t_from, t_to):
    """The last trajectory received in [t_from, t_to] (None if none)."""
    got = [np.array(d) for t, d in rec.trajectories if t_from <= t <= t_to]
    return got[-1] if got else None


def position_at(rec, t):
    before = [pos for ts, pos in rec.joint_states if ts <= t]
    return np.array(before[-1]) if before else None


def watchdog_counters(rec):
    """How often the two watchdogs fired, for a failure message."""
    return {"hand_driver.safe_state_entries":
            rec.diagnostics.get("hand_driver", {}).get("safe_state_entries"),
            "hand_sim.stale_events": rec.diagnostics.get("hand_sim", {}).get("stale_events")}


def all_values_in_range(rec):
    trajectories = [v for _, d in rec.trajectories for v in d]
    positions = [v for _, p in rec.joint_states for v in p]
    commands = [v for _, c in rec.motor_commands for v in c]
    return (all(0.0 <= v <= 1.0 for v in trajectories + positions)
            and all(-1.0 <= v <= 1.0 for v in commands))


def test_every_vocabulary_word_moves_the_simulated_hand_to_its_gesture(every_word_file,
                                                                      tmp_path):
    wav, spoken, duration_s = every_word_file
    vocab = load_vocabulary()
    # This test is about gestures and holds, not the watchdogs: on a loaded 2-core machine
    # a process can be descheduled for more than their 0.2 s, which dips the held hand
    # (the fault tests and the nodes' own tests cover the watchdogs at their defaults).
    ovr = overrides(wav, hand_driver={"measurement_timeout_s": WATCHDOG_S},
                    hand_sim={"command_timeout_s": WATCHDOG_S})
    with GraphSession(ovr, out=open(tmp_path / "graph.log", "w")) as session:
        assert session.start(), (tmp_path / "graph.log").read_text()
        rec = session.monitor.rec
        assert session.monitor.wait_until(lambda r: r.first_audio_stamp_s is not None, 60)
        session.sleep(duration_s + 1.0)
        t0 = rec.first_audio_stamp_s
        for i, word in enumerate(spoken):
            target = vocab.trajectory(word.word)
            until = t0 + (spoken[i + 1].onset_s if i + 1 < len(spoken) else duration_s)
            published = published_between(rec, t0 + word.onset_s, until)
            assert published is not None, f"nothing published for '{word.word}'"
            if word.word not in VOICE_MISSES:
                assert np.max(np.abs(published - target)) <= GESTURE, (word.word, published)
            pos = position_at(rec, t0 + word.onset_s + REACH_S)
            assert pos is not None
            assert np.max(np.abs(pos - published)) <= TOLERANCE, (
                f"'{word.word}': fingers at {pos.round(2)} {REACH_S} s after the word, "
                f"trajectory {published.round(2)}")
            if i + 1 < len(spoken):  # it holds until the next word
                later = position_at(rec, until)
                assert np.max(np.abs(later - published)) <= TOLERANCE, (
                    f"'{word.word}': fingers at {later.round(3)} at the next onset, holding "
                    f"{published.round(3)}; watchdogs: {watchdog_counters(rec)}")
        # One decision per word: silence between words publishes nothing.
        assert len(rec.events) == len(spoken), [e.decision for _, e in rec.events]
        assert all_values_in_range(rec)
        for (_, event), word in zip(rec.events, spoken, strict=True):
            assert abs(stamp_s(event.speech_start) - (t0 + word.onset_s)) < 0.3


def test_killed_traj_cnn_holds_then_relaxes_and_killed_hand_sim_means_safe_state(
        spoken_file, tmp_path):
    wav, spoken, _ = spoken_file
    first = spoken[0]  # "zero": every finger closed
    vocab = load_vocabulary()
    ovr = overrides(wav, hand_driver={"source_lost_hold_s": 2.0})
    with GraphSession(ovr, out=open(tmp_path / "graph.log", "w"),
                      on_exit="continue") as session:
        assert session.start(), (tmp_path / "graph.log").read_text()
        mon = session.monitor
        rec = mon.rec
        assert mon.wait_until(lambda r: r.first_audio_stamp_s is not None, 60)
        assert mon.wait_until(lambda r: r.trajectories, 20), "no trajectory for the first word"
        target = np.array(rec.trajectories[0][1])
        assert np.max(np.abs(target - vocab.trajectory(first.word))) <= GESTURE
        assert mon.wait_until(lambda r: r.joint_states and np.max(np.abs(
            np.array(r.joint_states[-1][1]) - target)) <= TOLERANCE, REACH_S + 1)
        os.kill(session.process("traj_cnn").pid, signal.SIGKILL)
        killed = time.time()
        time.sleep(1.0)  # inside the liveliness lease + hold: the gesture holds
        assert np.max(np.abs(position_at(rec, time.time()) - target)) <= TOLERANCE
        # 1 s lease + 2 s hold + the fingers opening (< 1 s)
        assert mon.wait_until(lambda r: max(r.joint_states[-1][1]) <= 0.05, 6.0), \
            "the hand did not relax after traj_cnn died"
        relaxed_after = time.time() - killed
        assert relaxed_after >= 2.0, f"relaxed after {relaxed_after:.1f} s: no hold"
        os.kill(session.process("hand_sim").pid, signal.SIGKILL)
        assert mon.wait_until(lambda r: r.diagnostic_messages.get("hand_driver", "")
                              .startswith("safe state"), 5.0), rec.diagnostic_messages
        assert mon.wait_until(lambda r: r.motor_commands and
                              r.motor_commands[-1][1] == [0.0] * 5, 2.0)
        assert all_values_in_range(rec)


def test_burst_of_malformed_input_is_rejected_and_the_graph_keeps_working(
        spoken_file, tmp_path):
    from hand_msgs.msg import AudioChunk
    from rclpy.duration import Duration
    from rclpy.qos import LivelinessPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float32MultiArray

    wav, spoken, duration_s = spoken_file
    vocab = load_vocabulary()
    ovr = overrides(wav, hand_driver={"diagnostics_period_s": 0.2})
    with GraphSession(ovr, out=open(tmp_path / "graph.log", "w"), audio=False) as session:
        assert session.start(), (tmp_path / "graph.log").read_text()
        mon = session.monitor
        node = mon.node
        audio = node.create_publisher(AudioChunk, "/audio/chunks", QoSProfile(
            depth=50, reliability=ReliabilityPolicy.RELIABLE))
        traj = node.create_publisher(Float32MultiArray, "/hand/trajectory", QoSProfile(
            depth=10, liveliness=LivelinessPolicy.AUTOMATIC,
            liveliness_lease_duration=Duration(seconds=1.0)))
        assert mon.wait_until(lambda _r: audio.get_subscription_count() >= 1
                              and traj.get_subscription_count() >= 1, 30)

        def rejected(r, node_name, key):
            return int(r.diagnostics.get(node_name, {}).get(key, 0))

        # A volatile reader drops what a writer sent before the reader matched it (our
        # side matching first is not enough): wait until the driver lists this publisher.
        assert mon.wait_until(lambda r: rejected(r, "hand_driver", "trajectory_publishers")
                              >= 2, 30), mon.rec.diagnostics.get("hand_driver")
        for k in range(20):
            bad = AudioChunk(seq=k, sample_rate=16000, channels=1)
            bad.samples = [] if k % 2 else list(range(5)) * 0
            audio.publish(bad)
            odd = AudioChunk(seq=100 + k, sample_rate=16000, channels=2, samples=[1, 2, 3])
            audio.publish(odd)
            for bad_traj in ([0.5] * (k % 4), [float("nan"), 0, 0, 0, 1], [2.0, 0, 0, 0, 0]):
                traj.publish(Float32MultiArray(data=bad_traj))
            # Three at a time, well within the driver's queue of 10; the next burst goes
            # once the driver has counted these, however busy the machine (finding 7).
            assert mon.wait_until(lambda r, n=3 * (k + 1): rejected(
                r, "hand_driver", "rejected_trajectories") >= n, 30), \
                mon.rec.diagnostics.get("hand_driver")
        assert mon.wait_until(lambda r: rejected(r, "hand_driver", "rejected_trajectories")
                              == 60, 10), mon.rec.diagnostics.get("hand_driver")
        assert mon.wait_until(lambda r: rejected(r, "traj_cnn", "rejected_empty") == 20
                              and rejected(r, "traj_cnn", "rejected_malformed") == 20, 10), \
            mon.rec.diagnostics.get("traj_cnn")
        assert max(mon.rec.joint_states[-1][1]) <= 0.05  # nothing moved the hand
        with mon.lock:  # what this test itself published is not the graph's output
            mon.rec.trajectories.clear()
        # The graph still works: replay the spoken file through the real audio node.
        node.destroy_publisher(audio)
        session.start_audio()
        first = spoken[0]
        assert mon.wait_until(lambda r: r.joint_states and np.max(np.abs(
            np.array(r.joint_states[-1][1]) - vocab.trajectory(first.word))) <= GESTURE,
            first.onset_s + REACH_S + 10), "the graph did not answer after the burst"
        assert all_values_in_range(mon.rec)


def test_i2c_backend_on_emulated_boards_with_nacks(spoken_file, tmp_path):
    wav, spoken, duration_s = spoken_file
    vocab = load_vocabulary()
    ovr = overrides(wav, hand_driver={
        "i2c_bus": "emulated", "emulated_nack_address": 0x0C,
        "emulated_nack_after_s": 0.5, "emulated_nack_for_s": 1.0})
    with GraphSession(ovr, backend="i2c", out=open(tmp_path / "graph.log", "w")) as session:
        assert session.start(), (tmp_path / "graph.log").read_text()
        mon = session.monitor
        rec = mon.rec
        assert mon.wait_until(lambda r: r.first_audio_stamp_s is not None, 60)
        session.sleep(spoken[1].onset_s + 1.0)
        t0 = rec.first_audio_stamp_s
        pos = position_at(rec, t0 + spoken[0].onset_s + REACH_S)
        assert np.max(np.abs(pos - vocab.trajectory(spoken[0].word))) <= GESTURE
        log = (tmp_path / "graph.log").read_text()
        assert "NACKing address 0x0C" in log and "safe state" in log
        assert int(rec.diagnostics["hand_driver"]["i2c.transfer_errors"]) > 0
        assert all_values_in_range(rec)


def _start_launch(tmp_path, wav, *extra: str):
    """`speech-hand launch` replaying ``wav`` (speaker gate off), its output in a log."""
    import subprocess
    import sys

    argv = [sys.executable, "-m", "speech_hand_cli.cli", "launch", "--source", "file",
            "--file", str(wav), *extra, "-p", "traj_cnn.speaker_gate:=disabled"]
    if MODEL:
        argv += ["--model", MODEL]
    log = tmp_path / "launch.log"
    with open(log, "w") as out:
        proc = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT,
                                start_new_session=True)
    return proc, log


def test_launch_with_a_file_source_starts_the_audio_when_the_graph_is_ready(tmp_path):
    """Finding 5: `speech-hand launch --source file` lost the first word to model loading.

    The file starts with 2.5 s of room noise, so the first word has the model's whole
    context before it (what this checks is readiness: a lost first word would make the
    first trajectory the next word's, the relaxed "banana")."""

    from hand_bringup.graph_monitor import GraphMonitor

    if missing_engine_binaries(["flite"]):
        pytest.skip("flite is not installed; run 'make setup'")
    samples, spoken = command_sequence(WORDS, voice=VOICE, gap_s=GAP_S, lead_s=2.5)
    wav = write_sequence(tmp_path / "launch.wav", samples)
    duration_s = samples.size / 16000
    vocab = load_vocabulary()
    mon = GraphMonitor("launch_test_monitor")  # also listens to /audio/chunks: not "ready"
    proc, log = _start_launch(tmp_path, wav)
    try:
        assert mon.wait_until(lambda r: r.trajectories, duration_s + 120), log.read_text()
        first = np.array(mon.rec.trajectories[0][1])
        assert np.max(np.abs(first - vocab.trajectory(spoken[0].word))) <= GESTURE, \
            (first, log.read_text())
        assert proc.wait(timeout=duration_s + 60) == 0, log.read_text()  # the file ended
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)
            proc.wait(timeout=30)
        mon.close()
    text = log.read_text()
    lines = text.splitlines()
    ready = next(i for i, line in enumerate(lines) if "graph ready: starting audio_capture"
                 in line)
    # traj_cnn logs its gate line after loading the model (its "model ..." line comes
    # after the subscription that readiness waits for, so it may follow "ready")
    loaded = next(i for i, line in enumerate(lines) if line.startswith("[traj_cnn]")
                  and "speaker gate" in line.lower())
    assert loaded < ready, text
    assert "Traceback" not in text


def _launched_pids(text: str) -> list[int]:
    """The node pids a launcher's log names ("started NAME (PKG/EXE, pid N)")."""
    import re

    return [int(m) for m in re.findall(r"\[launch\] (?:started|restarting) .*pid (\d+)", text)]


def _process_alive(pid: int) -> bool:
    try:
        state = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != "Z"


def _process_report(pid: int) -> str:
    """What a process still alive is doing: its state, signal masks and each thread's
    kernel wait channel (a node that outlived its launcher once, under load 4+)."""
    try:
        status = [line.strip() for line in open(f"/proc/{pid}/status")
                  if line.startswith(("Name", "State", "PPid", "SigPnd", "ShdPnd", "SigBlk",
                                      "SigIgn", "SigCgt"))]
        tasks = []
        for task in sorted(os.listdir(f"/proc/{pid}/task")):
            base = f"/proc/{pid}/task/{task}"
            state = open(f"{base}/stat").read().rsplit(")", 1)[1].split()[0]
            tasks.append(f"{task} {open(f'{base}/comm').read().strip()} {state} "
                         f"{open(f'{base}/wchan').read()}")
    except OSError as error:
        return f"pid {pid}: {error}"
    return f"pid {pid}: " + "; ".join(status) + "\n  threads: " + ", ".join(tasks)


@pytest.mark.parametrize("sig_name", ["SIGTERM", "SIGKILL"])
def test_a_terminated_launcher_leaves_no_node_running(spoken_file, tmp_path, sig_name):
    """Issue 41, item 1: SIGTERM to `speech-hand launch` left all four nodes running,
    orphaned, with the looping audio still driving the hand, and its params file behind.
    SIGTERM: the nodes are stopped within the grace period and the file removed; SIGKILL
    (nothing can be cleaned up by the launcher): the nodes get the kernel's death signal."""

    wav, _spoken, _duration_s = spoken_file
    proc, log = _start_launch(tmp_path, wav, "--loop")
    pids: list[int] = []
    try:
        deadline = time.monotonic() + 120
        while "started audio_capture" not in log.read_text() and time.monotonic() < deadline:
            assert proc.poll() is None, log.read_text()
            time.sleep(0.2)
        text = log.read_text()
        pids = _launched_pids(text)
        assert len(pids) == 4, text
        params = text.split("[launch] parameters: ", 1)[1].split("\n", 1)[0]
        assert os.path.exists(params), text
        proc.send_signal(getattr(signal, sig_name))
        status = proc.wait(timeout=60)
        # Nodes stop within the launcher's 5 s grace (SIGKILL after it), plus load.
        deadline = time.monotonic() + 30
        while any(_process_alive(p) for p in pids) and time.monotonic() < deadline:
            time.sleep(0.1)
        alive = [p for p in pids if _process_alive(p)]
        assert not alive, log.read_text() + "\n".join(_process_report(p) for p in alive)
        if sig_name == "SIGTERM":
            assert status == 128 + signal.SIGTERM, log.read_text()
            assert not os.path.exists(params), log.read_text()
            assert "SIGTERM: stopping all nodes" in log.read_text()
            assert "Traceback" not in log.read_text()
        else:
            assert status == -signal.SIGKILL
            os.unlink(params)  # the one thing a SIGKILLed launcher cannot clean up
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=30)
        for pid in pids:
            if _process_alive(pid):
                os.kill(pid, signal.SIGKILL)


def test_ctrl_c_in_the_demo_stops_quietly_and_counts_unplayed_words(tmp_path):
    """Finding 8: Ctrl-C printed an ExternalShutdownException traceback and counted the
    words it never played as "not detected"; finding 6: no home-folder speaker gate."""
    import subprocess
    import sys

    if missing_engine_binaries(["flite"]):
        pytest.skip("flite is not installed; run 'make setup'")
    argv = [sys.executable, "-m", "speech_hand_cli.cli", "demo", "--words", "zero,off,zero,off",
            "--gap-s", "3", "--out", str(tmp_path / "demo"), "--quiet"]
    if MODEL:
        argv += ["--model", MODEL]
    # A voice profile in this HOME would gate every other voice if the demo obeyed it.
    home = tmp_path / "home"
    (home / ".config" / "speech_hand").mkdir(parents=True)
    (home / ".config" / "speech_hand" / "voice_profile.json").write_text("{not a profile")
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            env={**os.environ, "HOME": str(home)}, text=True)
    lines = []
    try:
        for line in proc.stdout:
            lines.append(line)
            if "[demo] audio is reaching the graph" in line:
                break
        time.sleep(2.0)  # the first word is playing; the last ones are not yet
        proc.send_signal(signal.SIGINT)
        rest, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    out = "".join(lines) + rest
    assert proc.returncode == 0, out
    assert "Traceback" not in out and "ExternalShutdownException" not in out, out
    assert "not played" in out and "were not played" in out, out
