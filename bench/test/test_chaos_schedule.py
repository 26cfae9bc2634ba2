"""The chaos soak's schedules (``bench/chaos_soak.py``) without a graph: the emulated bus
swaps the hand_sim kills for NACK windows and leaves the sim schedules as they were."""

import chaos_soak


def kinds(schedule) -> list[tuple[str, str]]:
    return [(f.kind, f.node) for f in schedule]


def test_the_short_sim_schedule_is_every_kind_once_and_kills_hand_sim():
    schedule = chaos_soak.make_schedule(1.5, 3, short=True)
    assert {f.kind for f in schedule} == set(chaos_soak.KINDS)
    assert ("sigkill", "hand_sim") in kinds(schedule)


def test_the_emulated_bus_nacks_a_chip_instead_of_killing_hand_sim():
    short = chaos_soak.make_schedule(1.5, 3, short=True, bus="emulated")
    assert {f.kind for f in short} == set(chaos_soak.EMULATED_KINDS)
    assert all(f.node != "hand_sim" for f in short)
    nacks = [f for f in short if f.kind == "i2c_nack"]
    assert len(nacks) == 1 and nacks[0].count in chaos_soak.I2C_CHIPS
    assert 1.0 <= nacks[0].duration_s <= 3.0
    long = chaos_soak.make_schedule(3, 2, bus="emulated")
    first_round = long[:12]
    chips = {chaos_soak.I2C_CHIPS[f.count][:3] for f in first_round if f.kind == "i2c_nack"}
    assert chips == {"dac", "adc"}  # a DAC and an ADC early in every round
    assert {f.node for f in long if f.kind in ("sigkill", "sigterm")} == {
        "audio_capture", "traj_cnn", "hand_driver"}


def test_the_short_sim_schedule_of_seed_3_is_the_one_the_test_always_ran():
    # the emulated option draws its own numbers after the sim ones: seeds keep meaning
    assert kinds(chaos_soak.make_schedule(1.5, 3, short=True)) == [
        ("cpu_burn", ""), ("bad_audio", "traj_cnn"), ("foreign_traj", "hand_driver"),
        ("sigterm", "audio_capture"), ("sigterm", "traj_cnn"), ("sigkill", "traj_cnn"),
        ("sigstop", "traj_cnn"), ("sigkill", "hand_sim")]
    assert chaos_soak.graph_nodes("emulated") == ("audio_capture", "traj_cnn", "hand_driver")


def test_two_hosts_add_a_link_outage_and_keep_the_one_host_schedules():
    short = chaos_soak.make_schedule(1.5, 3, short=True, hosts="two")
    assert {f.kind for f in short} == set(chaos_soak.TWO_HOST_KINDS)
    links = [f for f in short if f.kind == "link_down"]
    assert len(links) == 1 and 1.0 <= links[0].duration_s <= 10.0
    long = chaos_soak.make_schedule(10, 4, hosts="two")
    assert sum(f.kind == "link_down" for f in long) >= 2  # one in every round
    assert {f.node for f in long if f.kind == "sigkill"} == set(chaos_soak.NODES)
    assert not any(f.kind == "link_down" for f in chaos_soak.make_schedule(10, 4))


def test_two_hosts_refuse_the_emulated_bus_and_a_machine_without_namespaces(
        tmp_path, monkeypatch, capsys):
    from script_runner import run_main
    from speech_hand_tests import netns

    out = tmp_path / "soak"
    argv = ["chaos_soak.py", "--hosts", "two", "--out", str(out)]
    monkeypatch.delenv(chaos_soak.HOSTS_ENV, raising=False)
    assert run_main(chaos_soak, [*argv, "--bus", "emulated"], monkeypatch) == 2
    assert "--hosts two runs the simulated hand" in capsys.readouterr().err
    monkeypatch.setattr(netns, "unavailable_reason", lambda: "this test run is not root")
    assert run_main(chaos_soak, argv, monkeypatch) == 2
    assert "needs network namespaces: this test run is not root" in capsys.readouterr().err
    assert not out.with_suffix(".json").exists()
