"""The process launcher: prefixes output, stops everything, reports a failed node."""

from __future__ import annotations

import importlib.util
import io
import sys
import time
from pathlib import Path

import pytest
import yaml
from hand_bringup.graph_params import (
    ParamsError,
    default_params_file,
    load_params,
    merged_params_file,
    parse_override,
)
from hand_bringup.launch_command import graph_nodes, overrides_from_args
from hand_bringup.launcher import Launcher, LaunchError, NodeSpec

from hand_bringup import launcher as launcher_module

LAUNCH_FILE = Path(__file__).resolve().parents[1] / "launch" / "speech_hand.launch.py"


@pytest.fixture
def fake_nodes(monkeypatch, tmp_path):
    """NodeSpecs whose 'executables' are small Python scripts."""
    scripts = {
        "talker": "import time\nprint('hello', flush=True)\nwhile True: time.sleep(0.05)\n",
        "crasher": "import time, sys\ntime.sleep(0.5)\nprint('dying', flush=True)\nsys.exit(3)\n",
    }
    paths = {}
    for name, code in scripts.items():
        path = tmp_path / name
        path.write_text(f"#!{sys.executable}\n{code}")
        path.chmod(0o755)
        paths[name] = path
    monkeypatch.setattr(launcher_module, "node_command",
                        lambda spec, params: [str(paths[spec.executable])])
    return paths


def test_output_is_prefixed_and_stop_ends_every_node(fake_nodes):
    out = io.StringIO()
    la = Launcher([NodeSpec("a", "p", "talker"), NodeSpec("b", "p", "talker")], out=out)
    la.start()
    t0 = time.monotonic()
    status = la.supervise(until=lambda: time.monotonic() - t0 > 1.0)
    assert status == 0
    assert "[a] hello" in out.getvalue() and "[b] hello" in out.getvalue()
    assert all(c.proc.poll() is not None for c in la.children)


def test_a_dying_node_stops_the_graph_with_a_failure_status(fake_nodes):
    out = io.StringIO()
    la = Launcher([NodeSpec("ok", "p", "talker"), NodeSpec("bad", "p", "crasher")], out=out)
    la.start()
    assert la.supervise() == 1
    assert la.failed == ["bad"]
    assert "bad exited with status 3" in out.getvalue()
    assert all(c.proc.poll() is not None for c in la.children)


def test_restart_policy_restarts_a_dying_node_a_bounded_number_of_times(fake_nodes):
    out = io.StringIO()
    la = Launcher([NodeSpec("bad", "p", "crasher")], on_exit="restart", max_restarts=2, out=out)
    la.start()
    assert la.supervise() == 1
    assert out.getvalue().count("restarting bad") == 2


def test_missing_params_file_and_bad_policy_are_clear_errors(tmp_path):
    with pytest.raises(LaunchError, match="not found"):
        Launcher([], params_file=tmp_path / "nope.yaml")
    with pytest.raises(LaunchError, match="on_exit"):
        Launcher([], on_exit="panic")


def test_the_real_graph_resolves_installed_executables_with_one_params_file():
    params = default_params_file()
    data = load_params(params)
    assert {"audio_capture", "traj_cnn", "hand_driver", "hand_sim"} <= set(data)
    argv = launcher_module.node_command(NodeSpec("traj_cnn", "traj_cnn", "traj_cnn_node"), params)
    assert argv[0].endswith("lib/traj_cnn/traj_cnn_node")
    assert argv[1:] == ["--ros-args", "-r", "__node:=traj_cnn", "--params-file", str(params)]
    assert [n.name for n in graph_nodes("i2c")] == ["audio_capture", "traj_cnn", "hand_driver"]


def test_overrides_are_merged_into_one_standard_params_file():
    import argparse

    from hand_bringup.launch_command import add_arguments

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--file", "/x.wav", "--no-realtime",
                              "-p", "traj_cnn.mode:=continuous", "-p", "hand_sim.rate_hz:=100.0"])
    overrides = overrides_from_args(args)
    path = merged_params_file(default_params_file(), overrides)
    data = yaml.safe_load(path.read_text())
    path.unlink()
    assert data["audio_capture"]["ros__parameters"]["source"] == "file"
    assert data["audio_capture"]["ros__parameters"]["file"] == "/x.wav"
    assert data["audio_capture"]["ros__parameters"]["realtime"] is False
    assert data["traj_cnn"]["ros__parameters"]["mode"] == "continuous"
    assert data["hand_sim"]["ros__parameters"]["rate_hz"] == 100.0
    with pytest.raises(ParamsError, match="node.param:=value"):
        parse_override("mode=continuous")
    # A misspelt node would be a params-file section nobody reads: refused.
    typo = parser.parse_args(["-p", "trajcnn.speaker_gate:=disabled"])
    with pytest.raises(ParamsError, match="no node 'trajcnn'.*traj_cnn"):
        overrides_from_args(typo)


