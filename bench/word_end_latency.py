"""Speech end -> trajectory on real utterances through traj_cnn_node, with the accuracy.

    source env.sh && python bench/word_end_latency.py [--config 100:250 --config 20:250:160]

Each ``--config CHUNK_MS:HANGOVER_MS[:EARLY_COMMIT_MS]`` starts ``python -m
traj_cnn.traj_cnn_node`` (utterance mode, one thread, the shipped model unless
``--model``; early commit 0 = off) and publishes the same real utterances to it as
hand_msgs/AudioChunk of CHUNK_MS in real time, stamped as audio_capture stamps (the
capture time of a chunk's first sample), each clip followed by ``--gap-s`` of
near-silence. The utterances are the real testing split of
speech_commands_real (speakers the default model never trained on): every clip of a
vocabulary word, then other words up to ``--clips``, in a seeded order. Per utterance it
keeps the node's UtteranceEvent (its detector's speech end, its decision) and the
arrival of the /hand/trajectory that followed. Latency is that arrival minus the speech
end, the figure `speech-hand demo` prints. Accuracy is judged as `speech-hand eval`
judges the node's decision. Writes bench/results/word_end_latency.json and .md, and
word_end_latency_timeline.png (after ``--out``), one word's timeline per config. Not part
of the test suite.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import random
import time
from typing import Any

import numpy as np
from benchmark_inputs import (
    RESULTS_DIR,
    RUNS_DIR,
    default_recipe,
    heldout_sets,
    machine_notes,
    start_traj_cnn,
    write_json,
)
from node_common.testing import stop_node
from traj_cnn.runtime.embedding_feature import clip_floor_rms

RATE_HZ = 16000
LEAD_IN_S = 2.5  # the front end's context before the first word
MOVING = ("zero", "one", "two", "three", "four", "on")


@dataclasses.dataclass
class Config:
    """One run: the chunk length the node receives, its end-of-speech hangover and its
    early commit (0 = off)."""

    chunk_ms: float
    hangover_ms: float
    early_commit_ms: float = 0.0

    @classmethod
    def parse(cls, text: str) -> Config:
        """``CHUNK_MS:HANGOVER_MS[:EARLY_COMMIT_MS]``, each within the node's own ranges."""
        try:
            config = cls(*(float(v) for v in text.split(":")))
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(
                f"{text}: CHUNK_MS:HANGOVER_MS[:EARLY_COMMIT_MS]") from None
        if not (10.0 <= config.chunk_ms <= 2000.0 and 10.0 <= config.hangover_ms <= 5000.0
                and 0.0 <= config.early_commit_ms < config.hangover_ms):
            raise argparse.ArgumentTypeError(f"{text}: chunk 10..2000 ms, hangover 10..5000 "
                                             "ms, early commit 0 (off) or below the hangover")
        return config

    @property
    def name(self) -> str:
        """How the report names the run."""
        return (f"chunk {self.chunk_ms:g} ms, hangover {self.hangover_ms:g} ms, "
                + (f"early commit {self.early_commit_ms:g} ms" if self.early_commit_ms
                   else "no early commit"))


def pick_clips(words: list[str], vocabulary: set[str], limit: int, seed: int) -> list[int]:
    """Every vocabulary clip, then other words up to ``limit``, in a seeded order."""
    rng = np.random.default_rng(seed)
    ours = [i for i, w in enumerate(words) if w in vocabulary]
    others = [int(i) for i in rng.permutation([i for i, w in enumerate(words)
                                                if w not in vocabulary])]
    chosen = ours + others[:max(0, limit - len(ours))]
    return [chosen[i] for i in rng.permutation(len(chosen))]


