"""The hand's URDF: JointState names, calibration limits, and the transforms they imply."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
from hand_bringup.hand_model import (
    FINGERS,
    ROOT_LINK,
    calibration_limits,
    joints,
    transforms,
    urdf_xml,
)
from node_common.hand_graph import FINGER_NAMES

PACKAGE = Path(__file__).resolve().parents[1]
EXAMPLE_BOARD = PACKAGE.parent / "hand_driver" / "config" / "board_example.yaml"


def _rotate(q, v):
    x, y, z, w = q
    u = np.array([x, y, z])
    v = np.asarray(v, dtype=float)
    return v + 2.0 * np.cross(u, np.cross(u, v) + w * v)


def fingertip(finger: str, position: float) -> np.ndarray:
    """The tip of ``finger`` in the palm frame, by chaining the transforms."""
    chain = {t.child: t for t in transforms({finger: position})}
    links = [f"{finger}_{k}" for k in (1, 2, 3)]
    lengths = [j.xyz[2] for j in joints() if j.mimic_of == finger] + [0.02]
    point = np.array([0.0, 0.0, lengths[-1]])
    for link in reversed(links):
        t = chain[link]
        point = _rotate(t.rotation, point) + np.array(t.translation)
    return point


def test_the_shipped_urdf_is_generated_from_the_example_boards_calibration():
    shipped = (PACKAGE / "urdf" / "speech_hand.urdf").read_text()
    assert shipped == urdf_xml(calibration_limits(EXAMPLE_BOARD)), (
        "regenerate it: python src/hand_bringup/hand_bringup/hand_model.py")


def test_named_joints_are_the_joint_state_names_with_calibration_limits():
    limits = {"thumb": (0.0, 0.85), "index": (0.1, 1.0)}
    robot = ET.fromstring(urdf_xml(limits))
    named = {j.get("name"): j for j in robot.iter("joint") if j.find("mimic") is None}
    assert tuple(named) == FINGERS == tuple(FINGER_NAMES)
    assert float(named["thumb"].find("limit").get("upper")) == 0.85
    assert float(named["index"].find("limit").get("lower")) == 0.1
    assert float(named["pinky"].find("limit").get("upper")) == 1.0
    links = {link.get("name") for link in robot.iter("link")}
    children = {j.find("child").get("link") for j in robot.iter("joint")}
    assert links - children == {ROOT_LINK}  # one tree, rooted at the palm
    for j in robot.iter("joint"):
        mimic = j.find("mimic")
        if mimic is not None:
            assert mimic.get("joint") in FINGERS
            mult = float(mimic.get("multiplier"))
            finger = mimic.get("joint")
            lo, hi = limits.get(finger, (0.0, 1.0))
            assert math.isclose(float(j.find("limit").get("upper")), hi * mult, rel_tol=1e-5)


def test_an_open_finger_is_straight_and_a_closed_one_curls_to_the_palm_side():
    open_tip = fingertip("index", 0.0)
    closed_tip = fingertip("index", 1.0)
    assert open_tip[1] == 0.0 and open_tip[2] > 0.17  # straight up from the palm
    assert closed_tip[2] < open_tip[2] - 0.05 and closed_tip[1] > 0.02  # curled to +y
    # Out of range is clamped to the joint limits, like the model itself.
    assert np.allclose(fingertip("index", 3.0), closed_tip)


def test_the_closed_thumb_swings_across_the_palm():
    assert fingertip("thumb", 1.0)[0] < fingertip("thumb", 0.0)[0] - 0.02
