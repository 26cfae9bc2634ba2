"""The word's-end latency bench: its stream, matching and verdicts, without a node."""

import argparse

import numpy as np
import pytest
import word_end_latency as bench
from script_runner import run_main


def test_the_stream_places_every_clip_after_the_lead_in_and_a_gap_apart():
    clips = [np.full(16000, 1000.0), np.full(8000, -1000.0)]
    audio, spans = bench.build_stream(clips, 1.0, 0)
    lead = int(bench.LEAD_IN_S * bench.RATE_HZ)
    assert spans == [(lead, lead + 16000), (lead + 32000, lead + 40000)]
    assert audio.dtype == np.int16 and audio.size == lead + 16000 + 16000 + 8000 + 16000
    assert np.all(audio[spans[1][0]:spans[1][1]] == -1000)
    # the quiet is noise at the clip's own floor (a constant 1000: its floor is 1000)
    assert np.sqrt(np.mean(audio[:lead].astype(float) ** 2)) == pytest.approx(1000, rel=0.05)


def test_clips_every_vocabulary_word_first_then_others_up_to_the_limit():
    words = ["on", "left", "off", "up", "down", "three"]
    picked = bench.pick_clips(words, {"on", "off", "three"}, 4, 0)
    assert len(picked) == 4
    assert {0, 2, 5} <= set(picked)
    assert picked == bench.pick_clips(words, {"on", "off", "three"}, 4, 0)  # seeded


def test_each_clip_gets_its_own_event_and_the_trajectory_after_it():
    events = [{"speech_start": 10.1, "speech_end": 10.6, "decided": 10.9, "decision": "command",
               "nearest": "on", "published": [1.0, 1.0, 1.0, 1.0, 1.0]},
              {"speech_start": 20.2, "speech_end": 20.5, "decided": 20.8,
               "decision": "uncertain_relaxed", "nearest": "one", "published": [0.0] * 5}]
    arrivals = [(10.905, [1.0] * 5), (20.806, [0.0] * 5)]
    matched = bench.match_utterances([(10.0, 11.0), (20.0, 21.0), (30.0, 31.0)], events,
                                     arrivals)
    assert matched[0]["trajectory_at"] == 10.905 and matched[1]["trajectory_at"] == 20.806
    assert matched[2] is None
    vocabulary = {"on", "one", "off"}
    assert bench.judge("on", matched[0], vocabulary) == "right"
    assert bench.judge("one", matched[1], vocabulary) == "wrong"
    assert bench.judge("one", None, vocabulary) == "missed"
    assert bench.judge("off", matched[1], vocabulary) == "right"  # relaxed: right
    assert bench.judge("left", matched[0], vocabulary) == "fired"
    assert bench.judge("left", None, vocabulary) == "quiet"
    assert bench.percentiles([0.1, 0.2, 0.3])["p50_ms"] == pytest.approx(200.0)


def test_a_late_trajectory_belongs_to_another_utterance():
    events = [{"speech_start": 10.1, "speech_end": 10.6, "decided": 10.9, "decision": "command",
               "nearest": "on", "published": [1.0] * 5}]
    matched = bench.match_utterances([(10.0, 11.0)], events, [(12.0, [1.0] * 5)])
    assert matched[0]["trajectory_at"] is None


@pytest.mark.parametrize("text", ["5:250", "100:6000", "abc", "20:250:250", "20:250:-1",
                                  "20:250:160:1"])
def test_a_config_outside_the_nodes_ranges_is_refused(text):
    with pytest.raises(argparse.ArgumentTypeError):
        bench.Config.parse(text)


def test_a_config_names_its_early_commit():
    assert bench.Config.parse("20:250") == bench.Config(20.0, 250.0, 0.0)
    assert "early commit 160 ms" in bench.Config.parse("20:250:160").name
    assert "no early commit" in bench.Config.parse("100:250").name


def test_bad_arguments_are_refused_before_any_work(tmp_path, monkeypatch, capsys):
    out = tmp_path / "r"
    argv = ["word_end_latency.py", "--clips", "0", "--out", str(out)]
    assert run_main(bench, argv, monkeypatch) == 2
    assert "--clips must be positive" in capsys.readouterr().err
    assert not out.with_suffix(".json").exists()


def test_latency_is_split_by_how_the_utterance_ended_and_for_moving_commands():
    def clip(word, start, end, arrived):
        return {"word": word, "event": {"speech_start": start, "speech_end": end,
                                        "trajectory_at": arrived}}

    per_clip = [clip("two", 0.0, 0.5, 0.8), clip("off", 1.0, 1.4, 1.7),
                clip("on", 2.0, 3.0, 3.05), {"word": "zero", "event": None}]
    split = bench.by_ending(per_clip)
    assert split["hangover_ended"]["n"] == 2 and split["cut_at_limit"]["n"] == 1
    moving = split["moving_commands_hangover_ended"]
    assert moving["n"] == 1 and moving["p50_ms"] == pytest.approx(300.0)
