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


def test_max_restarts_option_reaches_the_launcher_and_is_checked():
    """`--on-exit restart --max-restarts N`: a chaos soak kills each node many times."""
    import argparse

    from hand_bringup.launch_command import add_arguments, build_launcher

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    la = build_launcher(parser.parse_args(["--on-exit", "restart", "--max-restarts", "500"]))
    assert (la.on_exit, la.max_restarts) == ("restart", 500)
    assert build_launcher(parser.parse_args([])).max_restarts == 3  # the default stays
    with pytest.raises(LaunchError, match="max-restarts"):
        build_launcher(parser.parse_args(["--max-restarts", "-1"]))


def test_restart_policy_with_a_large_bound_keeps_restarting(fake_nodes):
    out = io.StringIO()
    la = Launcher([NodeSpec("bad", "p", "crasher")], on_exit="restart", max_restarts=5, out=out)
    la.start()
    assert la.supervise() == 1
    assert out.getvalue().count("restarting bad") == 5
    assert "restarting bad (5/5)" in out.getvalue()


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


def test_nodes_option_runs_part_of_the_graph_and_refuses_a_node_it_does_not_have():
    import argparse

    from hand_bringup.launch_command import add_arguments, build_launcher

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    speech = build_launcher(parser.parse_args(["--nodes", "traj_cnn, audio_capture"]))
    assert [n.name for n in speech.nodes] == ["audio_capture", "traj_cnn"]  # graph order
    hand = build_launcher(parser.parse_args(["--nodes", "hand_driver,hand_sim"]))
    assert [n.name for n in hand.nodes] == ["hand_driver", "hand_sim"]
    assert len(build_launcher(parser.parse_args([])).nodes) == 4
    with pytest.raises(LaunchError, match="'hand_sim' of this graph.*traj_cnn, hand_driver\\)"):
        build_launcher(parser.parse_args(["--backend", "i2c", "--nodes", "hand_sim"]))
    with pytest.raises(LaunchError, match="names no node"):
        build_launcher(parser.parse_args(["--nodes", " , "]))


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


LAUNCHER_SCRIPT = """
import sys
from hand_bringup import launcher as launcher_module
from hand_bringup.launcher import Launcher, NodeSpec
paths = dict(arg.split("=", 1) for arg in sys.argv[1:])
launcher_module.node_command = lambda spec, params: [paths[spec.executable]]
sys.exit(Launcher([NodeSpec("a", "p", "talker"), NodeSpec("b", "p", "stubborn")]).run())
"""

CHILD_SCRIPTS = {
    # Writes its pid, then runs until signalled (SIGINT ends it as Python does by default).
    "talker": "import os, sys, time\nopen(sys.argv[0] + '.pid', 'w').write(str(os.getpid()))\n"
              "print('hello', flush=True)\ntry:\n    while True: time.sleep(0.05)\n"
              "except KeyboardInterrupt:\n    pass\n",
    # Ignores SIGINT and SIGTERM: only SIGKILL ends it (the escalation's last step).
    "stubborn": "import os, signal, sys, time\nsignal.signal(signal.SIGINT, signal.SIG_IGN)\n"
                "signal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
                "open(sys.argv[0] + '.pid', 'w').write(str(os.getpid()))\n"
                "print('hello', flush=True)\nwhile True: time.sleep(0.05)\n",
}


def _alive(pid: int) -> bool:
    """Whether ``pid`` exists and is not a zombie."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != "Z"


def _wait_for(condition, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.05)
    return condition()


@pytest.fixture
def launcher_process(tmp_path):
    """A real launcher process over two fake nodes; yields (proc, pid files, log path)."""
    import subprocess

    argv = [sys.executable, "-c", LAUNCHER_SCRIPT]
    pid_files = []
    for name, code in CHILD_SCRIPTS.items():
        path = tmp_path / name
        path.write_text(f"#!{sys.executable}\n{code}")
        path.chmod(0o755)
        argv.append(f"{name}={path}")
        pid_files.append(Path(f"{path}.pid"))
    log = tmp_path / "launcher.log"
    with open(log, "w") as out:
        proc = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT,
                                start_new_session=True)
    try:
        assert _wait_for(lambda: all(p.exists() and p.read_text() for p in pid_files), 60), \
            log.read_text()
        yield proc, [int(p.read_text()) for p in pid_files], log
    finally:
        import os
        import signal

        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for pid_file in pid_files:
            if pid_file.exists() and _alive(int(pid_file.read_text())):
                os.kill(int(pid_file.read_text()), signal.SIGKILL)


@pytest.mark.parametrize("sig_name", ["SIGTERM", "SIGHUP"])
def test_a_terminating_signal_stops_every_node_and_says_so(launcher_process, sig_name):
    """Issue 41, item 1: SIGTERM to the launcher left every node running, orphaned."""
    import signal

    proc, pids, log = launcher_process
    sig = getattr(signal, sig_name)
    proc.send_signal(sig)
    # The 5 s grace before the stubborn node's SIGKILL, plus load.
    assert proc.wait(timeout=60) == 128 + sig, log.read_text()
    assert not any(_alive(pid) for pid in pids), log.read_text()
    text = log.read_text()
    assert f"{sig_name}: stopping all nodes" in text
    assert "b still running 5 s after SIGTERM; sending SIGKILL" in text
    assert "Traceback" not in text


def test_nodes_of_a_sigkilled_launcher_are_terminated_with_it(launcher_process):
    """The kernel's parent-death signal: no orphaned node keeps driving the hand."""
    proc, pids, log = launcher_process
    talker = pids[0]  # the stubborn one ignores SIGTERM by design; it is cleaned up below
    proc.kill()
    proc.wait(timeout=30)
    assert _wait_for(lambda: not _alive(talker), 30), log.read_text()


def test_exit_status_reports_a_termination_before_a_failure():
    import signal

    la = Launcher([])
    assert la.exit_status() == 0
    la.failed.append("x")
    assert la.exit_status() == 1
    la.terminated_by = signal.SIGTERM
    assert la.exit_status() == 143
