"""The demo: speak commands to the simulated hand. `speech-hand demo [--source mic]`.

With the file source (default) it synthesizes a short spoken command sequence offline,
starts traj_cnn, hand_driver and hand_sim, then plays the sequence through
audio_capture in real time, and prints per utterance: the word, the trajectory
published, the finger positions reached and the latencies (speech end -> trajectory,
trajectory -> all fingers within 5 %). It writes the run as CSV and a plot of setpoints
vs positions, and says where. With ``--source mic`` the same graph listens to the
microphone until Ctrl-C.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

DEFAULT_WORDS = "one,five,two,off,banana,three,zero,on,four"
SETTLE_TOLERANCE = 0.05


@dataclass
class UtteranceReport:
    """What the graph did with one spoken word."""

    word: str
    expected: list[float]
    heard: bool
    decision: str
    nearest_word: str
    published: list[float] | None
    reached: list[float] | None
    speech_end_to_trajectory_ms: float | None
    node_latency_ms: float | None
    trajectory_to_fingers_ms: float | None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare `demo`'s arguments."""
    parser.add_argument("--source", choices=("file", "mic"), default="file")
    parser.add_argument("--words", default=DEFAULT_WORDS,
                        help=f"comma-separated words to say (default {DEFAULT_WORDS})")
    parser.add_argument("--voice", default="flite:rms:t0",
                        help="synthetic voice engine:voice[:variant] (file source)")
    parser.add_argument("--gap-s", type=float, default=3.0, help="silence between words")
    parser.add_argument("--out", type=Path, default=Path("demo_output"),
                        help="folder for the WAV, the CSV and the plot")
    parser.add_argument("--params", type=Path, help="parameter file (default: the shipped one)")
    parser.add_argument("--model", help="traj_cnn checkpoint (default: the shipped model)")
    parser.add_argument("--device", help="microphone device (--source mic)")
    parser.add_argument("--quiet", action="store_true", help="do not show the nodes' output")


def settle_time_s(joint_states, t_from: float, target: list[float], until: float) -> float | None:
    """First time after ``t_from`` at which every finger is within 5 % of ``target``."""
    for t, pos in joint_states:
        if t_from <= t <= until and len(pos) == 5 and all(
                abs(p - q) <= SETTLE_TOLERANCE for p, q in zip(pos, target, strict=True)):
            return t - t_from
    return None


def analyse(rec, spoken, t0: float, vocabulary,
            stopped_at: float = float("inf")) -> list[UtteranceReport]:
    """Match what was said (onsets relative to ``t0``) to what the graph did.

    Words whose audio had not finished playing when the demo was stopped (Ctrl-C,
    ``stopped_at``) are reported as "not played", not as "not detected".
    """
    from hand_bringup.graph_monitor import stamp_s

    reports = []
    for i, word in enumerate(spoken):
        if t0 + word.onset_s + word.duration_s > stopped_at:
            reports.append(UtteranceReport(
                word=word.word, expected=[float(v) for v in vocabulary.trajectory(word.word)],
                heard=False, decision="not played", nearest_word="", published=None,
                reached=None, speech_end_to_trajectory_ms=None, node_latency_ms=None,
                trajectory_to_fingers_ms=None))
            continue
        start = t0 + word.onset_s
        stop = t0 + word.onset_s + word.duration_s
        until = t0 + spoken[i + 1].onset_s if i + 1 < len(spoken) else float("inf")
        expected = [float(v) for v in vocabulary.trajectory(word.word)]
        event = next((e for _, e in rec.events
                      if start - 0.4 <= stamp_s(e.speech_start) <= stop + 0.2), None)
        traj = None
        if event is not None and len(event.published):
            decided = stamp_s(event.header.stamp)
            traj = next(((t, d) for t, d in rec.trajectories if decided - 0.05 <= t <= until),
                        None)
        reached = None
        before = [pos for t, pos in rec.joint_states if t <= min(until, time.time())]
        if before:
            reached = [round(float(v), 3) for v in before[-1]]
        settle = None
        if traj is not None:
            s = settle_time_s(rec.joint_states, traj[0], traj[1], until)
            settle = None if s is None else s * 1000.0
        reports.append(UtteranceReport(
            word=word.word,
            expected=expected,
            heard=event is not None,
            decision=event.decision if event else "not detected",
            nearest_word=event.nearest_word if event else "",
            published=[round(float(v), 3) for v in traj[1]] if traj else None,
            reached=reached,
            speech_end_to_trajectory_ms=(traj[0] - stamp_s(event.speech_end)) * 1000.0
            if traj and event else None,
            node_latency_ms=float(event.latency_ms) if event else None,
            trajectory_to_fingers_ms=settle,
        ))
    return reports