def build_stream(waveforms: list[np.ndarray], gap_s: float, seed: int
                 ) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """The int16 stream and each clip's (first, end) sample in it. The quiet around a
    clip is noise at the clip's own floor, as a room's noise goes on around a word (and
    as evaluation places it)."""
    rng = np.random.default_rng(seed)

    def quiet(seconds: float, clip: np.ndarray) -> np.ndarray:
        return rng.standard_normal(int(seconds * RATE_HZ)) * max(1.0, clip_floor_rms(clip))

    pieces = [quiet(LEAD_IN_S, waveforms[0])] if waveforms else []
    spans, position = [], int(LEAD_IN_S * RATE_HZ)
    for wave in waveforms:
        spans.append((position, position + wave.size))
        pieces += [wave, quiet(gap_s, wave)]
        position += wave.size + int(gap_s * RATE_HZ)
    return np.clip(np.rint(np.concatenate(pieces)), -32768, 32767).astype(np.int16), spans


def match_utterances(spans_s: list[tuple[float, float]], events: list[dict],
                     arrivals: list[tuple[float, list[float]]]) -> list[dict | None]:
    """Per clip (capture-time span, s): the first event whose speech starts inside it,
    with the first trajectory that arrived at or after that event's decision."""
    out: list[dict | None] = []
    for first, end in spans_s:
        event = next((e for e in events if first - 0.05 <= e["speech_start"] < end), None)
        if event is not None:
            # the event is stamped just after its trajectory is published
            after = next(((t, v) for t, v in arrivals if t >= event["decided"] - 0.1), None)
            event = {**event, "trajectory_at": None if after is None else after[0]}
            if after is not None and after[0] - event["decided"] > 0.5:
                event["trajectory_at"] = None  # another utterance's trajectory
        out.append(event)
    return out


def judge(word: str, event: dict | None, vocabulary: set[str]) -> str:
    """right / wrong / missed for a vocabulary word, quiet / fired for another word."""
    moved = event is not None and any(v > 0.5 for v in event["published"])
    if word not in vocabulary:
        return "fired" if moved else "quiet"
    if word not in MOVING:
        return "wrong" if moved else "right"
    if event is None:
        return "missed"
    return "right" if event["decision"] == "command" and event["nearest"] == word else "wrong"


