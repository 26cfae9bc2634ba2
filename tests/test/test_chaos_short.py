"""The chaos soak's short version (issue 40): one fault of each kind, every check.

Runs ``bench/chaos_soak.py``'s code with its short schedule (seeded): SIGKILL of
traj_cnn and of hand_sim, SIGTERM of audio_capture and traj_cnn, SIGSTOP of traj_cnn for 1-5 s, a
burst of malformed and oversized AudioChunks, a foreign /hand/trajectory publisher, and
a CPU burner window, each followed by a spoken command that must act. About 60-90 s of
faults after the graph is up (2-3 min in all on a busy 2-core machine).

Robust on a loaded machine: every wait is for a condition with a generous deadline,
nothing counts events in a fixed window, and each documented time to a safe state gets
``LOAD_SLACK_S`` (2 s) on top, because a process there can be descheduled for a second
or more (README, safety rules). States are judged at the nodes' stamps and the waits run
on the graph's clock as the observer sees it, so the observer's own lag under load is
not the graph's; a dead or lagging observer fails as itself (the ``observer`` check,
asserted first), never as a false verdict on the graph. The figures are printed (and the
whole result written to ``$SPEECH_HAND_CHAOS_REPORT`` when set).

SIGTERM goes to audio_capture and traj_cnn (the bench signals every node); the foreign
publisher's gestures are 0.3 s apart, as in the bench. ``clean_sigterm`` is asserted for
the run, not for the launcher's final SIGTERM of the whole graph.
"""

from __future__ import annotations

import importlib.util
import json
import os
import sys
from pathlib import Path

import pytest

pytest.importorskip("rclpy")
from traj_cnn.datasets.synth import missing_engine_binaries  # noqa: E402

pytestmark = pytest.mark.graph

BENCH = Path(__file__).resolve().parents[2] / "bench" / "chaos_soak.py"
SEED = int(os.environ.get("SPEECH_HAND_CHAOS_SEED", "3"))


def load_chaos():
    spec = importlib.util.spec_from_file_location("chaos_soak", BENCH)
    module = importlib.util.module_from_spec(spec)
    sys.modules["chaos_soak"] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def test_short_chaos_schedule_keeps_every_safety_rule(tmp_path, capsys):
    if missing_engine_binaries(["flite"]):
        pytest.skip("flite is not installed; run 'make setup'")
    chaos = load_chaos()
    schedule = chaos.make_schedule(1.5, SEED, short=True)
    assert {f.kind for f in schedule} == set(chaos.KINDS)  # every kind
    assert sorted(f.node for f in schedule if f.kind == "sigterm") == [
        "audio_capture", "traj_cnn"]
    run = chaos.ChaosRun(schedule, None, SEED, tmp_path,
                         model=os.environ.get("SPEECH_HAND_TEST_MODEL", ""),
                         memory_min_span_s=30.0, quiet_s=15.0, say=lambda _s: None)
    result = run.run()
    report = os.environ.get("SPEECH_HAND_CHAOS_REPORT")
    if report:
        Path(report).write_text(json.dumps(result, indent=1, default=str))
    with capsys.disabled():
        print("\nchaos short:", json.dumps(result["figures"]))
    summary = json.dumps({"checks": result["checks"], "faults": result["faults"]},
                         indent=1, default=str)[:20000]
    log_tail = (tmp_path / "launch.log").read_text(errors="replace")[-4000:]
    assert len(result["faults"]) == len(schedule), summary
    for name, check in result["checks"].items():
        if name == "clean_sigterm":  # the final stop of the whole graph is not asserted
            assert not check["during_run"], f"{name} failed:\n{summary}"
            continue
        assert check["ok"], f"{name} failed:\n{summary}\n--- launch log tail ---\n{log_tail}"
