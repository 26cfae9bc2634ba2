"""Start the graph's nodes as separate processes and supervise them (no ROS imports).

launch_ros is not on PyPI, so this is the small part of it the project needs: each node
runs from its installed executable with one shared ``--params-file``, its output is
prefixed with its name, Ctrl-C (or one node dying) stops all of them in order, and the
exit status says whether a node failed.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

ON_EXIT_POLICIES = ("stop_all", "restart", "continue")
"""When a node exits: stop the graph, restart that node, or leave the others running
(fault tests, where a node is killed on purpose and the rest must react)."""


@dataclass
class NodeSpec:
    """One node to run: ``package``/``executable`` named ``name`` in the params file."""

    name: str
    package: str
    executable: str
    ros_args: list[str] = field(default_factory=list)


class LaunchError(Exception):
    """A node that cannot be started; the message names the fix."""


def node_command(spec: NodeSpec, params_file: Path | None) -> list[str]:
    """The argv that runs ``spec`` the way `ros2 run` would."""
    from hand_bringup.run_command import RunError, find_executable

    try:
        exe = find_executable(spec.package, spec.executable)
    except RunError as err:
        raise LaunchError(str(err)) from None
    argv = [str(exe), "--ros-args", "-r", f"__node:={spec.name}"]
    if params_file is not None:
        argv += ["--params-file", str(params_file)]
    return argv + spec.ros_args


class _Child:
    def __init__(self, spec: NodeSpec, argv: list[str], out: TextIO, lock: threading.Lock,
                 env: dict[str, str]) -> None:
        self.spec = spec
        self.argv = argv
        self.restarts = 0
        self.reported = False  # exit already handled (on_exit="continue")
        self._out = out
        self._lock = lock
        self._env = env
        self.proc: subprocess.Popen[bytes] | None = None
        self.start()

    def start(self) -> None:
        self.reported = False
        self.proc = subprocess.Popen(
            self.argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            env=self._env, start_new_session=True,
        )
        threading.Thread(target=self._pump, args=(self.proc,), daemon=True).start()

    def _pump(self, proc: subprocess.Popen[bytes]) -> None:
        assert proc.stdout is not None
        for raw in iter(proc.stdout.readline, b""):
            line = raw.decode(errors="replace").rstrip("\n")
            with self._lock:
                self._out.write(f"[{self.spec.name}] {line}\n")
                self._out.flush()

    def signal(self, sig: int) -> None:
        if self.proc is not None and self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:
                pass


class Launcher:
    """Run nodes until Ctrl-C, ``stop()``, or a node exits (per ``on_exit``)."""

    def __init__(
        self,
        nodes: Sequence[NodeSpec],
        params_file: Path | None = None,
        on_exit: str = "stop_all",
        max_restarts: int = 3,
        out: TextIO | None = None,
        env: dict[str, str] | None = None,
    ) -> None:
        if on_exit not in ON_EXIT_POLICIES:
            raise LaunchError(f"on_exit must be one of {', '.join(ON_EXIT_POLICIES)}, "
                              f"not {on_exit!r}")
        if params_file is not None and not Path(params_file).is_file():
            raise LaunchError(f"parameter file {params_file} not found")
        self.nodes = list(nodes)
        self.params_file = params_file
        self.on_exit = on_exit
        self.max_restarts = max_restarts
        self.out = out or sys.stdout
        self.env = {**os.environ, **(env or {})}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.children: list[_Child] = []
        self.failed: list[str] = []

    def log(self, text: str) -> None:
        """Print a launcher line, serialised with the nodes' output."""
        with self._lock:
            self.out.write(f"[launch] {text}\n")
            self.out.flush()

    def start(self, names: Sequence[str] | None = None) -> None:
        """Start every node (in the given order), or only those named."""
        chosen = [s for s in self.nodes if names is None or s.name in names]
        argvs = [node_command(spec, self.params_file) for spec in chosen]
        for spec, argv in zip(chosen, argvs, strict=True):
            self.children.append(_Child(spec, argv, self.out, self._lock, self.env))
            self.log(f"started {spec.name} ({spec.package}/{spec.executable})")

    def child(self, name: str) -> subprocess.Popen[bytes] | None:
        """The process of node ``name`` (None if not started)."""
        for c in self.children:
            if c.spec.name == name:
                return c.proc
        return None

    def stop(self) -> None:
        """Ask the supervision loop to stop all nodes."""
        self._stop.set()

    def _shutdown(self, grace_s: float = 5.0) -> None:
        for child in reversed(self.children):
            child.signal(signal.SIGINT)
        deadline = time.monotonic() + grace_s
        for child in self.children:
            if child.proc is None:
                continue
            try:
                child.proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                self.log(f"{child.spec.name} ignored SIGINT; killing it")
                child.signal(signal.SIGKILL)
                child.proc.wait(timeout=5)

    def supervise(self, until: Callable[[], bool] | None = None, poll_s: float = 0.1,
                  then: tuple[Callable[[], bool], Sequence[str]] | None = None) -> int:
        """Watch the nodes; return 0 when all stopped cleanly, 1 when one failed.

        ``then = (ready, names)`` starts the nodes ``names`` once ``ready()`` is true
        (e.g. the audio source once traj_cnn has loaded its model and subscribed).
        """
        try:
            while not self._stop.is_set() and not (until and until()):
                if then is not None and then[0]():
                    self.start(then[1])
                    then = None
                for child in self.children:
                    assert child.proc is not None
                    code = child.proc.poll()
                    if code is None or child.reported:
                        continue
                    self.log(f"{child.spec.name} exited with status {code}")
                    if code != 0:
                        self.failed.append(child.spec.name)
                    if self.on_exit == "continue":
                        child.reported = True
                        if all(c.proc is not None and c.proc.poll() is not None
                               for c in self.children):
                            self._stop.set()
                        continue
                    if self.on_exit == "restart" and child.restarts < self.max_restarts:
                        child.restarts += 1
                        self.log(f"restarting {child.spec.name} ({child.restarts}/"
                                 f"{self.max_restarts})")
                        child.start()
                        continue
                    self._stop.set()
                    break
                time.sleep(poll_s)
        except KeyboardInterrupt:
            self.log("Ctrl-C: stopping all nodes")
        finally:
            self._shutdown()
        return 1 if self.failed else 0

    def run(self) -> int:
        """Start, supervise until done, stop; the exit status of the whole graph."""
        self.start()
        return self.supervise()
