"""`speech-hand view`: a WebSocket client sees the graph's channels and their messages,
sets parameters and publishes a gesture only as the token and --read-only allow."""

from __future__ import annotations

import json
import re
import socket
import struct
import sys
import time

import pytest

pytest.importorskip("rclpy")
pytest.importorskip("foxglove")
from rclpy.serialization import deserialize_message  # noqa: E402
from speech_hand_tests.processes import ManagedProcess, node_process, wait_for  # noqa: E402
from speech_hand_tests.ws_client import FoxgloveClient, MessageData  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_view_streams_joint_states_urdf_and_tf_to_a_websocket_client(tmp_path):
    from rosbags.typesys import Stores, get_typestore
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String

    sim = node_process("hand_sim", "hand_sim_node", tmp_path, "hand_sim",
                       ros_args=["-p", "rate_hz:=50.0"])
    port = free_port()
    view = ManagedProcess([sys.executable, "-m", "speech_hand_cli.cli", "view", "--port",
                           str(port), "--http-port", "0"], tmp_path, "view")
    client = None
    try:
        assert wait_for(lambda: re.search(r"ws://127\.0\.0\.1:\d+", view.output()), 60), (
            view.output())
        client = FoxgloveClient("127.0.0.1", port)
        topics = ["/hand/joint_states", "/tf", "/robot_description"]
        assert client.wait_for_channels(topics, 60), (client.channels, view.output())
        assert client.server_info is not None
        joints = client.channel_for("/hand/joint_states")
        assert (joints["schemaName"], joints["encoding"], joints["schemaEncoding"]) == (
            "sensor_msgs/msg/JointState", "cdr", "ros2msg")
        assert "float64[] position" in joints["schema"]
        assert client.channel_for("/tf")["schemaName"] == "tf2_msgs/msg/TFMessage"
        subs = {1: joints["id"], 2: client.channel_for("/tf")["id"],
                3: client.channel_for("/robot_description")["id"]}
        client.subscribe(subs)
        got: dict[int, list[bytes]] = {1: [], 2: [], 3: []}
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (
                len(got[1]) >= 20 and len(got[2]) >= 20 and got[3]):
            frame = client.poll()
            if isinstance(frame, MessageData) and frame.subscription_id in got:
                got[frame.subscription_id].append(frame.payload)
        assert all(got.values()), {k: len(v) for k, v in got.items()}

        state = deserialize_message(got[1][-1], JointState)
        assert list(state.name) == ["thumb", "index", "middle", "ring", "pinky"]
        urdf = deserialize_message(got[3][-1], String).data
        assert '<robot name="speech_hand">' in urdf and '<joint name="index"' in urdf
        store = get_typestore(Stores.ROS2_JAZZY)
        tf = store.deserialize_cdr(got[2][-1], "tf2_msgs/msg/TFMessage")
        frames = {(t.header.frame_id, t.child_frame_id): t for t in tf.transforms}
        assert ("palm", "index_1") in frames and ("index_2", "index_3") in frames
        # the transforms are the URDF's joints at the positions of the same joint state
        from hand_bringup.hand_model import transforms

        states = {(m.header.stamp.sec, m.header.stamp.nanosec): m for m in (
            deserialize_message(d, JointState) for d in got[1])}
        tfs = [store.deserialize_cdr(d, "tf2_msgs/msg/TFMessage") for d in got[2]]
        matched = [(t, states[(t.transforms[0].header.stamp.sec,
                               t.transforms[0].header.stamp.nanosec)])
                   for t in tfs if (t.transforms[0].header.stamp.sec,
                                    t.transforms[0].header.stamp.nanosec) in states]
        assert matched, "no /tf message carries the stamp of a joint state received"
        tf, state = matched[-1]
        expected = {(e.parent, e.child): e for e in transforms(
            dict(zip(state.name, state.position, strict=True)))}
        for t in tf.transforms:
            e = expected[(t.header.frame_id, t.child_frame_id)]
            r = t.transform.rotation
            assert (r.x, r.y, r.z, r.w) == pytest.approx(e.rotation)
    finally:
        if client is not None:
            client.close()
        view.stop()
        sim.stop()


