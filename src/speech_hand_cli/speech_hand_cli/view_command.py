"""A live view of the graph: `speech-hand view [--port 8765] [--http-port 8080]`.

Starts a Foxglove WebSocket server (the ``foxglove-sdk`` package) and streams:

- every topic of the graph as it appears, as the CDR bytes the middleware delivered,
  with the type's ``ros2msg`` schema, so Foxglove's panels decode them like a bag;
- ``/robot_description`` (the URDF, resent every 2 s so a late client has it) and
  ``/tf`` (the transforms /hand/joint_states implies through the URDF's joints).

It advertises ``parameters`` and ``clientPublish`` (view_capabilities.py: the fitting
parameters, a test gesture) and serves a page for a browser beside it (view_web.py).
Open http://localhost:8080/, or in the Foxglove app Open connection -> Foxglove
WebSocket -> ws://localhost:8765. Ctrl-C stops it.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

from speech_hand_cli.graph_cli import cli_node, fail

DESCRIPTION_EVERY_S = 2.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare `view`'s arguments."""
    parser.add_argument("--host", default="127.0.0.1",
                        help="address to listen on (0.0.0.0: other machines too)")
    parser.add_argument("--port", type=int, default=8765, help="WebSocket port (0 = any free)")
    parser.add_argument("--http-port", type=int, default=8080,
                        help="port of the page for a browser (0 = any free)")
    parser.add_argument("--read-only", action="store_true",
                        help="no parameter sets and no test gestures, from any client")
    parser.add_argument("--urdf", help="URDF file (default: the installed speech_hand.urdf)")
    parser.add_argument("--duration-s", type=float, default=0.0,
                        help="stop after this long (0 = until Ctrl-C)")


class TfPublisher:
    """The URDF's transforms for each JointState, serialized as tf2_msgs/msg/TFMessage."""

    TYPE = "tf2_msgs/msg/TFMessage"

    def __init__(self) -> None:
        from rosbags.typesys import Stores, get_typestore

        # tf2_msgs is not among the PyPI wheels: rosbags knows the type and writes its CDR.
        self.store = get_typestore(Stores.ROS2_JAZZY)
        self.msgdef = self.store.generate_msgdef(self.TYPE, ros_version=2)[0]

    def cdr(self, names: list[str], positions: list[float], sec: int, nanosec: int) -> bytes:
        """The TFMessage for one joint state."""
        from hand_bringup.hand_model import transforms

        t = self.store.types
        header_time = t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)
        out = []
        for tr in transforms(dict(zip(names, positions, strict=False))):
            out.append(t["geometry_msgs/msg/TransformStamped"](
                header=t["std_msgs/msg/Header"](stamp=header_time, frame_id=tr.parent),
                child_frame_id=tr.child,
                transform=t["geometry_msgs/msg/Transform"](
                    translation=t["geometry_msgs/msg/Vector3"](*tr.translation),
                    rotation=t["geometry_msgs/msg/Quaternion"](*tr.rotation))))
        msg = t[self.TYPE](transforms=out)
        return bytes(self.store.serialize_cdr(msg, self.TYPE))


