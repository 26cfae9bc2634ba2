"""hand_bringup is launch, config, URDF and the demo; the stand-ins live in speech_hand_cli.

What the hand needs without the toolbox (the launch file and the launch command the
wheels-only install needs in its place, the parameter file, the URDF and its generator,
the demo with its graph session) stays here; the ros2cli-shaped tools (`speech-hand
run|echo|topic|node|param|bag|view|bench`, the dispatcher and the web page) live in
speech_hand_cli. The dependency runs one way: nothing here imports speech_hand_cli, and
only speech_hand_cli defines the `speech-hand` console script.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

SRC = Path(__file__).resolve().parents[2]
BRINGUP = SRC / "hand_bringup"
CLI = SRC / "speech_hand_cli"

# The modules of each package, by the rule above. A new module is placed on purpose.
BRINGUP_MODULES = {
    "__init__", "demo_audio", "demo_command", "graph_monitor", "graph_params",
    "graph_session", "hand_model", "launch_command", "launcher",
}
CLI_MODULES = {
    "__init__", "bag_command", "bag_io", "bench_command", "cli", "echo_command", "graph_cli",
    "message_yaml", "node_command", "param_command", "qos_options", "run_command",
    "topic_command", "view_capabilities", "view_command", "view_web",
}


def modules(package: Path) -> set[str]:
    return {p.stem for p in (package / package.name).glob("*.py")}


def imported_packages(path: Path) -> set[str]:
    """The first name of every absolute import in a file, anywhere in it."""
    nodes = list(ast.walk(ast.parse(path.read_text(), str(path))))
    names = [n.module for n in nodes
             if isinstance(n, ast.ImportFrom) and n.level == 0 and n.module]
    names += [a.name for n in nodes if isinstance(n, ast.Import) for a in n.names]
    return {name.split(".")[0] for name in names}


def test_hand_bringup_is_launch_config_urdf_and_the_demo():
    assert modules(BRINGUP) == BRINGUP_MODULES
    assert sorted(p.name for p in BRINGUP.iterdir() if p.is_dir() and p.name != "__pycache__"
                  ) == ["config", "hand_bringup", "launch", "resource", "test", "urdf"]


def test_the_ros2cli_stand_ins_live_in_speech_hand_cli():
    assert modules(CLI) == CLI_MODULES
    assert (CLI / "web" / "index.html").is_file()  # the page `speech-hand view` serves


def test_nothing_in_hand_bringup_reaches_into_speech_hand_cli():
    """Imports and `python -m speech_hand_cli...` alike: the toolbox is optional."""
    broken = []
    shipped = [*(BRINGUP / "hand_bringup").glob("*.py"), *(BRINGUP / "launch").glob("*.py")]
    for path in sorted(shipped):
        text = path.read_text()
        if "speech_hand_cli" in imported_packages(path) or re.search(
                r"speech_hand_cli\.\w", text):
            broken.append(str(path.relative_to(SRC)))
    assert not broken, f"hand_bringup may not depend on speech_hand_cli: {broken}"
    assert "<exec_depend>speech_hand_cli</exec_depend>" not in (
        BRINGUP / "package.xml").read_text()


def test_only_speech_hand_cli_defines_the_speech_hand_command():
    definers = [p.parent.name for p in sorted(SRC.glob("*/setup.py"))
                if re.search(r"['\"]speech-hand\s*=", p.read_text())]
    assert definers == ["speech_hand_cli"]
    assert "speech_hand_cli.cli:main" in (CLI / "setup.py").read_text()


def test_the_checker_sees_a_forbidden_import(tmp_path):
    module = tmp_path / "bad.py"
    module.write_text("def f():\n    from speech_hand_cli.bag_io import reindex\n")
    assert "speech_hand_cli" in imported_packages(module)
