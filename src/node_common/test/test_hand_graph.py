"""The graph's contract is written once: finger order, topic names, one node `main`."""

from __future__ import annotations

import ast
from pathlib import Path

from node_common import hand_graph

SRC = Path(__file__).resolve().parents[2]
CONTRACT = SRC / "node_common" / "node_common" / "hand_graph.py"
TOPICS = {value for name, value in vars(hand_graph).items() if name.endswith("_TOPIC")}


def product_modules() -> list[Path]:
    """Every installed module of every package (not tests, not setup.py)."""
    return [path for path in sorted(SRC.glob("*/**/*.py"))
            if "test" not in path.relative_to(SRC).parts[1:-1]
            and not path.name.startswith("test_") and path.name != "setup.py"]


def docstrings(tree: ast.AST) -> set[int]:
    """ids of the string constants that are docstrings (prose may name a topic)."""
    found = set()
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if isinstance(body, list) and body and isinstance(body[0], ast.Expr) and isinstance(
                body[0].value, ast.Constant):
            found.add(id(body[0].value))
    return found


def test_the_scan_sees_the_nodes_and_the_contract():
    names = {path.name for path in product_modules()}
    assert {"hand_graph.py", "traj_cnn_node.py", "hand_driver_node.py", "hand_sim_node.py",
            "audio_capture_node.py", "graph_monitor.py"} <= names
    assert hand_graph.FINGER_NAMES == ("thumb", "index", "middle", "ring", "pinky")
    assert len(TOPICS) == 7 and all(topic.startswith("/") for topic in TOPICS)


def test_no_module_but_the_contract_spells_the_finger_order_or_a_topic_name():
    spelled = []
    for path in product_modules():
        if path == CONTRACT:
            continue
        tree = ast.parse(path.read_text(), str(path))
        skip = docstrings(tree)
        for node in ast.walk(tree):
            if isinstance(node, ast.Tuple | ast.List) and [
                    getattr(e, "value", None) for e in node.elts] == list(hand_graph.FINGER_NAMES):
                spelled.append(f"{path.relative_to(SRC)}:{node.lineno} finger order")
            if (isinstance(node, ast.Constant) and node.value in TOPICS
                    and id(node) not in skip):
                spelled.append(f"{path.relative_to(SRC)}:{node.lineno} {node.value}")
    assert not spelled, "use node_common.hand_graph instead:\n" + "\n".join(spelled)


def test_every_node_main_is_run_node():
    nodes = [path for path in product_modules() if path.name.endswith("_node.py")]
    assert len(nodes) == 4
    for path in nodes:
        tree = ast.parse(path.read_text(), str(path))
        (main,) = [n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "main"]
        calls = {c.func.id for c in ast.walk(main)
                 if isinstance(c, ast.Call) and isinstance(c.func, ast.Name)}
        assert "run_node" in calls, f"{path.name}: main() must go through run_node"
        assert len(main.body) <= 8, f"{path.name}: main() is {len(main.body)} statements"
