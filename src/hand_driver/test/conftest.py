from pathlib import Path

import pytest
import yaml
from hand_driver.board import HandBoards, load_board
from hand_sim.emulated_i2c import EmulatedHandRig

pytest.register_assert_rewrite("driver_testing")  # its checks fail as a test's do

EXAMPLE_BOARD = Path(__file__).resolve().parents[1] / "config" / "board_example.yaml"


@pytest.fixture
def board():
    return load_board(str(EXAMPLE_BOARD))


@pytest.fixture
def board_document():
    """The example board file as a fresh dict, to edit in tests."""
    return yaml.safe_load(EXAMPLE_BOARD.read_text())


@pytest.fixture
def rig():
    return EmulatedHandRig()


@pytest.fixture
def boards(board, rig):
    """HandBoards on the emulated rig, initialised, with a log of the sleeps it asked for."""
    sleeps: list[float] = []
    hand_boards = HandBoards(board, rig.bus, sleep=sleeps.append)
    hand_boards.initialise()
    hand_boards.sleeps = sleeps
    rig.bus.clear_log()
    return hand_boards


@pytest.fixture
def probe(request):
    """The test module's ``Probe`` (its test-side ROS nodes), closed after the test."""
    p = request.module.Probe()
    yield p
    p.close()