class LiveView:
    """Mirrors the graph's topics onto Foxglove channels, plus the URDF and /tf."""

    def __init__(self, node: Any, urdf: str) -> None:
        import foxglove
        from rclpy.serialization import serialize_message
        from std_msgs.msg import String

        from speech_hand_cli.bag_io import InstalledTypes

        self.node, self.foxglove = node, foxglove
        self.types = InstalledTypes()
        self.channels: dict[str, Any] = {}
        self.skipped: set[str] = set()
        self.tf = TfPublisher()
        self.tf_channel = self._channel("/tf", TfPublisher.TYPE, self.tf.msgdef)
        self.description = serialize_message(String(data=urdf))
        self.description_channel = self._channel(
            "/robot_description", "std_msgs/msg/String",
            self.types.msgdef("std_msgs/msg/String")[0])

    def _channel(self, topic: str, type_name: str, msgdef: str) -> Any:
        schema = self.foxglove.Schema(name=type_name, encoding="ros2msg",
                                      data=msgdef.encode())
        return self.foxglove.Channel(topic, schema=schema, message_encoding="cdr")

    def discover(self) -> None:
        """A channel and a raw subscription for each new topic with a publisher."""
        from rclpy.qos import qos_profile_sensor_data

        from speech_hand_cli.bag_io import BagError
        from speech_hand_cli.message_yaml import message_class

        for topic, types in self.node.get_topic_names_and_types():
            if topic in self.channels or topic in self.skipped or not types:
                continue
            if topic in ("/tf", "/robot_description") or topic.startswith("/_"):
                continue  # this view publishes those itself
            if not [i for i in self.node.get_publishers_info_by_topic(topic)
                    if i.node_name != self.node.get_name()]:
                continue
            try:
                cls = message_class(types[0])
                channel = self._channel(topic, types[0], self.types.msgdef(types[0])[0])
            except (ValueError, BagError) as err:
                print(f"[view] not streaming {topic}: {err}", file=sys.stderr)
                self.skipped.add(topic)
                continue
            self.channels[topic] = channel
            joints = types[0] == "sensor_msgs/msg/JointState"
            # best effort matches every publisher; a live view wants the newest data
            self.node.create_subscription(
                cls, topic, lambda data, c=channel, j=joints: self.on_message(c, data, j),
                qos_profile_sensor_data, raw=True)
            print(f"[view] streaming {topic} [{types[0]}]", file=sys.stderr, flush=True)

    def on_message(self, channel: Any, data: bytes, joints: bool) -> None:
        """Forward the CDR bytes; a joint state also gives its transforms on /tf."""
        channel.log(data, log_time=time.time_ns())
        if joints:
            from rclpy.serialization import deserialize_message
            from sensor_msgs.msg import JointState

            self.on_joint_state(deserialize_message(data, JointState))

    def on_joint_state(self, msg: Any) -> None:
        """The transforms of this pose on /tf."""
        stamp = msg.header.stamp
        self.tf_channel.log(self.tf.cdr(list(msg.name), list(msg.position), stamp.sec,
                                        stamp.nanosec), log_time=time.time_ns())

    def send_description(self) -> None:
        """The URDF on /robot_description."""
        self.description_channel.log(self.description, log_time=time.time_ns())


def run(args: argparse.Namespace) -> int:
    """Serve until Ctrl-C (or --duration-s)."""
    import secrets
    from pathlib import Path

    import foxglove
    import rclpy
    from foxglove.websocket import Capability
    from hand_bringup.hand_model import shipped_urdf_path
    from rclpy.executors import ExternalShutdownException

    from speech_hand_cli.view_capabilities import TOKEN_PARAMETER, ViewCapabilities
    from speech_hand_cli.view_web import PageServer, is_loopback, page_host, web_root

    urdf_path = Path(args.urdf) if args.urdf else shipped_urdf_path()
    try:
        urdf = urdf_path.read_text()
    except OSError as err:
        return fail("view", f"cannot read the URDF {urdf_path}: {err}")
    token = None if args.read_only or is_loopback(args.host) else secrets.token_urlsafe(16)
    with cli_node("view") as node:
        listener = ViewCapabilities(node, token, args.read_only)
        caps = [Capability.Parameters] + ([] if args.read_only else [Capability.ClientPublish])
        try:
            server = foxglove.start_server(
                name="speech-hand", host=args.host, port=args.port, capabilities=caps,
                server_listener=listener, supported_encodings=["json"])
        except RuntimeError as err:
            return fail("view", f"cannot listen on {args.host}:{args.port} ({err}); "
                                "choose another --port")
        listener.server = server
        try:
            page = PageServer(args.host, args.http_port, web_root(), {
                "wsPort": server.port, "tokenRequired": token is not None,
                "readOnly": args.read_only})
        except OSError as err:
            server.stop()
            return fail("view", f"cannot serve the page on {args.host}:{args.http_port} "
                                f"({err}); choose another --http-port")
        page.start()
        shown = page_host(args.host)
        query = f"?token={token}" if token else ""
        print(f"[view] Foxglove WebSocket server on ws://{args.host}:{server.port} "
              "(Foxglove app: Open connection -> Foxglove WebSocket)", flush=True)
        print(f"[view] page on http://{shown}:{page.port}/{query}", flush=True)
        if token:
            print(f"[view] setting parameters and publishing need the token {token} "
                  f"(the page's link carries it; Foxglove app: set {TOKEN_PARAMETER})",
                  flush=True)
        elif args.read_only:
            print("[view] read-only: parameter sets and gestures are refused", flush=True)
        try:
            view = LiveView(node, urdf)
            start = time.monotonic()
            next_discovery = next_description = start
            try:
                while args.duration_s <= 0 or time.monotonic() - start < args.duration_s:
                    now = time.monotonic()
                    if now >= next_discovery:
                        view.discover()
                        next_discovery = now + 1.0
                    if now >= next_description:
                        view.send_description()
                        next_description = now + DESCRIPTION_EVERY_S
                    rclpy.spin_once(node, timeout_sec=0.05)
            except (KeyboardInterrupt, ExternalShutdownException):
                pass
        finally:
            page.stop()
            server.stop()
    return 0
