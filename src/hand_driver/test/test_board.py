import copy
import errno

import pytest
from hand_driver.board import AmplifierMap, HandBoards, board_from_mapping, load_board
from hand_driver.errors import HandDriverError
from hand_sim.emulated_i2c import DEFAULT_WIRING, EmulatedHandRig
from hand_sim.plant import FirstOrderHand

CHANNEL_INDEX = {"A": 0, "B": 1, "C": 2, "D": 3}


def test_example_board_is_wired_like_the_emulated_rig(board):
    assert board.bus == 1
    for finger, wiring in zip(board.fingers, DEFAULT_WIRING, strict=True):
        assert board.dac_addresses[finger.dac] == wiring.dac_address
        assert CHANNEL_INDEX[finger.dac_channel] == wiring.dac_channel
        assert board.adc_addresses[finger.adc] == wiring.adc_address
        assert finger.adc_channel == wiring.adc_channel
        assert finger.polarity == wiring.polarity
        assert finger.calibration.sensor_points_v == (wiring.sensor_open_v,
                                                      wiring.sensor_closed_v)


@pytest.mark.parametrize(("edit", "message"), [
    (lambda d: d["fingers"].pop("ring"), "missing \\['ring'\\]"),
    (lambda d: d["fingers"]["index"].update(dac_channel="A"), "share channel A of dac0"),
    (lambda d: d["fingers"]["index"].update(adc_channel=0), "share channel 0 of adc0"),
    (lambda d: d["dac"]["chips"].update(dac1=0x48), "share an I2C address"),
    (lambda d: d["dac"]["chips"].update(dac1=0x20), "0x0C..0x0F"),
    (lambda d: d["adc"]["chips"].update(adc1=0x50), "0x48..0x4B"),
    (lambda d: d["fingers"]["thumb"].update(dac="dac9"), "dac9"),
    (lambda d: d["fingers"]["thumb"].update(polarity=2), "polarity"),
    (lambda d: d["adc"].update(full_scale_v=2.048), "full scale"),
    (lambda d: d["adc"].update(data_rate_sps=100), "data rate"),
    (lambda d: d["amplifier"].update(zero_code=40000), "reduce span_code"),
    (lambda d: d.update(relax_command=2.0), "relax_command"),
    (lambda d: d.update(colour="red"), "unknown top-level"),
    (lambda d: d["io"].update(retries=3), "unknown key"),
    (lambda d: d["io"].update(retry_backoff_s=1.0), "stalls the loop"),
])
def test_bad_board_files_are_rejected_with_the_fix(board_document, edit, message):
    document = board_document
    edit(document)
    with pytest.raises(HandDriverError, match=message):
        board_from_mapping(document, source="board.yaml")


def test_missing_board_file_names_the_path(tmp_path):
    with pytest.raises(HandDriverError, match="absent.yaml"):
        load_board(str(tmp_path / "absent.yaml"))


def test_amplifier_map_is_bipolar_around_midscale_and_never_leaves_its_span():
    amp = AmplifierMap(zero_code=32768, span_code=32767)
    assert amp.code(0.0) == 32768
    assert amp.code(1.0) == 65535 and amp.code(-1.0) == 1
    assert amp.code(0.5, polarity=-1) == 32768 - 16384
    assert amp.code(7.0) == 65535 and amp.code(-7.0) == 1
    assert amp.command(amp.code(0.3)) == pytest.approx(0.3, abs=1 / 32767)


def test_initialise_sets_the_reference_relaxes_and_reads_back(board, rig):
    hand_boards = HandBoards(board, rig.bus, sleep=lambda s: None)
    hand_boards.initialise()
    frames = [t.wire_bytes() for t in rig.bus.transfers]
    assert (0x18, 0x70, 0x00, 0x00) in frames and (0x1A, 0x70, 0x00, 0x00) in frames
    assert rig.commands() == (0.0,) * 5
    assert hand_boards.last_codes == (32768,) * 5
    assert hand_boards.health().level == "ok"


def test_initialise_catches_a_readback_that_differs(board, rig):
    rig.dacs[0x0C].read_block = lambda register, length: [0x12, 0x34]
    with pytest.raises(HandDriverError, match="read back 4660 after writing 32768"):
        HandBoards(board, rig.bus, sleep=lambda s: None).initialise()


