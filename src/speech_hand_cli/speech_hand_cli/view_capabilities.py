"""What `speech-hand view` lets a client change: fitting parameters and a test gesture.

The Foxglove WebSocket server advertises ``parameters`` and ``clientPublish``; this is
its listener. Parameters are named ``/node.param`` (foxglove_bridge's form) and go to
the node's own parameter services through the ParameterClient `speech-hand param`
uses, so the node validates every set and a refusal comes back as an error status
naming the node's reason. A client publish is a gesture on /hand/trajectory: JSON
``{"data": [5 numbers in 0..1]}``; anything else is refused and logged, never clamped.

Both move a person's hand, so on an interface other than loopback a client must first
set the pseudo-parameter ``view.token`` to the token printed at start; ``read_only``
turns both off for every client.
"""

from __future__ import annotations

import fnmatch
import json
import math
import secrets
import sys
import threading
from typing import Any

from foxglove.websocket import ServerListener
from node_common.hand_graph import TRAJECTORY_TOPIC

TOKEN_PARAMETER = "view.token"
# The parameters a fitting touches (fnmatch patterns): the word decision and the
# speaker gate, the PID gains (default and per finger; NaN = use the default), the limits.
FITTING_PARAMETERS = {
    "/traj_cnn": ("max_distance", "speaker_threshold", "on_uncertain"),
    "/hand_driver": ("gains.*.p", "gains.*.i", "gains.*.d", "limits.*"),
}
SERVICE_TIMEOUT_S = 5.0


def trajectory_qos() -> Any:
    """traj_cnn's TRAJECTORY_QOS: hand_driver's subscription asks for this liveliness."""
    from rclpy.duration import Duration
    from rclpy.qos import LivelinessPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(
        depth=10, reliability=ReliabilityPolicy.RELIABLE,
        liveliness=LivelinessPolicy.AUTOMATIC, liveliness_lease_duration=Duration(seconds=1.0),
        lifespan=Duration(seconds=1.0))


def gesture_from_json(data: bytes) -> list[float]:
    """The five finger values of a client's message, or ValueError saying what is wrong."""
    try:
        msg = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"not JSON ({err})") from None
    values = msg.get("data") if isinstance(msg, dict) else None
    if not isinstance(values, list) or len(values) != 5:
        raise ValueError('needs {"data": [thumb, index, middle, ring, pinky]}, 5 numbers')
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
        raise ValueError(f"finger values must be numbers, got {values}")
    if not all(math.isfinite(v) and 0.0 <= v <= 1.0 for v in values):
        raise ValueError(f"finger values must lie in [0, 1] (0 open, 1 closed), got {values}")
    return [float(v) for v in values]


def split_name(name: str) -> tuple[str, str]:
    """``/hand_driver.limits.max`` -> (``/hand_driver``, ``limits.max``)."""
    node, sep, param = name.partition(".")
    if not sep or not node.startswith("/") or not param:
        raise ValueError(f"parameter {name!r} is not of the form /node.parameter")
    return node, param


def is_fitting(node: str, param: str) -> bool:
    """Whether the page may show and set ``param`` of ``node``."""
    return any(fnmatch.fnmatchcase(param, p) for p in FITTING_PARAMETERS.get(node, ()))


