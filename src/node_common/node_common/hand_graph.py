"""The graph's contract in one place: the finger order and every topic's name.

Topic names are absolute, in every node and tool: the graph is one hand, and a second
hand is a second ROS domain (or a remap, ``-r /hand/trajectory:=/left/hand/trajectory``),
not a namespace that would silently split a node from the topics it expects. This module
imports no ROS, so the plain maths modules (plant, PID, vocabulary) share it too; the QoS
each topic is published with is in :mod:`node_common.graph_qos`.
"""

from __future__ import annotations

# Thumb to pinky: the order of every five-element finger array the graph carries.
FINGER_NAMES: tuple[str, ...] = ("thumb", "index", "middle", "ring", "pinky")

AUDIO_TOPIC = "/audio/chunks"
TRAJECTORY_TOPIC = "/hand/trajectory"
UTTERANCE_TOPIC = "/traj_cnn/utterance"
MOTOR_COMMAND_TOPIC = "/hand/motor_command"
JOINT_STATES_TOPIC = "/hand/joint_states"
CONTROLLER_STATE_TOPIC = "/hand/controller_state"
DIAGNOSTICS_TOPIC = "/diagnostics"