def _ops(client: FoxgloveClient, wanted: set[str], timeout_s: float = 30.0,
         reply_to: str | None = None) -> list[dict]:
    """JSON operations of the kinds in ``wanted`` until one of each or the timeout;
    with ``reply_to``, only the parameterValues answering that request id."""
    got: list[dict] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not wanted <= {o["op"] for o in got}:
        try:
            frame = client.poll()
        except TimeoutError:
            continue
        if not isinstance(frame, dict) or frame.get("op") not in wanted:
            continue
        if reply_to is not None and frame["op"] == "parameterValues" and (
                frame.get("id") != reply_to):
            continue
        got.append(frame)
    return got


def _set(client: FoxgloveClient, name: str, value, type_: str | None = None) -> str:
    p = {"name": name, "value": value, **({"type": type_} if type_ else {})}
    request = f"set-{time.monotonic_ns()}"
    client.send_json({"op": "setParameters", "parameters": [p], "id": request})
    return request


def _publish(client: FoxgloveClient, values) -> None:
    client.send_json({"op": "advertise", "channels": [{
        "id": 7, "topic": "/hand/trajectory", "encoding": "json",
        "schemaName": "std_msgs/msg/Float32MultiArray"}]})
    client.send_frame(0x2, b"\x01" + struct.pack("<I", 7) + json.dumps({"data": values}).encode())


def _view(tmp_path, name: str, *args: str) -> tuple[ManagedProcess, int]:
    port = free_port()
    view = ManagedProcess([sys.executable, "-m", "speech_hand_cli.cli", "view", "--port",
                           str(port), "--http-port", "0", *args], tmp_path, name)
    assert wait_for(lambda: "page on http://" in view.output(), 60), view.output()
    return view, port