def _fmt(values) -> str:
    return "-" if values is None else "[" + " ".join(f"{v:.2f}" for v in values) + "]"


def _ms(value) -> str:
    return "-" if value is None else f"{value:.0f}"


def print_reports(reports: list[UtteranceReport], out=sys.stdout) -> None:
    """The per-utterance table."""
    out.write("\nword      heard as  decision           published trajectory     fingers reached"
              "          end->traj ms  node ms  traj->5% ms\n")
    for r in reports:
        out.write(f"{r.word:<9} {r.nearest_word or '-':<9} {r.decision:<18} "
                  f"{_fmt(r.published):<24} {_fmt(r.reached):<24} "
                  f"{_ms(r.speech_end_to_trajectory_ms):>12} {_ms(r.node_latency_ms):>8} "
                  f"{_ms(r.trajectory_to_fingers_ms):>12}\n")
    played = [r for r in reports if r.decision != "not played"]
    ok = sum(1 for r in played if r.reached is not None and all(
        abs(a - b) <= 0.25 for a, b in zip(r.reached, r.expected, strict=True)))
    out.write(f"\n{ok}/{len(played)} words left the hand in their vocabulary gesture "
              "(every finger within 0.25).\n")
    if len(played) < len(reports):
        out.write(f"{len(reports) - len(played)} words were not played (the demo was "
                  "stopped).\n")


def write_run_csv(rec, path: Path, t0: float) -> Path:
    """Setpoints and positions over time, in hand_sim.plot's CSV format."""
    from hand_sim.run_csv import RunRecorder

    with RunRecorder(path) as recorder:
        setpoint = [0.0] * 5
        trajs = list(rec.trajectories)
        k = 0
        for t, pos in rec.joint_states:
            while k < len(trajs) and trajs[k][0] <= t:
                setpoint = trajs[k][1]
                k += 1
            if len(pos) == 5 and t >= t0:
                recorder.record(t - t0, setpoint, pos)
    return path


def draw_pictures(run_record, out_dir: Path, spoken, reports, rec, t0: float):
    """The setpoints plot with each word marked, and one contact sheet of the hands."""
    from hand_sim.plot import HandPose, WordMark, contact_sheet, plot_run

    from hand_bringup.graph_monitor import stamp_s

    for old in out_dir.glob("hand_*.png"):  # an older demo's per-word drawings
        old.unlink()
    if spoken:
        marks = [WordMark(w.onset_s, w.word, r.decision, r.expected, r.nearest_word)
                 for w, r in zip(spoken, reports, strict=True)]
    else:  # the microphone: mark what the graph heard, when speech started
        marks = [WordMark(stamp_s(e.speech_start) - t0, e.nearest_word, e.decision,
                          list(e.published) or None) for _, e in rec.events]
    png = plot_run(run_record, out_dir / "setpoints_vs_positions.png", marks=marks,
                   title="speech-hand demo: setpoints (orange) vs finger positions (blue), "
                         "each word's gesture (green); 0 = open, 1 = closed\n"
                         "dotted line: a word said, labelled word \u2192 heard as, decision")
    first, last = float(run_record.time_s[0]), float(run_record.time_s[-1])
    poses = []
    for i, mark in enumerate(marks):
        # the hand just before the next word (or at the end): the gesture the word left
        t_show = marks[i + 1].time_s - 0.1 if i + 1 < len(marks) else last
        _, positions = run_record.pose_at(min(max(t_show, first), last))
        heard = f"heard '{mark.heard_as}'" if mark.heard_as else "not heard"
        poses.append(HandPose(list(positions), mark.target,
                              f"{i + 1}. '{mark.word}' ({heard})\n{mark.decision}"))
    sheet = contact_sheet(poses, out_dir / "hands.png", title=(
        "speech-hand demo: the hand after each word (solid: reached, dashed orange: the "
        "word's gesture)")) if poses else None
    return png, sheet


