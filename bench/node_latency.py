"""End-to-end latency inside traj_cnn_node, as the node itself measures it, over DDS.

    source env.sh && python bench/node_latency.py [--windows 1000] [--model CKPT]

Starts ``python -m traj_cnn.traj_cnn_node`` in continuous mode (a decision every
``--hop-ms``), publishes held-out real clips back to back as hand_msgs/AudioChunk of
``--chunk-ms`` in real time (stamped like audio_capture: the wall-clock capture time of
the chunk's first sample), and collects every hand_msgs/UtteranceEvent on
/traj_cnn/utterance (``latency_ms``: last audio sample of the window -> trajectory
published; ``inference_ms``: features + network) until ``--windows`` decisions, then
reads the node's own /diagnostics percentiles (``latency_ms.p50/p95``, over its last
1000 decisions). ``--mode utterance`` instead separates the clips by quiet gaps, one
decision per detected utterance (slower: ~1.8 s a decision). Writes
bench/results/node_latency.json and .md. Not part of the test suite.
"""

from __future__ import annotations

import argparse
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
    fmt,
    heldout_sets,
    machine_notes,
    start_traj_cnn,
    write_json,
)
from node_common.testing import stop_node

RATE_HZ = 16000


def main() -> int:
    """Run the node, feed it, collect its numbers."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--windows", type=int, default=1000, help="decisions to collect")
    parser.add_argument("--mode", choices=("continuous", "utterance"), default="continuous")
    parser.add_argument("--hop-ms", type=float, default=100.0)
    parser.add_argument("--chunk-ms", type=float, default=100.0)
    parser.add_argument("--model", type=pathlib.Path, help="checkpoint (default: shipped)")
    parser.add_argument("--timeout-s", type=float, default=900.0)
    parser.add_argument("--out", type=pathlib.Path, default=RESULTS_DIR / "node_latency")
    args = parser.parse_args()
    os.environ.setdefault("ROS_DOMAIN_ID", str(random.randint(101, 200)))
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from hand_msgs.msg import AudioChunk, UtteranceEvent
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    real = heldout_sets(default_recipe())[0]
    rng = np.random.default_rng(0)
    quiet_gap = int(0.8 * RATE_HZ)
    pieces = []
    for row in rng.permutation(len(real.clips)):
        pieces.append(np.clip(np.rint(real.waveforms[row]), -32768, 32767).astype(np.int16))
        if args.mode == "utterance":
            pieces.append(np.clip(np.rint(rng.normal(0, 3, quiet_gap)), -32768, 32767)
                          .astype(np.int16))
    audio = np.concatenate(pieces)

    node_log = RUNS_DIR / "node_latency_node.log"
    process = start_traj_cnn({"mode": args.mode, "hop_ms": args.hop_ms,
                              "diagnostics_period_s": 0.5, "num_threads": 1},
                             args.model, node_log)
    rclpy.init()
    node = rclpy.create_node("node_latency_bench")
    events: list[Any] = []
    diagnostics: dict[str, str] = {}

    def on_diagnostics(message: DiagnosticArray) -> None:
        for status in message.status:
            if status.name == "traj_cnn":
                diagnostics.clear()
                diagnostics.update({kv.key: kv.value for kv in status.values})

    publisher = node.create_publisher(AudioChunk, "/audio/chunks",
                                      QoSProfile(depth=50,
                                                 reliability=ReliabilityPolicy.RELIABLE))
    node.create_subscription(UtteranceEvent, "/traj_cnn/utterance", events.append, 1000)
    node.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, 10)
    chunk = int(RATE_HZ * args.chunk_ms / 1000)
    started = time.monotonic()
    sent_chunks = 0
    try:
        while publisher.get_subscription_count() < 1:
            rclpy.spin_once(node, timeout_sec=0.1)
            if process.poll() is not None or time.monotonic() - started > 120:
                raise SystemExit(f"traj_cnn_node did not come up; see {node_log}")
        rclpy.spin_once(node, timeout_sec=0.5)
        feed_started = time.monotonic()
        position = 0
        while len(events) < args.windows and time.monotonic() - started < args.timeout_s:
            samples = audio[position:position + chunk]
            if samples.size < chunk:
                position, samples = 0, audio[:chunk]
            position += chunk
            message = AudioChunk()
            capture_ns = time.time_ns() - int(args.chunk_ms * 1e6)
            message.header.stamp.sec = capture_ns // 1_000_000_000
            message.header.stamp.nanosec = capture_ns % 1_000_000_000
            message.seq = sent_chunks
            message.sample_rate = RATE_HZ
            message.channels = 1
            message.samples = samples
            publisher.publish(message)
            sent_chunks += 1
            deadline = feed_started + sent_chunks * args.chunk_ms / 1000
            while time.monotonic() < deadline:
                rclpy.spin_once(node, timeout_sec=max(0.0, deadline - time.monotonic()))
        end = time.monotonic() + 1.5  # the last diagnostics
        while time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.05)
    finally:
        node.destroy_node()
        rclpy.shutdown()
        stop_node(process)

    latency = np.array([event.latency_ms for event in events], dtype=np.float64)
    inference = np.array([event.inference_ms for event in events], dtype=np.float64)

    def summary(values: np.ndarray) -> dict[str, float] | None:
        if not values.size:
            return None
        return {"p50_ms": float(np.percentile(values, 50)),
                "p95_ms": float(np.percentile(values, 95)),
                "p99_ms": float(np.percentile(values, 99)),
                "max_ms": float(values.max()), "n": int(values.size)}

    report = {
        "mode": args.mode, "hop_ms": args.hop_ms, "chunk_ms": args.chunk_ms,
        "model": str(args.model) if args.model else "shipped default",
        "windows_requested": args.windows, "decisions_received": len(events),
        "chunks_sent": sent_chunks, "seconds_fed": sent_chunks * args.chunk_ms / 1000,
        "latency_from_events": summary(latency), "inference_from_events": summary(inference),
        "node_diagnostics": {k: v for k, v in diagnostics.items()
                             if k.startswith(("latency_ms", "inference_ms", "decisions",
                                              "seq_gaps", "chunks"))},
        "machine": machine_notes(),
    }
    write_json(args.out.with_suffix(".json"), report)
    args.out.with_suffix(".md").write_text(markdown(report))
    print(markdown(report))
    return 0 if len(events) >= args.windows else 1


def markdown(report: dict[str, Any]) -> str:
    """The node's figures as a table."""
    lines = ["# traj_cnn_node end-to-end latency", "",
             f"Mode {report['mode']}, hop {report['hop_ms']:g} ms, {report['chunk_ms']:g} ms "
             f"chunks in real time for {report['seconds_fed']:.0f} s; model "
             f"{report['model']}; {report['decisions_received']} decisions "
             f"(asked for {report['windows_requested']}); load average "
             f"{report['machine']['load_average_1_5_15']} at the end.", "",
             "| figure | n | p50 | p95 | p99 | max |", "|---|---:|---:|---:|---:|---:|"]
    for key, label in (("latency_from_events", "UtteranceEvent.latency_ms"),
                       ("inference_from_events", "UtteranceEvent.inference_ms")):
        value = report[key]
        if value:
            lines.append(f"| {label} | {value['n']} | {fmt(value['p50_ms'], 2)} | "
                         f"{fmt(value['p95_ms'], 2)} | {fmt(value['p99_ms'], 2)} | "
                         f"{fmt(value['max_ms'], 2)} |")
    diag = report["node_diagnostics"]
    if diag:
        lines += ["", "/diagnostics (the node's own, over its last "
                      f"{diag.get('latency_ms.n', '?')} decisions): latency p50 "
                      f"{diag.get('latency_ms.p50')} ms, p95 {diag.get('latency_ms.p95')} ms; "
                      f"inference p50 {diag.get('inference_ms.p50')} ms, p95 "
                      f"{diag.get('inference_ms.p95')} ms; seq gaps {diag.get('seq_gaps')}."]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