def percentiles(values: list[float]) -> dict[str, float] | None:
    """p50 / p95 / p99 / max in ms of latencies in seconds."""
    if not values:
        return None
    ms = np.array(values) * 1000.0
    return {"n": int(ms.size), **{f"p{q}_ms": float(np.percentile(ms, q)) for q in (50, 95, 99)},
            "max_ms": float(ms.max())}


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far (Linux /proc)."""
    fields = pathlib.Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def run_config(config: Config, audio: np.ndarray, model: pathlib.Path | None) -> dict:
    """Start the node, feed the stream in real time, collect events and trajectories."""
    import rclpy
    from hand_msgs.msg import AudioChunk, UtteranceEvent
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float32MultiArray

    node_log = RUNS_DIR / "word_end_latency_node.log"
    process = start_traj_cnn({"mode": "utterance", "num_threads": 1,
                              "vad_hangover_ms": config.hangover_ms,
                              "early_commit_ms": config.early_commit_ms},
                             model, node_log)
    rclpy.init()
    node = rclpy.create_node("word_end_latency_bench")
    events: list[dict] = []
    arrivals: list[tuple[float, list[float]]] = []

    def stamp(t) -> float:
        return t.sec + t.nanosec * 1e-9

    def on_event(message: UtteranceEvent) -> None:
        events.append({"speech_start": stamp(message.speech_start),
                       "speech_end": stamp(message.speech_end),
                       "decided": stamp(message.header.stamp), "decision": message.decision,
                       "nearest": message.nearest_word,
                       "distance": float(message.nearest_distance),
                       "published": [float(v) for v in message.published],
                       "latency_ms": float(message.latency_ms)})

    publisher = node.create_publisher(AudioChunk, "/audio/chunks", QoSProfile(
        depth=50, reliability=ReliabilityPolicy.RELIABLE))
    node.create_subscription(UtteranceEvent, "/traj_cnn/utterance", on_event, 1000)
    node.create_subscription(Float32MultiArray, "/hand/trajectory", lambda m: arrivals.append(
        (time.time(), [float(v) for v in m.data])), 1000)
    chunk = int(RATE_HZ * config.chunk_ms / 1000)
    chunk_stamps: list[float] = []
    try:
        started = time.monotonic()
        while publisher.get_subscription_count() < 1:
            rclpy.spin_once(node, timeout_sec=0.1)
            if process.poll() is not None or time.monotonic() - started > 120:
                raise SystemExit(f"traj_cnn_node did not come up; see {node_log}")
        rclpy.spin_once(node, timeout_sec=0.5)
        feed_started, cpu_before = time.monotonic(), cpu_seconds(process.pid)
        for index, first in enumerate(range(0, audio.size - chunk + 1, chunk)):
            message = AudioChunk()
            capture_ns = time.time_ns() - int(config.chunk_ms * 1e6)
            chunk_stamps.append(capture_ns * 1e-9)
            message.header.stamp.sec = capture_ns // 1_000_000_000
            message.header.stamp.nanosec = capture_ns % 1_000_000_000
            message.seq, message.sample_rate, message.channels = index, RATE_HZ, 1
            message.samples = audio[first:first + chunk]
            publisher.publish(message)
            deadline = feed_started + (index + 1) * config.chunk_ms / 1000
            while time.monotonic() < deadline:
                rclpy.spin_once(node, timeout_sec=max(0.0, deadline - time.monotonic()))
        end = time.monotonic() + 2.0  # the last word's decision
        while time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.05)
        node_cpu = (cpu_seconds(process.pid) - cpu_before) / (time.monotonic() - feed_started)
    finally:
        node.destroy_node()
        rclpy.shutdown()
        stop_node(process)
    return {"events": events, "arrivals": arrivals, "chunk_stamps": chunk_stamps,
            "chunk": chunk, "node_cpu_share": node_cpu}


def score_config(config: Config, raw: dict, spans: list[tuple[int, int]], words: list[str],
                 vocabulary: set[str]) -> dict:
    """Latency percentiles and the accuracy of one run."""
    stamps, chunk = raw["chunk_stamps"], raw["chunk"]

    def capture_time(sample: int) -> float:
        return stamps[min(sample // chunk, len(stamps) - 1)] + (sample % chunk) / RATE_HZ

    spans_s = [(capture_time(a), capture_time(b)) for a, b in spans]
    matched = match_utterances(spans_s, raw["events"], raw["arrivals"])
    verdicts = [judge(w, e, vocabulary) for w, e in zip(words, matched, strict=True)]
    latencies = [e["trajectory_at"] - e["speech_end"] for e in matched
                 if e is not None and e["trajectory_at"] is not None]
    moving = [v for w, v in zip(words, verdicts, strict=True) if w in MOVING]
    others = [v for w, v in zip(words, verdicts, strict=True) if w not in vocabulary]
    return {"config": dataclasses.asdict(config), "name": config.name,
            "node_cpu_share": raw["node_cpu_share"],
            "speech_end_to_trajectory": percentiles(latencies),
            "moving_right": moving.count("right"), "moving": len(moving),
            "relaxed_words_right": sum(v == "right" for w, v in zip(words, verdicts, strict=True)
                                       if w in vocabulary and w not in MOVING),
            "relaxed_words": sum(w in vocabulary and w not in MOVING for w in words),
            "other_fired": others.count("fired"), "others": len(others),
            "per_clip": [{"word": w, "verdict": v, "event": e, "span_s": s}
                         for w, v, e, s in zip(words, verdicts, matched, spans_s, strict=True)]}


def plot_timeline(results: list[dict], audio: np.ndarray, spans: list[tuple[int, int]],
                  path: pathlib.Path) -> str | None:
    """One moving word that every config got right: audio, detector, decision, fingers."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def latency(i: int) -> float:
        event = results[0]["per_clip"][i]["event"]
        return event["trajectory_at"] - event["speech_end"]

    # a typical word: right everywhere, ended by the hangover (not the length limit), and
    # the nearest to the first config's median latency
    typical = [i for i, clip in enumerate(results[0]["per_clip"])
               if clip["word"] in MOVING and all(
                   r["per_clip"][i]["verdict"] == "right" and r["per_clip"][i]["event"][
                       "trajectory_at"] and r["per_clip"][i]["event"]["speech_end"]
                   - r["per_clip"][i]["event"]["speech_start"] < 0.9 for r in results)]
    if not typical:
        return None
    median = results[0]["speech_end_to_trajectory"]["p50_ms"] / 1000.0
    pick = min(typical, key=lambda i: abs(latency(i) - median))
    word = results[0]["per_clip"][pick]["word"]
    figure, axes = plt.subplots(len(results), 1, figsize=(9, 2.8 * len(results)), sharex=True,
                                squeeze=False)
    first, end = spans[pick]
    for axis, result in zip(axes[:, 0], results, strict=True):
        clip = result["per_clip"][pick]
        event, (t_first, _) = clip["event"], clip["span_s"]
        zero = event["speech_end"]
        samples = audio[first:end + int(0.8 * RATE_HZ)] / 32768.0
        t = t_first - zero + np.arange(samples.size) / RATE_HZ
        axis.plot(t, samples, color="0.6", lw=0.5, label="audio")
        hang = result["config"]["hangover_ms"] / 1000.0
        axis.axvspan(event["speech_start"] - zero, 0.0, color="tab:blue", alpha=0.15,
                     label="detector: speech")
        axis.axvspan(0.0, hang, color="tab:orange", alpha=0.2, label="detector: hangover")
        if result["config"].get("early_commit_ms"):
            axis.axvline(result["config"]["early_commit_ms"] / 1000.0, color="tab:purple",
                         ls=":", label="early commit instant")
        axis.axvline(event["decided"] - zero, color="tab:red", ls="--", label="decision")
        arrive = event["trajectory_at"] - zero
        for finger, value in enumerate(event["published"]):
            axis.step([t[0], arrive, t[-1]], [0.0, value, value], where="post", lw=1.2,
                      label="published fingers" if finger == 0 else None, color="tab:green")
        axis.set_title(f"{result['name']}: \"{word}\", trajectory {arrive * 1000:.0f} ms after "
                       "speech end", fontsize=9)
        axis.set_ylim(-1.05, 1.05)
        axis.set_ylabel("audio / finger")
    axes[-1, 0].set_xlabel("time from the detector's speech end (s)")
    axes[-1, 0].legend(loc="lower left", fontsize=7, ncol=3)  # the last has every line
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return word