@pytest.mark.skipif(importlib.util.find_spec("launch_ros") is None,
                    reason="launch_ros is not installed (it is not on PyPI)")
def test_launch_file_describes_the_same_nodes():
    spec = importlib.util.spec_from_file_location("speech_hand_launch", LAUNCH_FILE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    description = module.generate_launch_description()
    assert len(description.entities) >= 6


def test_launch_file_names_the_same_nodes_as_the_launcher():
    import ast

    tree = ast.parse(LAUNCH_FILE.read_text())
    nodes = []
    for call in ast.walk(tree):
        if isinstance(call, ast.Call) and getattr(call.func, "id", "") == "Node":
            kw = {k.arg: k.value.value for k in call.keywords if isinstance(k.value, ast.Constant)}
            nodes.append((kw["name"], kw["package"], kw["executable"]))
    state_publisher = ("robot_state_publisher",) * 3
    assert state_publisher in nodes  # draws the URDF from /hand/joint_states on full installs
    nodes.remove(state_publisher)
    assert nodes == [(n.name, n.package, n.executable) for n in graph_nodes("sim")]


def test_launch_file_takes_the_same_choices_as_speech_hand_launch():
    import argparse
    import ast

    from hand_bringup.launch_command import add_arguments

    tree = ast.parse(LAUNCH_FILE.read_text())
    choices = next(node.value for node in ast.walk(tree) if isinstance(node, ast.Assign)
                   and getattr(node.targets[0], "id", "") == "CHOICES")
    names = {key.value for key in choices.keys} | {"params"}
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    wanted = {"params", "source", "file", "device", "backend", "model"}
    options = {a.dest for a in parser._actions}
    assert wanted <= options and names == wanted


def test_continue_policy_leaves_the_other_nodes_running(fake_nodes):
    out = io.StringIO()
    la = Launcher([NodeSpec("ok", "p", "talker"), NodeSpec("bad", "p", "crasher")],
                  on_exit="continue", out=out)
    la.start()
    t0 = time.monotonic()
    assert la.supervise(until=lambda: time.monotonic() - t0 > 1.5) == 1
    assert la.failed == ["bad"]
    assert "[ok] hello" in out.getvalue()
    assert out.getvalue().count("bad exited") == 1


def test_then_starts_the_named_nodes_only_once_the_graph_is_ready(fake_nodes):
    """Issue 15, finding 5: the audio source starts by readiness, not by a sleep."""
    out = io.StringIO()
    la = Launcher([NodeSpec("a", "p", "talker"), NodeSpec("audio", "p", "talker")], out=out)
    la.start(["a"])
    t0 = time.monotonic()
    ready_at = []

    def ready() -> bool:
        if time.monotonic() - t0 > 1.0:
            ready_at.append(time.monotonic())
            return True
        assert la.child("audio") is None  # not before the graph is ready
        return False

    assert la.supervise(until=lambda: time.monotonic() - t0 > 3.0 and
                        "[audio] hello" in out.getvalue(), then=(ready, ["audio"])) == 0
    assert len(ready_at) == 1 and "[audio] hello" in out.getvalue()


def test_launch_removes_its_merged_params_file(fake_nodes, monkeypatch, tmp_path):
    """Issue 15, finding 8: every launch left a /tmp/speech_hand_params_*.yaml behind."""
    import argparse
    import tempfile

    from hand_bringup.launch_command import add_arguments

    from hand_bringup import launch_command

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    class Ready:
        def __call__(self) -> bool:
            return True

        def close(self) -> None:
            pass

    monkeypatch.setattr(launch_command, "GraphReadiness", Ready)
    monkeypatch.setattr(Launcher, "supervise", lambda self, **kw: 0)
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--file", "/x.wav"])
    seen = []
    original = launch_command.build_launcher

    def build(a):
        la = original(a)
        seen.append(la.params_file)
        return la

    monkeypatch.setattr(launch_command, "build_launcher", build)
    monkeypatch.setattr(Launcher, "start", lambda self, names=None: None)
    assert launch_command.run(args) == 0
    assert seen and seen[0].parent == tmp_path and not seen[0].exists()
