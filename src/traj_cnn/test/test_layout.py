"""The package layout is the architecture: what runs on the hand imports nothing else.

Two checks. The static one reads every module's imports (AST, no execution) and holds
each subpackage to the rule its ``__init__`` docstring and the package README state.
The dynamic one constructs the node in a fresh interpreter and looks at ``sys.modules``:
a lazy import in a function body, which the static check cannot see, shows up there.
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "traj_cnn"

# subpackage -> the traj_cnn subpackages it may import (errors.py is everyone's).
ALLOWED = {
    "runtime": {"errors"},
    "speaker": {"errors", "runtime"},
    "datasets": {"errors", "runtime"},
    "training": {"errors", "runtime", "datasets"},
    "cli": {"errors", "runtime", "speaker", "datasets", "training"},
    "peers": {"errors", "runtime", "datasets", "training"},
    "traj_cnn_node": {"errors", "runtime", "speaker"},
    "errors": set(),
}

# What the node must never pull in: workstation code and the libraries only it uses
# (tqdm is not here: ``import torch`` loads it, through torch.hub; onnxruntime is not
# either: the default model's word network runs through it on the hand).
NOT_ON_THE_HAND = ("traj_cnn.datasets", "traj_cnn.training", "traj_cnn.cli",
                   "traj_cnn.peers", "matplotlib", "pocketsphinx", "onnx",
                   "resemblyzer", "openwakeword", "sklearn")


def traj_cnn_imports(path: Path) -> set[str]:
    """The traj_cnn subpackages (or top-level modules) a file imports, anywhere in it."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        names: list[str] = []
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = ([f"{node.module}.{a.name}" for a in node.names]
                     if node.module == "traj_cnn" else [node.module])
        elif isinstance(node, ast.ImportFrom):
            names = ["traj_cnn.<relative>"]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        for name in names:
            parts = name.split(".")
            if parts[0] == "traj_cnn" and len(parts) > 1:
                found.add(parts[1])
    return found


def unit_of(path: Path) -> str:
    rel = path.relative_to(PACKAGE)
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def test_every_module_belongs_to_a_known_unit():
    units = {unit_of(p) for p in PACKAGE.rglob("*.py")} - {"__init__"}
    assert units == set(ALLOWED), (
        f"modules outside the documented layout: {sorted(units - set(ALLOWED))}; "
        f"documented units with no module: {sorted(set(ALLOWED) - units)}")


def test_each_subpackage_imports_only_what_it_may():
    broken = []
    for path in sorted(PACKAGE.rglob("*.py")):
        unit = unit_of(path)
        if unit == "__init__":
            continue
        extra = traj_cnn_imports(path) - ALLOWED[unit] - {unit}
        if extra:
            broken.append(f"{path.relative_to(PACKAGE)} imports {sorted(extra)}")
    assert not broken, "layering broken (see src/traj_cnn/README.md):\n" + "\n".join(broken)


def test_the_static_check_sees_a_forbidden_import(tmp_path):
    """The checker itself can fail: a runtime module importing training is caught."""
    module = tmp_path / "bad.py"
    module.write_text("def f():\n    from traj_cnn.training import metrics\n"
                      "    import traj_cnn.peers.sphinx_recognizer\n")
    assert traj_cnn_imports(module) - ALLOWED["runtime"] == {"training", "peers"}


PROBE = """
import json, sys
import rclpy
from traj_cnn.traj_cnn_node import TrajCnnNode
rclpy.init()
node = TrajCnnNode()
print(json.dumps(sorted(sys.modules)))
node.destroy_node()
rclpy.shutdown()
"""


def test_the_constructed_node_has_loaded_only_the_runtime_path(tmp_path):
    """Default parameters, no voice profile (HOME is empty): model loaded, gate off."""
    pytest.importorskip("rclpy")
    env = dict(os.environ, HOME=str(tmp_path))
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    done = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    modules = json.loads(done.stdout.strip().splitlines()[-1])
    assert "traj_cnn.runtime.inference" in modules and "torch" in modules
    assert "onnxruntime" in modules  # the default model reads the word network
    loaded = [m for m in modules if any(m == bad or m.startswith(bad + ".")
                                        for bad in NOT_ON_THE_HAND)]
    assert not loaded, f"the node imported workstation code: {loaded}"