def by_ending(per_clip: list[dict], max_utterance_s: float = 1.0) -> dict[str, Any]:
    """Latency percentiles of the utterances the hangover ended, of those the detector
    cut at its length limit (answered at once, so they pull the median down), and of the
    moving commands the hangover ended (the ones an early commit can answer sooner)."""
    out: dict[str, Any] = {}
    for name, cut, moving in (("hangover_ended", False, False), ("cut_at_limit", True, False),
                              ("moving_commands_hangover_ended", False, True)):
        out[name] = percentiles([
            c["event"]["trajectory_at"] - c["event"]["speech_end"] for c in per_clip
            if c["event"] is not None and c["event"]["trajectory_at"] is not None
            and (not moving or c["word"] in MOVING)
            and (c["event"]["speech_end"] - c["event"]["speech_start"]
                 >= max_utterance_s - 0.02) == cut])
    return out


def markdown(report: dict[str, Any]) -> str:
    """The per-config table."""
    lines = ["# Speech end -> trajectory on real utterances (traj_cnn_node)", "",
             f"{report['clips']} real clips of the testing split ({report['moving']} moving "
             f"commands), each followed by {report['gap_s']:g} s of quiet, fed in real time; "
             f"model {report['model']}; load average "
             f"{report['machine']['load_average_1_5_15']} at the end.", "",
             "| config | trajectories | p50 ms | p95 ms | p99 ms | moving commands right | "
             "five/off relaxed | other words fired | node CPU % |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in report["runs"]:
        lat = r["speech_end_to_trajectory"] or {}
        lines.append(
            f"| {r['name']} | {lat.get('n', 0)} | {lat.get('p50_ms', float('nan')):.0f} | "
            f"{lat.get('p95_ms', float('nan')):.0f} | {lat.get('p99_ms', float('nan')):.0f} | "
            f"{r['moving_right']} / {r['moving']} | {r['relaxed_words_right']} / "
            f"{r['relaxed_words']} | {r['other_fired']} / {r['others']} | "
            f"{100 * r['node_cpu_share']:.1f} |")
    lines += ["", "Ended by the hangover / cut at the detector's 1 s limit / the moving "
                  "commands ended by the hangover (n, p50 / p95 ms):"]
    for r in report["runs"]:
        split = by_ending(r["per_clip"])
        lines.append(f"- {r['name']}: " + "; ".join(
            f"{name.replace('_', ' ')} {v['n']}, {v['p50_ms']:.0f} / {v['p95_ms']:.0f}"
            for name, v in split.items() if v))
    lines += ["", "Node CPU %: the node's CPU time over the wall time while it was fed. "
                  "Decisions that differ from the first config's (nearest word or verdict): "
                  + ", ".join(str(r["decisions_differ_from_first"]) for r in report["runs"])
                  + "."]
    if report.get("timeline_word"):
        lines += ["", f"`{report['timeline_file']}`: the timeline of one "
                      f"\"{report['timeline_word']}\" "
                      "in every config."]
    return "\n".join(lines) + "\n"


def main() -> int:
    """Run every config on the same utterances; write the report and the timeline."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", action="append", type=Config.parse,
                        help="CHUNK_MS:HANGOVER_MS[:EARLY_COMMIT_MS] (default: 100:250, "
                             "100:250:160, 20:250, 20:250:160)")
    parser.add_argument("--clips", type=int, default=60)
    parser.add_argument("--gap-s", type=float, default=1.7)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--model", type=pathlib.Path, help="checkpoint (default: shipped)")
    parser.add_argument("--out", type=pathlib.Path, default=RESULTS_DIR / "word_end_latency")
    parser.add_argument("--plot-from", type=pathlib.Path,
                        help="only draw the timeline from this report (same clips and seed)")
    args = parser.parse_args()
    if args.clips < 1 or not 0.5 <= args.gap_s <= 10.0:
        parser.error("--clips must be positive and --gap-s within 0.5..10")
    configs = args.config or [Config(100.0, 250.0), Config(100.0, 250.0, 160.0),
                              Config(20.0, 250.0), Config(20.0, 250.0, 160.0)]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("ROS_DOMAIN_ID", str(random.randint(101, 200)))
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    real = heldout_sets(default_recipe())[0]
    vocabulary = set(real.vocabulary.words)
    rows = pick_clips(real.words, vocabulary, args.clips, args.seed)
    words = [real.words[i] for i in rows]
    audio, spans = build_stream([real.waveforms[i] for i in rows], args.gap_s, args.seed)
    timeline_path = args.out.with_name(args.out.name + "_timeline.png")
    if args.plot_from:  # the timeline again from a report, its stream rebuilt
        report = json.loads(args.plot_from.read_text())
        report["timeline_word"] = plot_timeline(report["runs"], audio, spans, timeline_path)
        report["timeline_file"] = timeline_path.name
        args.out.with_suffix(".md").write_text(markdown(report))
        print(markdown(report))
        return 0
    runs = []
    for config in configs:
        print(f"[word_end_latency] {config.name}: {audio.size / RATE_HZ:.0f} s of audio",
              flush=True)
        runs.append(score_config(config, run_config(config, audio, args.model), spans, words,
                                 vocabulary))
    for run in runs:  # the same clip decided otherwise than by the first config
        run["decisions_differ_from_first"] = sum(
            (a["event"] or {}).get("nearest") != (b["event"] or {}).get("nearest")
            or a["verdict"] != b["verdict"]
            for a, b in zip(runs[0]["per_clip"], run["per_clip"], strict=True))
    timeline = plot_timeline(runs, audio, spans, timeline_path)
    report = {"clips": len(rows), "moving": sum(w in MOVING for w in words),
              "gap_s": args.gap_s, "seed": args.seed,
              "model": str(args.model) if args.model else "shipped default",
              "timeline_word": timeline, "timeline_file": timeline_path.name, "runs": runs,
              "machine": machine_notes()}
    write_json(args.out.with_suffix(".json"), report)
    args.out.with_suffix(".md").write_text(markdown(report))
    print(markdown(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