def test_view_sets_parameters_through_the_node_and_needs_the_token_off_loopback(tmp_path):
    driver = node_process("hand_driver", "hand_driver_node", tmp_path, "hand_driver")
    sim = node_process("hand_sim", "hand_sim_node", tmp_path, "hand_sim")
    views: list[ManagedProcess] = []
    clients: list[FoxgloveClient] = []
    try:
        # loopback: no token; a set reaches the node, a refusal carries the node's reason
        view, port = _view(tmp_path, "view_local")
        views.append(view)
        client = FoxgloveClient("127.0.0.1", port)
        clients.append(client)
        info = _ops(client, {"serverInfo"})[0]
        assert {"parameters", "clientPublish"} <= set(info["capabilities"]), info
        name = "/hand_driver.limits.max"
        values: list[dict] = []
        assert wait_for(lambda: values.extend(
            _ops(client, {"parameterValues"}, 5) if not client.send_json(
                {"op": "getParameters", "parameterNames": [name], "id": "g"}) else [])
            or any(p["name"] == name for v in values for p in v["parameters"]), 60), (
            values, view.output())
        request = _set(client, name, [1.0, 1.0, 1.0, 0.8, 1.0], "float64_array")
        reply = _ops(client, {"parameterValues"}, reply_to=request)
        assert reply[-1]["parameters"] == [{"name": name, "type": "float64_array",
                                            "value": [1.0, 1.0, 1.0, 0.8, 1.0]}], reply
        request = _set(client, name, [1.0, 1.0, 1.0, 1.0, 2.0], "float64_array")
        got = _ops(client, {"status", "parameterValues"}, reply_to=request)
        status = next(o for o in got if o["op"] == "status")
        assert status["id"] == f"param:{name}" and "is not each in [0, 1]" in status["message"]
        values_op = next(o for o in got if o["op"] == "parameterValues")
        assert values_op["parameters"][0]["value"] == [1.0, 1.0, 1.0, 0.8, 1.0]
        # a gesture outside [0, 1] is refused with the reason, never clamped
        _publish(client, [0.0, 0.0, 0.0, 0.0, 1.5])
        status = _ops(client, {"status"})[0]
        assert status["id"] == "publish" and "must lie in [0, 1]" in status["message"]
        view.stop()

        # another interface: nothing is written until the client gives the printed token
        view, port = _view(tmp_path, "view_lan", "--host", "0.0.0.0")
        views.append(view)
        token = re.search(r"\?token=(\S+)", view.output()).group(1)
        client = FoxgloveClient("127.0.0.1", port)
        clients.append(client)
        _set(client, name, [1.0] * 5, "float64_array")
        status = _ops(client, {"status"})[0]
        assert "wrong or missing token" in status["message"], status
        _set(client, "view.token", "not-the-token")
        assert "wrong token" in _ops(client, {"status"})[0]["message"]
        _set(client, "view.token", token)
        assert wait_for(lambda: "gave the token" in view.output(), 30), view.output()
        request = _set(client, name, [1.0] * 5, "float64_array")
        reply = _ops(client, {"parameterValues"}, reply_to=request)
        assert reply[-1]["parameters"][0]["value"] == [1.0] * 5, reply
        out = view.output()
        assert "refused setting /hand_driver.limits.max from client" in out
        assert "wrong or missing token" in out and "wrong token" in out
        view.stop()

        # --read-only: no clientPublish, and no set even with a token
        view, port = _view(tmp_path, "view_ro", "--host", "0.0.0.0", "--read-only")
        views.append(view)
        assert "?token=" not in view.output()
        client = FoxgloveClient("127.0.0.1", port)
        clients.append(client)
        info = _ops(client, {"serverInfo"})[0]
        assert "clientPublish" not in info["capabilities"], info
        _set(client, name, [0.5] * 5, "float64_array")
        assert "--read-only" in _ops(client, {"status"})[0]["message"]
    finally:
        for c in clients:
            c.close()
        for v in views:
            v.stop()
        driver.stop()
        sim.stop()


def test_foxglove_ws_protocol_client_needs_the_sdk_subprotocol(tmp_path):
    """Foxglove's own npm client (web/probe.mjs): foxglove.sdk.v1 streams, v1 gets 400."""
    import shutil
    from pathlib import Path

    web = Path(__file__).resolve().parents[2] / "web"
    if shutil.which("node") is None or not (web / "node_modules" / "@foxglove").is_dir():
        pytest.skip("node or web/node_modules missing (make web installs them): "
                    "the @foxglove/ws-protocol client check is skipped")
    import subprocess

    sim = node_process("hand_sim", "hand_sim_node", tmp_path, "hand_sim",
                       ros_args=["-p", "rate_hz:=50.0"])
    driver = node_process("hand_driver", "hand_driver_node", tmp_path, "hand_driver")
    view, port = _view(tmp_path, "view")
    try:
        assert wait_for(lambda: "streaming /hand/joint_states" in view.output(), 60)
        out = subprocess.run(["node", "probe.mjs", f"ws://127.0.0.1:{port}", "60"], cwd=web,
                             capture_output=True, text=True, timeout=200, check=True).stdout
        legacy, sdk = (json.loads(line) for line in out.splitlines()[-2:])
        assert legacy["subprotocol"] == "foxglove.websocket.v1"
        assert legacy["handshake"] == "HTTP 400", legacy
        assert sdk["handshake"].startswith("101"), sdk
        assert {"parameters", "clientPublish"} <= set(sdk["capabilities"]), sdk
        assert sdk["messages"]["/tf"] >= 10 and sdk["messages"]["/hand/joint_states"] >= 10
        assert sdk["decoded"]["/hand/joint_states"] == "names thumb,index,middle,ring,pinky"
        assert "is not each in [0, 1]" in sdk["refusal"], sdk
    finally:
        view.stop()
        driver.stop()
        sim.stop()
