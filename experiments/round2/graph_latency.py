"""Speech end -> trajectory through the running graph, for one or more checkpoints.

Runs `speech-hand demo` (file source, the demo voice) on the demo's nine words said three
times, once per ``--model``, one after the other on the same machine, and reads the
latencies its table prints: speech end -> trajectory published, and the node's own share
(last audio sample -> trajectory). Run it on a quiet machine, after `source env.sh`.

    python experiments/round2/graph_latency.py --model A.pt --model B.pt --out R.json
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile

import numpy as np

WORDS = "one,five,two,off,banana,three,zero,on,four"
DECISIONS = ("command", "uncertain_relaxed", "uncertain_ignored", "relaxed")


def parse_table(text: str) -> list[dict]:
    """The demo's per-word rows: word, heard as, decision, and the two latencies (ms)."""
    rows = []
    for line in text.splitlines():
        parts = line.split()
        if len(parts) >= 5 and parts[2] in DECISIONS:
            try:
                end_ms, node_ms = float(parts[-3]), float(parts[-2])
            except ValueError:
                continue  # a row without a trajectory prints no latency
            rows.append({"word": parts[0], "heard": parts[1], "decision": parts[2],
                         "speech_end_to_trajectory_ms": end_ms, "node_ms": node_ms})
    return rows


def summarise(rows: list[dict]) -> dict:
    """p50 / p95 of both latencies over the rows."""
    out = {"utterances": len(rows)}
    for key in ("speech_end_to_trajectory_ms", "node_ms"):
        values = np.array([r[key] for r in rows])
        out[key] = {"p50": float(np.percentile(values, 50)),
                    "p95": float(np.percentile(values, 95))} if values.size else None
    return out


def main() -> int:
    """Run the demo per model; print and write the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", action="append", required=True, type=pathlib.Path)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=pathlib.Path, required=True)
    args = parser.parse_args()
    words = ",".join([WORDS] * args.repeats)
    results = []
    for model in args.model:
        with tempfile.TemporaryDirectory() as out_dir:
            done = subprocess.run(
                ["speech-hand", "demo", "--words", words, "--model", str(model), "--out",
                 out_dir, "--quiet"], capture_output=True, text=True, timeout=900,
                check=False)
        if done.returncode != 0:
            print(done.stdout + done.stderr, file=sys.stderr)
            return 1
        rows = parse_table(done.stdout)
        results.append({"model": str(model), **summarise(rows), "rows": rows,
                        "load_average_after": os.getloadavg()})
        print(json.dumps({k: v for k, v in results[-1].items() if k != "rows"}))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"words": words, "runs": results}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
