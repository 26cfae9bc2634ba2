"""`speech-hand view`: a WebSocket client sees the graph's channels and their messages."""

from __future__ import annotations

import re
import socket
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
    view = ManagedProcess([sys.executable, "-m", "hand_bringup.cli", "view", "--port",
                           str(port)], tmp_path, "view")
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
