"""hand_driver needs hand_sim only for ``i2c_bus: emulated`` (package.xml says why).

The driver on a real hand (the sim or the real-i2c backend) must not load the simulator:
the import is lazy, and this checks it in a fresh interpreter.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

PROBE = """
import json, sys
import rclpy
from rclpy.parameter import Parameter
from hand_driver.hand_driver_node import HandDriverNode
rclpy.init()
overrides = [Parameter(k, value=v) for k, v in json.loads(sys.argv[1]).items()]
node = HandDriverNode(parameter_overrides=overrides)
print(json.dumps(sorted(sys.modules)))
node.destroy_node()
rclpy.shutdown()
"""


@pytest.mark.parametrize("overrides, loads_sim", [
    ({}, False),
    ({"backend": "i2c", "i2c_bus": "emulated"}, True),
])
def test_the_simulator_is_loaded_only_for_the_emulated_bus(overrides, loads_sim):
    pytest.importorskip("rclpy")
    env = dict(os.environ)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    done = subprocess.run([sys.executable, "-c", PROBE, json.dumps(overrides)], env=env,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    modules = json.loads(done.stdout.strip().splitlines()[-1])
    assert "hand_driver.pid" in modules
    assert ("hand_sim" in modules) is loads_sim