def test_write_commands_writes_the_datasheet_frames_in_range(boards, rig):
    codes = boards.write_commands([0.5, -0.5, 1.0, -1.0, 0.25])
    assert codes == (49152, 16384, 65535, 1, 24576)  # pinky: polarity -1
    frames = [t.wire_bytes() for t in rig.bus.transfers]
    assert frames == [
        (0x18, 0x31, 49152 >> 8, 49152 & 0xFF),
        (0x18, 0x32, 16384 >> 8, 16384 & 0xFF),
        (0x18, 0x34, 0xFF, 0xFF),
        (0x18, 0x38, 0x00, 0x01),
        (0x1A, 0x31, 24576 >> 8, 24576 & 0xFF),
    ]
    assert rig.commands() == pytest.approx((0.5, -0.5, 1.0, -1.0, 0.25), abs=1e-4)


def test_commands_outside_the_range_are_clipped_not_written_raw(boards):
    codes = boards.write_commands([5.0, -5.0, 1e9, -1e9, 1.0000001])
    assert all(1 <= c <= 65535 for c in codes)
    assert codes[:4] == (65535, 1, 65535, 1)


def test_nan_commands_are_rejected_before_anything_is_written(boards, rig):
    with pytest.raises(HandDriverError, match=r"\['ring'\].*nothing was written"):
        boards.write_commands([0.1, 0.1, 0.1, float("nan"), 0.1])
    with pytest.raises(HandDriverError, match="need 5 commands"):
        boards.write_commands([0.1] * 4)
    assert rig.bus.transfers == []


def test_read_positions_returns_calibrated_positions(board):
    truth = [0.0, 0.2, 0.5, 0.8, 1.0]
    rig = EmulatedHandRig(plant=FirstOrderHand(positions=truth))
    hand_boards = HandBoards(board, rig.bus, sleep=lambda s: None)
    positions = hand_boards.read_positions()
    assert positions == pytest.approx(truth, abs=1e-4)  # 16-bit ADC: 125 uV steps
    assert hand_boards.last_sensor_v[4] == pytest.approx(0.41, abs=1e-3)  # reversed sensor


def test_relax_writes_the_relax_command_to_every_finger(boards, rig):
    boards.write_commands([1.0] * 5)
    boards.relax()
    assert rig.commands() == (0.0,) * 5


# --- faults -------------------------------------------------------------------------------
def test_persistent_nack_raises_after_the_bounded_attempts(boards, rig):
    rig.bus.inject_nack(0x0C)
    with pytest.raises(HandDriverError) as info:
        boards.write_commands([0.5] * 5)
    message = str(info.value)
    assert "no acknowledge" in message and "0x0c" in message and "errno 121" in message
    attempts = [t for t in rig.bus.transfers if t.address == 0x0C]
    assert len(attempts) == boards.board.io.attempts_per_transfer
    assert all(t.error == errno.EREMOTEIO for t in attempts)
    health = boards.health()
    assert health.level == "error" and health.consecutive_failed_calls == 1
    assert health.errors_by_chip == {"dac0": 3}


def test_a_transient_nack_is_retried_and_reported_as_a_warning(boards, rig):
    rig.bus.inject_nack(0x0C, transfers=1)
    boards.write_commands([0.5] * 5)
    assert rig.commands() == pytest.approx((0.5,) * 5, abs=1e-4)
    health = boards.health()
    assert health.retries == 1 and health.level == "warn"
    assert health.key_values()["retries"] == "1"
    boards.write_commands([0.5] * 5)
    assert boards.health().level == "ok"


def test_stuck_bus_surfaces_as_a_driver_error_within_the_retry_budget(boards, rig):
    rig.bus.inject_timeout()
    with pytest.raises(HandDriverError, match="bus timeout"):
        boards.read_positions()
    io = boards.board.io
    assert len(rig.bus.transfers) <= io.attempts_per_transfer + io.retry_budget_per_cycle