def start_bag_recorder(bag_dir: Path):
    """`speech-hand bag record -a` into ``bag_dir`` (replacing an older demo's bag).

    The recorder is the toolbox's (speech_hand_cli), run as its installed program and
    never imported: hand_bringup does not depend on it. Without it the demo keeps no bag.
    """
    import shutil
    import subprocess

    from hand_bringup.launcher import RunError, find_executable

    if bag_dir.exists():
        shutil.rmtree(bag_dir)
    try:
        toolbox = find_executable("speech_hand_cli", "speech-hand")
    except RunError:
        print("[demo] speech_hand_cli (the speech-hand toolbox) is not installed: the run "
              "is not recorded as a bag", file=sys.stderr)
        return None
    return subprocess.Popen([sys.executable, str(toolbox), "bag", "record", "-a",
                             "-x", "^/rosout$|^/parameter_events$", "-o", str(bag_dir),
                             "--quiet"])


def stop_bag_recorder(recorder, bag_dir: Path) -> Path | None:
    """Stop the recorder as Ctrl-C would (it closes the bag); the bag, if it was written.

    A recorder that did not finish its bag (killed after 30 s, or out of disk space) left
    every chunk it wrote: the bag is reindexed into a complete one (`bag reindex`).
    """
    import signal
    import subprocess

    if recorder is None:
        return None
    if recorder.poll() is None:
        recorder.send_signal(signal.SIGINT)
        try:
            recorder.wait(timeout=30)
        except subprocess.TimeoutExpired:
            recorder.kill()
            recorder.wait()
    if not (bag_dir / "metadata.yaml").is_file() and any(bag_dir.glob("*.mcap")):
        print(f"[demo] reindexing {bag_dir}, which its recorder did not finish",
              file=sys.stderr, flush=True)
        done = subprocess.run([*recorder.args[:2], "bag", "reindex", str(bag_dir)])
        if done.returncode != 0:
            print(f"[demo] the bag recorder did not finish and {bag_dir} cannot be "
                  "reindexed (see above)", file=sys.stderr)
    return bag_dir if (bag_dir / "metadata.yaml").is_file() else None


def bag_counts(bag: Path) -> tuple[int, int]:
    """Messages and topics of a finished bag, from its rosbag2 ``metadata.yaml``."""
    import yaml

    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    return int(info["message_count"]), len(info["topics_with_message_count"])


def _plan(args: argparse.Namespace, out_dir: Path) -> tuple[dict[str, dict], list, float]:
    """The nodes' overrides, the words to be played (file source) and how long to listen."""
    overrides: dict[str, dict] = {"hand_driver": {"backend": "sim"}}
    spoken = []
    if args.source == "file":
        from hand_bringup.demo_audio import command_sequence, write_sequence

        words = [w.strip() for w in args.words.split(",") if w.strip()]
        print(f"[demo] synthesizing {len(words)} words with voice {args.voice} ...")
        samples, spoken = command_sequence(words, voice=args.voice, gap_s=args.gap_s)
        wav = write_sequence(out_dir / "commands.wav", samples)
        overrides["audio_capture"] = {"source": "file", "file": str(wav.resolve()),
                                      "realtime": True, "loop": False}
        # A synthetic voice is nobody's enrolled voice: a profile in the home folder
        # must not silence the demo (the microphone demo keeps the user's gate).
        overrides["traj_cnn"] = {"speaker_gate": "disabled"}
        duration_s = samples.size / 16000
    else:
        overrides["audio_capture"] = {"source": "mic", "on_device_error": "exit"}
        if args.device is not None:
            overrides["audio_capture"]["device"] = args.device
        duration_s = float("inf")
    if args.model:
        overrides.setdefault("traj_cnn", {})["model_path"] = str(Path(args.model).resolve())
    return overrides, spoken, duration_s


