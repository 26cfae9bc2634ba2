"""The package layout is the architecture: what runs on the hand imports nothing else.

Three checks. The static one reads every module's imports (AST, no execution) and holds
each subpackage to the rule its ``__init__`` docstring and the package README state.
The second holds every package in ``src/`` apart from ``bench/`` and ``experiments/``,
which are not installed: nothing there may be imported by the product. The dynamic one
constructs the node in a fresh interpreter and looks at ``sys.modules``: a lazy import in
a function body, which the static check cannot see, shows up there.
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
    "traj_cnn_node": {"errors", "runtime", "speaker"},
    "errors": set(),
}

# What the node must never pull in: workstation code and the libraries only it uses
# (tqdm is not here: ``import torch`` loads it, through torch.hub; onnxruntime is not
# either: the default model's word network runs through it on the hand).
NOT_ON_THE_HAND = ("traj_cnn.datasets", "traj_cnn.training", "traj_cnn.cli", "peers",
                   "matplotlib", "pocketsphinx", "onnx", "resemblyzer", "openwakeword",
                   "sklearn")

REPO = PACKAGE.parents[2]
SRC = REPO / "src"
# Not installed: benchmarks and method-selection experiments, run from a checkout.
OUTSIDE_THE_PRODUCT = ("bench", "experiments")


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
                      "    import traj_cnn.cli.eval_command\n")
    assert traj_cnn_imports(module) - ALLOWED["runtime"] == {"training", "cli"}


def top_level_imports(path: Path) -> set[str]:
    """The first name of every absolute import in a file, anywhere in it."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add(node.module.split(".")[0])
        elif isinstance(node, ast.Import):
            found.update(a.name.split(".")[0] for a in node.names)
    return found


def path_edits_naming(path: Path, folders: tuple[str, ...]) -> list[int]:
    """Lines where a ``sys.path`` insert/append/extend names one of ``folders``."""
    lines = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                and node.func.attr in ("insert", "append", "extend")
                and ast.unparse(node.func.value) == "sys.path"
                and any(f in ast.unparse(node) for f in folders)):
            lines.append(node.lineno)
    return lines


def outside_module_names() -> set[str]:
    """What a script in bench/ or experiments/ can be imported as: the folders themselves
    and every module or package in them (scripts import their neighbours by bare name)."""
    names = set(OUTSIDE_THE_PRODUCT)
    for folder in OUTSIDE_THE_PRODUCT:
        for path in (REPO / folder).rglob("*.py"):
            if "test" in path.parts or path.stem == "conftest":
                continue
            names.add(path.parent.name if path.stem == "__init__" else path.stem)
    return names - {p.name for p in SRC.iterdir()}


def test_nothing_in_src_imports_bench_or_experiments():
    """Every package in src/, tests included: bench/ and experiments/ are not installed,
    so a product module that reached them would work in a checkout and fail on the hand."""
    outside = outside_module_names()
    assert "peers" in outside and "benchmark_inputs" in outside  # the scan sees them
    broken = []
    for path in sorted(SRC.rglob("*.py")):
        reached = top_level_imports(path) & outside
        edits = path_edits_naming(path, OUTSIDE_THE_PRODUCT)
        if reached or edits:
            broken.append(f"{path.relative_to(REPO)}: imports {sorted(reached)}, "
                          f"sys.path edits on lines {edits}")
    assert not broken, "src/ reaches outside the product:\n" + "\n".join(broken)


def test_the_outside_check_sees_a_bench_import(tmp_path):
    """The checker itself can fail: a lazy import of a peer and a sys.path edit are caught."""
    module = tmp_path / "bad.py"
    module.write_text("import sys\nsys.path.insert(0, 'bench')\n"
                      "def f():\n    from peers.mac_count import total_macs\n")
    assert top_level_imports(module) & outside_module_names() == {"peers"}
    assert path_edits_naming(module, OUTSIDE_THE_PRODUCT) == [2]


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
    # the node resamples with node_common.resample: scipy.signal is 1.5 s of start-up
    assert "scipy.signal" not in modules