def test_retry_budget_is_shared_by_the_fingers_of_one_call(board_document, rig):
    document = board_document
    document["io"].update(attempts_per_transfer=5, retry_budget_per_cycle=2)
    tight = HandBoards(board_from_mapping(document), rig.bus, sleep=lambda s: None)
    rig.bus.inject_nack(0x0C, transfers=2)  # thumb uses both retries
    rig.bus.inject_nack(0x0D, transfers=1)  # pinky then has none left
    with pytest.raises(HandDriverError, match="pinky"):
        tight.write_commands([0.1] * 5)
    assert tight.health().retries == 2


def test_a_conversion_that_never_finishes_becomes_a_driver_error(boards, rig):
    rig.adcs[0x48].stall_conversions()
    with pytest.raises(HandDriverError, match="position read of thumb.*conversion"):
        boards.read_positions()


def test_a_stuck_adc_at_full_scale_is_reported_not_read_as_a_position(boards, rig):
    rig.adcs[0x49].stick_conversion(0x7FFF)
    with pytest.raises(HandDriverError, match="pinky's sensor reads 4.096 V"):
        boards.read_positions()
    assert boards.health().implausible_readings == boards.board.io.attempts_per_transfer


def test_relax_still_reaches_the_other_chip_when_one_fails(boards, rig):
    boards.write_commands([0.8] * 5)
    rig.bus.inject_nack(0x0C)
    with pytest.raises(HandDriverError, match="relax failed on 4 finger"):
        boards.relax()
    assert rig.commands()[4] == 0.0  # pinky's DAC at 0x0D was relaxed


def test_boards_recover_when_the_fault_clears(boards, rig):
    rig.bus.inject_timeout()
    for _ in range(3):
        with pytest.raises(HandDriverError):
            boards.read_positions()
    assert boards.health().consecutive_failed_calls == 3
    rig.bus.clear_faults()
    assert boards.read_positions() == pytest.approx((0.0,) * 5, abs=1e-4)
    health = boards.health()
    assert health.consecutive_failed_calls == 0 and health.failed_calls == 3
    assert health.level == "ok" and "answering" in health.message


def test_initialise_fails_clearly_when_a_chip_is_absent(board):
    rig = EmulatedHandRig()
    del rig.bus.chips[0x49]
    with pytest.raises(HandDriverError, match="adc1 \\(0x49"):
        HandBoards(board, rig.bus, sleep=lambda s: None).initialise()


def test_loading_the_board_file_twice_gives_equal_descriptions(board, board_document):
    assert board_from_mapping(board_document, source=board.source) == copy.deepcopy(board)


def test_opening_a_bus_that_does_not_exist_names_the_fix(board_document):
    board_document["bus"] = 250
    board = board_from_mapping(board_document, source="board.yaml")
    with pytest.raises(HandDriverError, match=r"/dev/i2c-250 does not exist.*enable the I2C"):
        HandBoards.open(board)


def test_read_positions_converts_on_both_adcs_at_once(boards, rig):
    boards.sleeps.clear()
    boards.read_positions()
    first_round = [t.wire_bytes() for t in rig.bus.transfers[:2]]
    assert first_round == [(0x90, 0x01, 0xC3, 0xE3), (0x92, 0x01, 0xC3, 0xE3)]  # AIN0 on both
    # initialise() read once already: 4 + 4 conversions on adc0, 1 + 1 on adc1
    assert rig.adcs[0x48].conversions_started == 8 and rig.adcs[0x49].conversions_started == 2
    conversion_waits = [s for s in boards.sleeps if s == pytest.approx(1 / 860)]
    assert len(conversion_waits) == 4  # four rounds for the 4 + 1 layout, not five


@pytest.mark.parametrize(("edit", "message"), [
    (lambda d: d["fingers"]["ring"].update(adc_channel="two"), "fingers.ring"),
    (lambda d: d["fingers"]["ring"]["calibration"].update(open_v="low"), "calibration of ring"),
    (lambda d: d["fingers"]["ring"].update(calibration=[0.4, 2.9]), "must be a mapping"),
    (lambda d: d.update(bus="one"), "board.yaml"),
])
def test_malformed_values_become_driver_errors_naming_the_entry(board_document, edit, message):
    edit(board_document)
    with pytest.raises(HandDriverError, match=message):
        board_from_mapping(board_document, source="board.yaml")