class ViewCapabilities(ServerListener):
    """The server listener: parameter get/set and client publishes, with the token rule."""

    def __init__(self, node: Any, token: str | None, read_only: bool) -> None:
        """``token`` None: no token needed (loopback); ``read_only``: no set, no publish."""
        self.node, self.token, self.read_only = node, token, read_only
        self.server: Any = None  # set once the server exists (it needs this listener first)
        self.lock = threading.Lock()
        self.authorized: set[int] = set()
        self.client_channels: dict[tuple[int, int], Any] = {}
        self.clients: dict[str, Any] = {}
        self.publisher: Any = None

    # --- the rules -----------------------------------------------------------------
    def may_write(self, client: Any) -> str | None:
        """None when ``client`` may set and publish, else the reason it may not."""
        if self.read_only:
            return "this view was started with --read-only"
        if self.token is not None and client.id not in self.authorized:
            return (f"wrong or missing token: set {TOKEN_PARAMETER} to the token "
                    "`speech-hand view` printed at start")
        return None

    def refuse(self, what: str, reason: str, client: Any, status_id: str) -> None:
        """Log a refusal and tell the clients (an error status)."""
        import foxglove

        print(f"[view] refused {what} from client {client.id}: {reason}",
              file=sys.stderr, flush=True)
        if self.server is not None:
            self.server.publish_status(f"{what} refused: {reason}",
                                       foxglove.websocket.StatusLevel.Error, id=status_id)

    # --- parameters ----------------------------------------------------------------
    def _client(self, remote: str) -> Any:
        from speech_hand_cli.param_command import ParameterClient

        with self.lock:
            if remote not in self.clients:
                self.clients[remote] = ParameterClient(self.node, remote, SERVICE_TIMEOUT_S,
                                                       spin=False)
            return self.clients[remote]

    def _fitting_names(self, remote: str) -> list[str]:
        client = self._client(remote)
        return [n for n in client.names() if is_fitting(remote, n)]

    def _values(self, remote: str, names: list[str]) -> list[Any]:
        """Foxglove Parameters with the node's current values."""
        from speech_hand_cli.param_command import python_value

        out = []
        for name, value in zip(names, self._client(remote).values(names), strict=True):
            if value.type != 0:
                out.append(to_foxglove(f"{remote}.{name}", python_value(value), value.type))
        return out

    def on_get_parameters(self, client: Any, param_names: list[str],
                          request_id: str | None = None) -> list[Any]:
        """The requested fitting parameters (all of them for an empty request)."""
        from speech_hand_cli.graph_cli import GraphCliError

        wanted: dict[str, list[str]] = {}
        if not param_names:
            from speech_hand_cli.graph_cli import visible_nodes

            running = visible_nodes(self.node)  # a node not running would cost a timeout
            for remote in (r for r in FITTING_PARAMETERS if r in running):
                try:
                    wanted[remote] = self._fitting_names(remote)
                except GraphCliError as err:
                    print(f"[view] {err}", file=sys.stderr, flush=True)
        for full in param_names:
            try:
                remote, name = split_name(full)
            except ValueError:
                continue
            if is_fitting(remote, name):
                wanted.setdefault(remote, []).append(name)
        out = []
        for remote, names in wanted.items():
            try:
                out += self._values(remote, names) if names else []
            except GraphCliError as err:
                print(f"[view] {err}", file=sys.stderr, flush=True)
        if self.token is not None and not self.read_only and (
                not param_names or TOKEN_PARAMETER in param_names):
            out.append(to_foxglove(TOKEN_PARAMETER, "", 4))
        return out

    def on_set_parameters(self, client: Any, parameters: list[Any],
                          request_id: str | None = None) -> list[Any]:
        """Send each set to its node; a refusal is an error status with the node's reason."""
        from rcl_interfaces.msg import Parameter as ParameterMsg

        from speech_hand_cli.graph_cli import GraphCliError
        from speech_hand_cli.param_command import parameter_value

        out = []
        for p in parameters:
            if p.name == TOKEN_PARAMETER:
                self._authorize(client, p.get_value())
                continue
            status_id = f"param:{p.name}"
            reason = self.may_write(client)
            try:
                remote, name = split_name(p.name)
                if reason is None and not is_fitting(remote, name):
                    reason = "not one of the fitting parameters this view sets"
                if reason is not None:
                    self.refuse(f"setting {p.name}", reason, client, status_id)
                else:
                    pc = self._client(remote)
                    current = pc.values([name])
                    value = coerce(p.get_value(), current[0].type if current else 0)
                    msg = ParameterMsg(name=name, value=parameter_value(value, str(value)))
                    result = pc.call(pc.client.set_parameters([msg])).results[0]
                    if result.successful:
                        print(f"[view] client {client.id} set {p.name} = {value!r}",
                              file=sys.stderr, flush=True)
                        if self.server is not None:
                            self.server.remove_status([status_id])
                    else:
                        self.refuse(f"setting {p.name}", result.reason or "refused by the node",
                                    client, status_id)
                out += self._values(remote, [name])
            except (ValueError, GraphCliError) as err:
                self.refuse(f"setting {p.name}", str(err), client, status_id)
        return out

    def _authorize(self, client: Any, given: Any) -> None:
        if self.read_only:
            self.refuse("the token", "this view was started with --read-only", client,
                        "token")
        elif self.token is None:
            pass  # loopback: nothing to unlock
        elif isinstance(given, str) and secrets.compare_digest(given, self.token):
            self.authorized.add(client.id)
            print(f"[view] client {client.id} gave the token: setting and publishing allowed",
                  file=sys.stderr, flush=True)
            if self.server is not None:
                self.server.remove_status(["token"])
        else:
            self.refuse("the token", "wrong token", client, "token")

    # --- client publish ------------------------------------------------------------
    def on_client_advertise(self, client: Any, channel: Any) -> None:
        """Remember what the client's channel carries."""
        self.client_channels[(client.id, channel.id)] = channel

    def on_client_unadvertise(self, client: Any, client_channel_id: int) -> None:
        """Forget the channel."""
        self.client_channels.pop((client.id, client_channel_id), None)

    def on_message_data(self, client: Any, client_channel_id: int, data: bytes) -> None:
        """A test gesture: validated, then published on /hand/trajectory."""
        channel = self.client_channels.get((client.id, client_channel_id))
        topic = channel.topic if channel is not None else "an unknown channel"
        what = f"publishing on {topic}"
        reason = self.may_write(client)
        if reason is None and topic != TRAJECTORY_TOPIC:
            reason = f"only {TRAJECTORY_TOPIC} can be published"
        if reason is None and channel.encoding != "json":
            reason = f"encoding {channel.encoding!r}: the view takes json"
        values: list[float] = []
        if reason is None:
            try:
                values = gesture_from_json(data)
            except ValueError as err:
                reason = str(err)
        if reason is not None:
            self.refuse(what, reason, client, "publish")
            return
        from std_msgs.msg import Float32MultiArray

        with self.lock:
            if self.publisher is None:
                self.publisher = self.node.create_publisher(
                    Float32MultiArray, TRAJECTORY_TOPIC, trajectory_qos())
        self.publisher.publish(Float32MultiArray(data=values))
        print(f"[view] client {client.id} published the gesture {values} on "
              f"{TRAJECTORY_TOPIC}", file=sys.stderr, flush=True)
        if self.server is not None:
            self.server.remove_status(["publish"])


def coerce(value: Any, ros_type: int) -> Any:
    """A JSON value as the type the parameter has (JSON has one number type)."""
    if ros_type == 3 and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if ros_type == 8 and isinstance(value, list):
        return [float(v) if isinstance(v, int) and not isinstance(v, bool) else v
                for v in value]
    return value


def to_foxglove(name: str, value: Any, ros_type: int) -> Any:
    """A foxglove Parameter, doubles marked so 1.0 does not travel as an integer."""
    from foxglove import Parameter, ParameterType

    if ros_type == 3:
        value = float(value)
        return Parameter(name, value=value if math.isfinite(value) else None,
                         type=ParameterType.Float64)
    if ros_type == 8:
        return Parameter(name, value=[float(v) for v in value],
                         type=ParameterType.Float64Array)
    return Parameter(name, value=value)
