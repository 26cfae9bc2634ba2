"""Start the whole graph as separate processes: `speech-hand launch [options]`.

audio_capture, traj_cnn, hand_driver and (with the sim backend) hand_sim run from their
installed executables with one shared parameter file (default: the installed
config/speech_hand.yaml), their output prefixed by node name. Ctrl-C, SIGTERM and SIGHUP
stop all of them (SIGINT, then SIGTERM, then SIGKILL after bounded grace periods); a node
that dies stops the others (``--on-exit stop_all``) or is restarted (``--on-exit
restart``, at most ``--max-restarts`` times per node, default 3). ``--nodes`` runs part
of the graph here and leaves the rest to another host on the same DDS network. The exit
status is 0, 1 when a node failed, 2 for a bad argument, or 128 + the signal when the
launcher was terminated.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from node_common.hand_graph import AUDIO_TOPIC, TRAJECTORY_TOPIC

from hand_bringup.graph_params import (
    ParamsError,
    default_params_file,
    merged_params_file,
    parse_override,
)
from hand_bringup.launcher import ON_EXIT_POLICIES, Launcher, LaunchError, NodeSpec


def graph_nodes(backend: str) -> list[NodeSpec]:
    """The nodes of the graph for a driver backend."""
    nodes = [
        NodeSpec("audio_capture", "audio_capture", "audio_capture_node"),
        NodeSpec("traj_cnn", "traj_cnn", "traj_cnn_node"),
        NodeSpec("hand_driver", "hand_driver", "hand_driver_node"),
    ]
    if backend == "sim":
        nodes.append(NodeSpec("hand_sim", "hand_sim", "hand_sim_node"))
    return nodes


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare `launch`'s arguments."""
    parser.add_argument("--params", type=Path, help="parameter file (default: the shipped one)")
    parser.add_argument("--source", choices=("mic", "file"), help="audio source")
    parser.add_argument("--file", help="WAV file, folder or list for --source file")
    parser.add_argument("--device", help="microphone device name or index")
    parser.add_argument("--backend", choices=("sim", "i2c"), help="hand_driver backend")
    parser.add_argument("--model", help="traj_cnn checkpoint (default: the shipped model)")
    parser.add_argument("--no-realtime", action="store_true",
                        help="replay files as fast as possible")
    parser.add_argument("--loop", action="store_true", help="replay files in a loop")
    parser.add_argument("--on-exit", choices=ON_EXIT_POLICIES, default="stop_all",
                        help="when a node dies: stop the graph, restart that node, or "
                             "leave the others running")
    parser.add_argument("--max-restarts", type=int, default=3, metavar="N",
                        help="with --on-exit restart: restarts per node before the graph "
                             "stops (default 3; a soak that kills nodes on purpose sets more)")
    parser.add_argument("-p", "--param", action="append", default=[], metavar="NODE.P:=V",
                        help="override one parameter, e.g. traj_cnn.mode:=continuous")
    parser.add_argument("--nodes", metavar="NAME,NAME",
                        help="run only these nodes here, e.g. audio_capture,traj_cnn on the "
                             "speech host and hand_driver,hand_sim on the hand's (default: "
                             "the whole graph)")


def overrides_from_args(args: argparse.Namespace) -> dict[str, dict[str, Any]]:
    """The parameter overrides the options ask for."""
    out: dict[str, dict[str, Any]] = {}

    def put(node: str, key: str, value: Any) -> None:
        out.setdefault(node, {})[key] = value

    if args.source:
        put("audio_capture", "source", args.source)
    if args.file:
        put("audio_capture", "file", args.file)
        put("audio_capture", "source", args.source or "file")
    if args.device is not None:
        put("audio_capture", "device", args.device)
    if args.backend:
        put("hand_driver", "backend", args.backend)
    if args.model:
        put("traj_cnn", "model_path", str(Path(args.model).resolve()))
    source = out.get("audio_capture", {}).get("source")
    if source == "file":  # discovery of the new publisher: do not speak into the void
        put("audio_capture", "wait_for_subscribers", 1)
        put("audio_capture", "wait_for_node", "traj_cnn")  # not only a monitor or echo
    if args.no_realtime:
        put("audio_capture", "realtime", False)
    if args.loop:
        put("audio_capture", "loop", True)
    known = {spec.name for spec in graph_nodes("sim")}
    for text in args.param:
        node, key, value = parse_override(text)
        if node not in known:
            raise ParamsError(f"override {text!r}: the graph has no node {node!r} "
                              f"(its nodes: {', '.join(sorted(known))})")
        put(node, key, value)
    return out


