"""Spurious safe-state entries of hand_driver with every core saturated (issue 15, finding 7).

Runs hand_sim and hand_driver (sim backend, defaults: 100 Hz, 0.2 s measurement timeout)
next to ``--burners`` busy-loop processes (default: one per core), commands a gesture
change every 2 s, and counts how often the driver enters its safe state although
hand_sim never stopped: each ``safe_state`` False -> True edge on /hand/controller_state
after control first became active, with how long each episode lasted. The driver's own
``safe_state_entries`` and (after the change) ``late_cycles`` counters from /diagnostics
are recorded too.

``--driver-script`` runs another version of the node file (for the "before" figure:
``git show d6617ac:src/hand_driver/hand_driver/hand_driver_node.py > /tmp/before.py``),
with everything else from this workspace.

    source env.sh
    python bench/safe_state_under_load.py --label after --duration-s 600
    python bench/safe_state_under_load.py --label before --driver-script /tmp/before.py

Results are merged by label into bench/results/safe_state_under_load.json.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from hand_msgs.msg import FingerControllerState
from node_common.testing import stop_node
from rclpy.duration import Duration
from rclpy.qos import LivelinessPolicy, QoSProfile
from std_msgs.msg import Float32MultiArray

ROOT = Path(__file__).resolve().parents[1]
# What traj_cnn offers: accepted by the driver before (lease required) and after.
TRAJ_QOS = QoSProfile(depth=10, liveliness=LivelinessPolicy.AUTOMATIC,
                      liveliness_lease_duration=Duration(seconds=1.0))


def spawn(argv: list[str]) -> subprocess.Popen:
    """A process in its own group, output discarded (the bench reads topics)."""
    return subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)


def main() -> None:
    """Run one labelled measurement and merge it into the results file."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--label", required=True)
    ap.add_argument("--duration-s", type=float, default=600.0)
    ap.add_argument("--burners", type=int, default=os.cpu_count() or 2)
    ap.add_argument("--driver-script", default="", help="node file to run instead of the "
                    "installed hand_driver_node")
    ap.add_argument("--out", default=str(ROOT / "bench/results/safe_state_under_load.json"))
    args = ap.parse_args()

    driver_argv = [sys.executable, args.driver_script] if args.driver_script else \
        [sys.executable, "-m", "hand_driver.hand_driver_node"]
    sim = spawn([sys.executable, "-m", "hand_sim.hand_sim_node", "--ros-args",
                 "-p", "adc_bits:=0"])
    driver = spawn(driver_argv + ["--ros-args"])
    burners: list[subprocess.Popen] = []
    rclpy.init()
    node = rclpy.create_node("safe_state_bench")
    pub = node.create_publisher(Float32MultiArray, "/hand/trajectory", TRAJ_QOS)
    state = {"active_seen": False, "safe": False, "since": 0.0}
    episodes: list[float] = []
    diag: dict[str, str] = {}

    def on_state(msg: FingerControllerState) -> None:
        now = time.monotonic()
        if not msg.safe_state:
            if state["safe"] and state["active_seen"] and state.get("counting"):
                episodes.append((now - state["since"]) * 1000.0)
            state["active_seen"] = True
            state["safe"] = False
        elif not state["safe"]:
            state["safe"], state["since"] = True, now

    def on_diag(msg: DiagnosticArray) -> None:
        for s in msg.status:
            if s.name == "hand_driver":
                diag.clear()
                diag.update({kv.key: kv.value for kv in s.values})

    node.create_subscription(FingerControllerState, "/hand/controller_state", on_state, 50)
    node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 10)
    try:
        deadline = time.monotonic() + 60
        while not state["active_seen"] and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
        if not state["active_seen"]:
            raise SystemExit("the driver never became active")
        burners = [spawn([sys.executable, "-c", "while True: pass"])
                   for _ in range(args.burners)]
        time.sleep(1.0)
        entries_at_start = int(diag.get("safe_state_entries", "0"))
        state["counting"] = True
        start = time.monotonic()
        next_switch, closed = start, False
        load = []
        while time.monotonic() - start < args.duration_s:
            if time.monotonic() >= next_switch:
                closed = not closed
                pub.publish(Float32MultiArray(data=[1.0 if closed else 0.0] * 5))
                next_switch += 2.0
                load.append(os.getloadavg()[0])
            rclpy.spin_once(node, timeout_sec=0.05)
        if state["safe"]:  # an episode still open at the end
            episodes.append((time.monotonic() - state["since"]) * 1000.0)
        elapsed = time.monotonic() - start
    finally:
        for proc in burners:
            stop_node(proc)
        final_diag = dict(diag)
        stop_node(driver)
        stop_node(sim)
        node.destroy_node()
        rclpy.try_shutdown()

    result = {
        "label": args.label,
        "driver": args.driver_script or "installed hand_driver_node",
        "duration_s": round(elapsed, 1),
        "burners": args.burners,
        "cpu_count": os.cpu_count(),
        "loadavg_1min_mean": round(sum(load) / max(1, len(load)), 2),
        "spurious_safe_state_entries": len(episodes),
        "per_10_min": round(len(episodes) * 600.0 / elapsed, 2),
        "episode_ms": [round(e, 1) for e in episodes],
        "driver_safe_state_entries": int(final_diag.get("safe_state_entries", "0"))
        - entries_at_start,
        "driver_late_cycles_deferred": final_diag.get("late_cycles"),
        "driver_cycles": final_diag.get("cycles"),
        "command": " ".join(["python", "bench/safe_state_under_load.py", *sys.argv[1:]]),
    }
    out = Path(args.out)
    merged = json.loads(out.read_text()) if out.exists() else {}
    merged[args.label] = result
    out.write_text(json.dumps(merged, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
