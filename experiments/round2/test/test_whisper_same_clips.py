"""The same-clip comparison's clip records and table, without data."""

import pathlib

import whisper_peer
import whisper_same_clips as same


def test_a_clip_is_named_as_the_peer_names_it_and_gets_the_peers_kind():
    assert same.clip_key(pathlib.Path("/d/speech_commands_real/tree/ab_nohash_0.wav")) == (
        "speech_commands_real", "tree/ab_nohash_0.wav")
    assert same.bench_clip("speech_commands_real", "tree/ab_nohash_0.wav").kind == "sc_unknown"
    assert same.bench_clip("heldout_tts", "banana/x.wav").kind == "everyday"
    assert same.bench_clip("heldout_tts", "two/x.wav").kind == "moving"


def test_both_systems_are_scored_by_the_benchs_summary_in_one_table():
    clips = [same.bench_clip("speech_commands_real", r) for r in
             ("two/a.wav", "two/b.wav", "tree/c.wav", "off/d.wav")]
    ours = whisper_peer.summarise(clips, ["two", None, "three", "off"])
    peer = whisper_peer.summarise(clips, ["two", "two", None, None])
    text = same.table({"lever": "x", "peer": "p.json", "clips_shared": 4,
                       "clips_not_in_the_cv_sets": 0,
                       "sets": {"real": {"ours": ours, "whisper_no_prompt": peer}}})
    rows = [line for line in text.splitlines() if line.startswith("| real")]
    assert rows[0].startswith("| real | ours | 50.0 % (2) |") and "100.0 % (1) | n/a |" in rows[0]
    assert rows[1].startswith("| real | whisper_no_prompt | 100.0 % (2) |")
    assert "0.0 % (1)" in rows[1]