def chosen_nodes(nodes: list[NodeSpec], wanted: str | None) -> list[NodeSpec]:
    """The graph's nodes ``--nodes`` names (all of them without it), in graph order."""
    if wanted is None:
        return nodes
    names = [n.strip() for n in wanted.split(",") if n.strip()]
    known = [n.name for n in nodes]
    unknown = [n for n in names if n not in known]
    if not names or unknown:
        what = ("names no node" if not names else
                "names no node " + ", ".join(repr(n) for n in unknown) + " of this graph")
        raise LaunchError(f"--nodes {wanted!r} {what} (its nodes: {', '.join(known)})")
    return [n for n in nodes if n.name in names]


def backend_of(params_file: Path, overrides: dict[str, dict[str, Any]]) -> str:
    """The hand_driver backend the merged parameters select."""
    from hand_bringup.graph_params import load_params

    data = load_params(params_file)
    driver = data.get("hand_driver", {}).get("ros__parameters", {})
    return str(overrides.get("hand_driver", {}).get("backend", driver.get("backend", "sim")))


def build_launcher(args: argparse.Namespace, out=None) -> Launcher:
    """A launcher for the graph the arguments describe (not started)."""
    base = args.params or default_params_file()
    overrides = overrides_from_args(args)
    backend = backend_of(base, overrides)
    params = merged_params_file(base, overrides) if overrides else base
    max_restarts = getattr(args, "max_restarts", 3)
    if max_restarts < 0:
        raise LaunchError(f"--max-restarts must be >= 0, not {max_restarts}")
    nodes = chosen_nodes(graph_nodes(backend), getattr(args, "nodes", None))
    return Launcher(nodes, params_file=params, on_exit=args.on_exit,
                    max_restarts=max_restarts, out=out)


class GraphReadiness:
    """Whether traj_cnn (model loaded) and hand_driver have subscribed to their inputs.

    traj_cnn creates its /audio/chunks subscription only after loading its model, so
    that subscription is the sign that a word spoken now will be heard.
    """

    def __init__(self, needs_driver: bool = True) -> None:
        import rclpy
        from rclpy.signals import SignalHandlerOptions

        self.context = rclpy.Context()
        # The launcher's own SIGTERM/SIGHUP handling stops the graph; rclpy's would end
        # this process at once and orphan the nodes.
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node("speech_hand_launch_readiness", context=self.context)
        self.needs_driver = needs_driver

    def _subscribed(self, node_name: str, topic: str) -> bool:
        return any(info.node_name == node_name
                   for info in self.node.get_subscriptions_info_by_topic(topic))

    def __call__(self) -> bool:
        """True once the graph can hear and act (other listeners do not count)."""
        return self._subscribed("traj_cnn", AUDIO_TOPIC) and (
            not self.needs_driver or self._subscribed("hand_driver", TRAJECTORY_TOPIC))

    def close(self) -> None:
        """Leave the graph (idempotent)."""
        if self.node is not None:
            self.node.destroy_node()
            self.node = None
            self.context.try_shutdown()


def run(args: argparse.Namespace) -> int:
    """Run the graph until Ctrl-C or a node dies; the audio source starts when it is ready."""
    temp: Path | None = None
    readiness: GraphReadiness | None = None
    try:
        launcher = build_launcher(args)
        if launcher.params_file != (args.params or default_params_file()):
            temp = launcher.params_file
        launcher.log(f"parameters: {launcher.params_file}")
        names = [n.name for n in launcher.nodes]
        if "audio_capture" not in names or "traj_cnn" not in names:
            return launcher.run()
        launcher.catch_terminating_signals()
        launcher.start([n for n in names if n != "audio_capture"])
        readiness = GraphReadiness()
        launcher.log("audio_capture starts once traj_cnn has loaded its model")

        def ready() -> bool:
            assert readiness is not None
            if not readiness():
                return False
            launcher.log("graph ready: starting audio_capture")
            readiness.close()  # its helper node would stay in `node list` for the whole run
            return True

        return launcher.supervise(then=(ready, ["audio_capture"]))
    except (LaunchError, ParamsError) as err:
        print(f"speech-hand launch: {err}", file=sys.stderr)
        return 2
    finally:
        if readiness is not None:
            readiness.close()
        if temp is not None:
            temp.unlink(missing_ok=True)
