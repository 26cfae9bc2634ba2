"""Run the whole graph for a while and watch it: what the demo and graph tests share.

Nodes start in two stages: traj_cnn, hand_driver and hand_sim first; once the hand is
publishing joint states and traj_cnn has subscribed to the audio, audio_capture starts,
so a replayed file is never spoken to a graph that is still loading its model.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any, TextIO

from node_common.hand_graph import AUDIO_TOPIC

from hand_bringup.graph_monitor import GraphMonitor
from hand_bringup.graph_params import default_params_file, merged_params_file
from hand_bringup.launch_command import graph_nodes
from hand_bringup.launcher import Launcher


class GraphSession:
    """The graph's processes plus a monitor; use as a context manager."""

    def __init__(
        self,
        overrides: dict[str, dict[str, Any]] | None = None,
        params: Path | None = None,
        backend: str = "sim",
        out: TextIO | None = None,
        on_exit: str = "stop_all",
        audio: bool = True,
    ) -> None:
        """``audio=False``: start() leaves audio_capture for a later start_audio()."""
        overrides = {k: dict(v) for k, v in (overrides or {}).items()}
        overrides.setdefault("hand_driver", {})["backend"] = backend
        # A replayed file waits for traj_cnn and this session's monitor, so nothing said
        # at the start is lost to DDS discovery.
        overrides.setdefault("audio_capture", {}).setdefault("wait_for_subscribers", 2)
        self.params_file = merged_params_file(params or default_params_file(), overrides)
        self.launcher = Launcher(graph_nodes(backend), params_file=self.params_file,
                                 on_exit=on_exit, out=out)
        self.audio = audio
        self.monitor: GraphMonitor | None = None
        self._finished = threading.Event()
        self._status: list[int] = []
        self._supervisor: threading.Thread | None = None

    def start(self, timeout_s: float = 90.0) -> bool:
        """Start everything; False when the graph did not come up in time."""
        self.monitor = GraphMonitor("speech_hand_session")
        first = [n.name for n in self.launcher.nodes if n.name != "audio_capture"]
        self.launcher.start(first)
        self._supervisor = threading.Thread(
            target=lambda: self._status.append(
                self.launcher.supervise(until=self._finished.is_set)), daemon=True)
        self._supervisor.start()
        ready = self.monitor.wait_until(lambda r: len(r.joint_states) > 10, timeout_s)
        if "traj_cnn" in first:
            ready = ready and self.monitor.wait_until(
                lambda r: self.monitor.subscribers(AUDIO_TOPIC) >= 1, timeout_s)
        if not ready or not self.alive:
            return False
        if self.audio:
            self.start_audio()
        return True

    def start_audio(self) -> None:
        """Start audio_capture (``start`` does unless the session was made audio=False)."""
        self.launcher.start(["audio_capture"])

    @property
    def alive(self) -> bool:
        """Whether the supervisor still runs (no node has stopped the graph)."""
        return self._supervisor is not None and self._supervisor.is_alive()

    def process(self, name: str):
        """The Popen of node ``name``."""
        return self.launcher.child(name)

    def stop(self) -> int:
        """Stop every node; the launcher's exit status (1 when a node failed)."""
        self._finished.set()
        if self._supervisor is not None:
            self._supervisor.join(timeout=30)
        if self.monitor is not None:
            self.monitor.close()
        self.params_file.unlink(missing_ok=True)  # the merged copy is this session's
        return self._status[0] if self._status else 1

    def __enter__(self) -> GraphSession:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    def sleep(self, seconds: float) -> None:
        """Wait, returning early if the graph stopped."""
        end = time.monotonic() + seconds
        while time.monotonic() < end and self.alive:
            time.sleep(0.05)
