"""The speech-hand graph for a full ROS 2 install: `ros2 launch hand_bringup speech_hand.launch.py`.

The same nodes, shared parameter file and choices as `speech-hand launch` (which stands
in for launch_ros where only the PyPI wheels exist):

  ros2 launch hand_bringup speech_hand.launch.py source:=file file:=/path/commands.wav
  ros2 launch hand_bringup speech_hand.launch.py source:=mic device:=usb-mic backend:=i2c

Arguments: params_file, source (mic|file), file, device, backend (sim|i2c), model; an
empty one leaves the parameter file's value. robot_state_publisher (when installed)
publishes /tf of the hand's URDF (share/hand_bringup/urdf/speech_hand.urdf) from
/hand/joint_states, so RViz and Foxglove draw the hand moving.
"""

import argparse
import os

from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch_ros.actions import Node
from node_common.hand_graph import JOINT_STATES_TOPIC

CHOICES = {
    "source": "audio source: mic or file ('' = the parameter file's)",
    "file": "WAV file, folder or list for source:=file",
    "device": "microphone device name or index",
    "backend": "hand_driver backend: sim or i2c ('' = the parameter file's)",
    "model": "traj_cnn checkpoint ('' = the shipped model)",
}


def _nodes(context):
    """The graph's nodes with the overrides the arguments ask for (speech-hand launch's)."""
    from hand_bringup.launch_command import backend_of, overrides_from_args

    conf = {name: context.launch_configurations.get(name, "") for name in CHOICES}
    args = argparse.Namespace(
        source=conf["source"] or None, file=conf["file"] or None,
        device=conf["device"] or None, backend=conf["backend"] or None,
        model=conf["model"] or None, no_realtime=False, loop=False, param=[])
    params = context.launch_configurations["params_file"]
    overrides = overrides_from_args(args)
    actions = [
        Node(package="audio_capture", executable="audio_capture_node", name="audio_capture",
             parameters=[params, overrides.get("audio_capture", {})], output="screen"),
        Node(package="traj_cnn", executable="traj_cnn_node", name="traj_cnn",
             parameters=[params, overrides.get("traj_cnn", {})], output="screen"),
        Node(package="hand_driver", executable="hand_driver_node", name="hand_driver",
             parameters=[params, overrides.get("hand_driver", {})], output="screen"),
    ]
    if backend_of(params, overrides) == "sim":
        actions.append(Node(package="hand_sim", executable="hand_sim_node", name="hand_sim",
                            parameters=[params, overrides.get("hand_sim", {})],
                            output="screen"))
    try:
        get_package_share_directory("robot_state_publisher")
    except PackageNotFoundError:
        return actions
    urdf = os.path.join(get_package_share_directory("hand_bringup"), "urdf", "speech_hand.urdf")
    with open(urdf) as f:
        description = f.read()
    actions.append(Node(package="robot_state_publisher", executable="robot_state_publisher",
                        name="robot_state_publisher",
                        parameters=[{"robot_description": description}],
                        remappings=[("joint_states", JOINT_STATES_TOPIC)], output="screen"))
    return actions


def generate_launch_description() -> LaunchDescription:
    """The graph's nodes from one parameter file; hand_sim only with the sim backend."""
    default_params = os.path.join(
        get_package_share_directory("hand_bringup"), "config", "speech_hand.yaml")
    return LaunchDescription([
        DeclareLaunchArgument("params_file", default_value=default_params,
                              description="shared ros__parameters file of the graph"),
        *[DeclareLaunchArgument(name, default_value="", description=text)
          for name, text in CHOICES.items()],
        OpaqueFunction(function=_nodes),
    ])
