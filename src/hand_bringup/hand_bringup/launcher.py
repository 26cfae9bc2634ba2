"""Start the graph's nodes as separate processes and supervise them (no ROS imports).

launch_ros is not on PyPI, so this is the small part of it the project needs: each node
runs from its installed executable with one shared ``--params-file``, its output is
prefixed with its name, Ctrl-C, SIGTERM, SIGHUP (or one node dying) stop all of them in
order, and the exit status says whether a node failed or the launcher was terminated.
A node whose launcher is SIGKILLed gets SIGTERM from the kernel (``PR_SET_PDEATHSIG``),
so the hand never keeps moving under an orphaned graph.
"""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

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


TERMINATING_SIGNALS = (signal.SIGTERM, signal.SIGHUP)
"""Signals that stop the graph as Ctrl-C does (what `timeout`, systemd and containers send)."""

_PR_SET_PDEATHSIG = 1  # linux/prctl.h


class LaunchError(Exception):
    """A node that cannot be started; the message names the fix."""


class RunError(Exception):
    """A package or executable that cannot be found; the message names the fix."""


def find_executable(package: str, executable: str) -> Path:
    """Return ``<prefix>/lib/<package>/<executable>`` or raise RunError saying why."""
    from ament_index_python.packages import PackageNotFoundError, get_package_prefix

    try:
        prefix = Path(get_package_prefix(package))
    except PackageNotFoundError:
        raise RunError(
            f"package {package!r} not found in AMENT_PREFIX_PATH; build the workspace "
            "('make setup') and 'source env.sh'"
        ) from None
    lib_dir = prefix / "lib" / package
    path = lib_dir / executable
    if not (path.is_file() and os.access(path, os.X_OK)):
        found = sorted(p.name for p in lib_dir.iterdir()) if lib_dir.is_dir() else []
        raise RunError(
            f"no executable {executable!r} in package {package!r}; "
            f"available: {', '.join(found) or 'none'}"
        )
    return path


def _die_with_parent(parent_pid: int) -> Callable[[], None]:
    """A ``preexec_fn``: the child gets SIGTERM when the launcher dies, even by SIGKILL."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
    except OSError:  # not Linux: no death signal, so a SIGKILLed launcher orphans its nodes
        return lambda: None

    def arm() -> None:
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
        if os.getppid() != parent_pid:  # the launcher died before the death signal was armed
            os._exit(1)

    return arm


def node_command(spec: NodeSpec, params_file: Path | None) -> list[str]:
    """The argv that runs ``spec`` the way `ros2 run` would."""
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
        # The death signal follows the thread that forks: children are started from the
        # supervising (main) thread, which lives until they are stopped.
        self.proc = subprocess.Popen(
            self.argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            env=self._env, start_new_session=True, preexec_fn=_die_with_parent(os.getpid()),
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
        self.terminated_by: int | None = None  # the signal that stopped the launcher
        self._previous_handlers: dict[int, Any] = {}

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
            child = _Child(spec, argv, self.out, self._lock, self.env)
            self.children.append(child)
            assert child.proc is not None
            self.log(f"started {spec.name} ({spec.package}/{spec.executable}, "
                     f"pid {child.proc.pid})")

    def child(self, name: str) -> subprocess.Popen[bytes] | None:
        """The process of node ``name`` (None if not started)."""
        for c in self.children:
            if c.spec.name == name:
                return c.proc
        return None

    def stop(self) -> None:
        """Ask the supervision loop to stop all nodes."""
        self._stop.set()

    def _on_terminating_signal(self, signum: int, _frame: object) -> None:
        self.terminated_by = signum
        self._stop.set()

    def catch_terminating_signals(self) -> None:
        """Make SIGTERM and SIGHUP stop the graph (main thread only; undone by ``release``).

        Call it before the first node starts, so a signal during start-up is not lost.
        """
        if threading.current_thread() is not threading.main_thread():
            return
        for sig in TERMINATING_SIGNALS:
            if sig not in self._previous_handlers:
                self._previous_handlers[sig] = signal.signal(sig, self._on_terminating_signal)

    def release_signals(self) -> None:
        """Restore the handlers ``catch_terminating_signals`` replaced."""
        for sig, handler in self._previous_handlers.items():
            signal.signal(sig, handler)
        self._previous_handlers.clear()

    def exit_status(self) -> int:
        """128 + the signal when terminated (as a shell reports it), 1 if a node failed, else 0."""
        if self.terminated_by is not None:
            return 128 + self.terminated_by
        return 1 if self.failed else 0

    def _shutdown(self, grace_s: float = 5.0) -> None:
        """SIGTERM to every node, then SIGKILL to those still running after ``grace_s``.

        SIGTERM, not SIGINT: rclpy stops a spinning node cleanly on either, and a node
        still importing dies quietly on SIGTERM where SIGINT prints a traceback.
        """
        running = [c for c in reversed(self.children) if c.proc is not None]
        for child in running:
            child.signal(signal.SIGTERM)
        for sig, wait_s in ((signal.SIGKILL, grace_s), (None, 5.0)):
            deadline = time.monotonic() + wait_s
            for child in running:
                assert child.proc is not None
                try:
                    child.proc.wait(timeout=max(0.05, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    pass
            running = [c for c in running if c.proc is not None and c.proc.poll() is None]
            if not running or sig is None:
                break
            for child in running:
                self.log(f"{child.spec.name} still running {wait_s:.0f} s after SIGTERM; "
                         "sending SIGKILL")
                child.signal(sig)

    def supervise(self, until: Callable[[], bool] | None = None, poll_s: float = 0.1,
                  then: tuple[Callable[[], bool], Sequence[str]] | None = None) -> int:
        """Watch the nodes; return ``exit_status()`` once all are stopped.

        ``then = (ready, names)`` starts the nodes ``names`` once ``ready()`` is true
        (e.g. the audio source once traj_cnn has loaded its model and subscribed).
        """
        self.catch_terminating_signals()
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
                        child.start()
                        assert child.proc is not None
                        self.log(f"restarting {child.spec.name} ({child.restarts}/"
                                 f"{self.max_restarts}), pid {child.proc.pid}")
                        continue
                    self._stop.set()
                    break
                time.sleep(poll_s)
        except KeyboardInterrupt:
            self.log("Ctrl-C: stopping all nodes")
        finally:
            if self.terminated_by is not None:
                self.log(f"{signal.Signals(self.terminated_by).name}: stopping all nodes")
            self._shutdown()
            self.release_signals()
        return self.exit_status()

    def run(self) -> int:
        """Start, supervise until done, stop; the exit status of the whole graph."""
        self.catch_terminating_signals()
        self.start()
        return self.supervise()