def _report(rec: Any, out_dir: Path, spoken: list, vocabulary: Any, stopped_at: float,
            bag: Path | None, status: int) -> int:
    """Print what was heard, write the CSV and the pictures; the demo's exit status."""
    t0 = rec.first_audio_stamp_s or (rec.joint_states[0][0] if rec.joint_states else time.time())
    if rec.first_audio_stamp_s is None and stopped_at < float("inf"):
        t0 = stopped_at  # stopped before any audio played: no word was played
    reports: list[UtteranceReport] = []
    if spoken:
        reports = analyse(rec, spoken, t0, vocabulary, stopped_at)
        print_reports(reports)
    else:
        for _, e in rec.events:
            print(f"heard: {e.decision} nearest '{e.nearest_word}' "
                  f"published {_fmt(list(e.published) or None)} latency {e.latency_ms:.0f} ms")
    if not rec.joint_states:
        print("[demo] no joint states were recorded; nothing to plot", file=sys.stderr)
        return 1
    from hand_sim.run_csv import read_run_csv

    csv_path = write_run_csv(rec, out_dir / "run.csv", t0)
    png, sheet = draw_pictures(read_run_csv(csv_path), out_dir, spoken, reports, rec, t0)
    values = [v for _, d in rec.trajectories for v in d] + [
        v for _, p in rec.joint_states for v in p]
    if values and (min(values) < 0.0 or max(values) > 1.0):
        print("[demo] ERROR: a value outside [0, 1] was published", file=sys.stderr)
        return 1
    print(f"\n[demo] run recorded in {csv_path}\n[demo] plot of setpoints vs positions: {png}")
    if bag is not None:
        messages, topics = bag_counts(bag)
        print(f"[demo] every topic recorded as a rosbag2 (MCAP) bag: {bag} ({messages} "
              f"messages, {topics} topics; `speech-hand bag info {bag}`)")
    if sheet is not None:
        print(f"[demo] the hand after each word, side by side: {sheet}")
    return status


def run(args: argparse.Namespace) -> int:
    """Run the demo; 0 when the graph ran (whatever it heard), 1 when a node failed."""
    from traj_cnn.runtime.vocabulary import load_vocabulary

    from hand_bringup.graph_params import ParamsError
    from hand_bringup.launcher import LaunchError

    out_dir: Path = args.out
    out_dir.mkdir(parents=True, exist_ok=True)
    vocabulary = load_vocabulary()
    overrides, spoken, duration_s = _plan(args, out_dir)
    from hand_bringup.graph_session import GraphSession

    recorder = start_bag_recorder(out_dir / "bag")
    if args.source == "file" and recorder is not None:  # the file waits for the recorder too
        overrides["audio_capture"]["wait_for_subscribers"] = 3
    try:
        sink = open("/dev/null", "w") if args.quiet else None  # noqa: SIM115
        session = GraphSession(overrides, params=args.params, backend="sim", out=sink)
    except (LaunchError, ParamsError) as err:
        print(f"speech-hand demo: {err}", file=sys.stderr)
        stop_bag_recorder(recorder, out_dir / "bag")
        return 2
    print("[demo] starting traj_cnn, hand_driver and hand_sim ...")
    stopped_at = float("inf")
    monitor = None
    try:
        if not session.start():
            print("[demo] the graph did not come up; see the node output above", file=sys.stderr)
            return 1
        if args.source == "file":
            print(f"[demo] playing {duration_s:.1f} s of speech in real time ...")
        else:
            print("[demo] listening to the microphone; speak a command, Ctrl-C to stop.")
        monitor = session.monitor
        assert monitor is not None
        if monitor.wait_until(lambda r: r.first_audio_stamp_s is not None, 60):
            print("[demo] audio is reaching the graph", flush=True)
        session.sleep(duration_s + 2.0)
    except KeyboardInterrupt:  # anywhere: stop the graph, report what was played
        stopped_at = time.time()
        print("\n[demo] Ctrl-C: stopping the graph")
    finally:
        status = session.stop()
        bag = stop_bag_recorder(recorder, out_dir / "bag")
    if args.source == "mic" and status != 0:
        print("[demo] the microphone could not be used (see above); `speech-hand demo` "
              "without --source mic replays synthesized speech instead", file=sys.stderr)
    if monitor is None:
        return 1 if stopped_at == float("inf") else 0
    return _report(monitor.rec, out_dir, spoken, vocabulary, stopped_at, bag, status)


