"""traj_cnn_node's start-up time and resident memory, started as `ros2 run` starts it.

    source env.sh && python bench/node_startup.py [--runs 5] [--home DIR --name STEM]

Each run executes the installed entry point (``install/traj_cnn/lib/traj_cnn/
traj_cnn_node``, what ``ros2 run traj_cnn traj_cnn_node`` runs) with default parameters,
and times from the spawn to the node's last start-up log line (the model line, written
once the model, the front end, the publishers and the subscription exist). It then reads
the process's VmRSS and VmHWM from /proc, waits --settle-s for the idle footprint, stops
it with Ctrl-C (SIGINT) and checks the exit status. HOME is an empty folder unless
--home is given, so no voice profile is found and the speaker gate is off. Writes
bench/results/node_startup.json and .md. Not part of the test suite.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time

from benchmark_inputs import REPO, RESULTS_DIR, machine_notes, write_json

ENTRY_POINT = REPO / "install" / "traj_cnn" / "lib" / "traj_cnn" / "traj_cnn_node"
READY_TEXT = "words:"  # the node's model line, the last thing its constructor logs


def memory_kib(pid: int) -> dict[str, int]:
    """VmRSS (now) and VmHWM (peak) of a live process, in KiB."""
    fields = {}
    for line in pathlib.Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            fields[key] = int(value.split()[0])
    return fields


def one_run(home: str, settle_s: float, timeout_s: float) -> dict[str, float]:
    """Start the node, wait for its model line, measure, stop it with SIGINT."""
    env = dict(os.environ, HOME=home, PYTHONUNBUFFERED="1")
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    ready = threading.Event()
    lines: list[str] = []
    t0 = time.perf_counter()
    proc = subprocess.Popen([str(ENTRY_POINT)], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)

    def read() -> None:
        for line in proc.stdout:
            lines.append(line)
            if READY_TEXT in line:
                ready.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        if not ready.wait(timeout_s):
            raise RuntimeError("no model line within the timeout:\n" + "".join(lines[-20:]))
        startup_s = time.perf_counter() - t0
        at_ready = memory_kib(proc.pid)
        time.sleep(settle_s)
        settled = memory_kib(proc.pid)
    finally:
        proc.send_signal(signal.SIGINT)
        code = proc.wait(timeout=30)
        reader.join(timeout=5)
    if code != 0:
        raise RuntimeError(f"the node exited {code} on SIGINT:\n" + "".join(lines[-20:]))
    return {"startup_s": startup_s, "rss_at_ready_mib": at_ready["VmRSS"] / 1024,
            "rss_settled_mib": settled["VmRSS"] / 1024, "peak_rss_mib": settled["VmHWM"] / 1024}


BASELINES = {"import torch": "import torch", "import rclpy, numpy": "import rclpy, numpy"}
PEAK_PROBE = ("import pathlib; print(next(l.split()[1] for l in pathlib.Path("
              "'/proc/self/status').read_text().splitlines() if l.startswith('VmHWM')))")


def baseline(statement: str) -> dict[str, float]:
    """Wall time and peak memory of a bare interpreter running one import statement."""
    t0 = time.perf_counter()
    done = subprocess.run([sys.executable, "-c", f"{statement}; {PEAK_PROBE}"],
                          capture_output=True, text=True, check=True)
    return {"seconds": time.perf_counter() - t0, "peak_rss_mib": int(done.stdout) / 1024}


def main() -> None:
    """Run the node --runs times, write the JSON and the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--settle-s", type=float, default=3.0)
    parser.add_argument("--timeout-s", type=float, default=120.0)
    parser.add_argument("--home", default=None, help="HOME for the node (default: empty); "
                        "one with a voice profile starts the speaker gate")
    parser.add_argument("--name", default="node_startup",
                        help="results file stem in bench/results (default node_startup)")
    args = parser.parse_args()
    if not ENTRY_POINT.exists():
        raise SystemExit(f"{ENTRY_POINT} missing: build first (make setup)")
    with tempfile.TemporaryDirectory() as empty_home:
        home = args.home or empty_home
        runs = [one_run(home, args.settle_s, args.timeout_s) for _ in range(args.runs)]
    summary = {key: {"median": statistics.median(r[key] for r in runs),
                     "min": min(r[key] for r in runs), "max": max(r[key] for r in runs)}
               for key in runs[0]}
    baselines = {label: [baseline(code) for _ in range(3)]
                 for label, code in BASELINES.items()}
    gate = f"auto, HOME={args.home}" if args.home else "auto, no profile (off)"
    result = {"runs": runs, "summary": summary, "baselines": baselines, "speaker_gate": gate,
              "machine": machine_notes()}
    write_json(RESULTS_DIR / f"{args.name}.json", result)
    rows = ["| measure | median | min | max |", "| --- | ---: | ---: | ---: |"]
    for key, label in (("startup_s", "start-up to model line (s)"),
                       ("rss_at_ready_mib", "resident memory at ready (MiB)"),
                       ("rss_settled_mib", f"resident memory {args.settle_s:g} s later (MiB)"),
                       ("peak_rss_mib", "peak resident memory (MiB)")):
        s = summary[key]
        rows.append(f"| {label} | {s['median']:.2f} | {s['min']:.2f} | {s['max']:.2f} |")
    for label, measured in baselines.items():
        seconds = sorted(m["seconds"] for m in measured)
        rows.append(f"| `{label}` alone: time (s) / peak memory (MiB) | {seconds[1]:.2f} / "
                    f"{statistics.median(m['peak_rss_mib'] for m in measured):.0f} | "
                    f"{seconds[0]:.2f} | {seconds[-1]:.2f} |")
    load = result["machine"]["load_average_1_5_15"]
    text = ("# traj_cnn_node start-up (`python bench/node_startup.py`)\n\n"
            f"{args.runs} runs of the installed entry point, default parameters, speaker gate "
            f"{result['speaker_gate']}; load average {load[0]:.1f} at the end.\n\n"
            + "\n".join(rows) + "\n")
    (RESULTS_DIR / f"{args.name}.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
