"""`speech-hand record`: finding the word, the Speech Commands layout, atomic resumable takes,
the model's vocabulary, everyday words apart, the level meter and the re-take key."""

from __future__ import annotations

import argparse
import io
import os
import subprocess
import sys
import wave
from pathlib import Path

import numpy as np
import pytest
from audio_capture.record_command import (
    DEFAULT_WORDS,
    LevelMeter,
    RecordingSession,
    add_arguments,
    everyday_words,
    level_warning,
    others_folder,
    run,
    speaker_token,
)
from audio_capture.utterance_trim import centred_clip, find_speech

RATE = 16000
# `speech-hand record` without the dispatcher (owned by speech_hand_cli).
RECORD = ("import argparse, sys\n"
          "from audio_capture import record_command as rc\n"
          "p = argparse.ArgumentParser(); rc.add_arguments(p)\n"
          "sys.exit(rc.run(p.parse_args(sys.argv[1:])))\n")


def take_with_word(seconds: float, word_at_s: float, word_s: float = 0.4, seed: int = 0,
                   rate: int = RATE) -> np.ndarray:
    """Room noise at -60 dBFS with a -12 dBFS 'word' (a tone burst with a short pause)."""
    rng = np.random.default_rng(seed)
    audio = rng.standard_normal(int(seconds * rate)) * 32768 * 10 ** (-60 / 20)
    start, n = int(word_at_s * rate), int(word_s * rate)
    t = np.arange(n) / rate
    burst = 32768 * 10 ** (-12 / 20) * np.sqrt(2) * np.sin(2 * np.pi * 440 * t)
    burst[n // 2 : n // 2 + int(0.05 * rate)] = 0.0  # a 50 ms closure inside the word
    audio[start : start + n] += burst
    return np.clip(np.round(audio), -32768, 32767).astype(np.int16)


def read_wav(path) -> tuple[np.ndarray, tuple[int, int, int]]:
    with wave.open(str(path), "rb") as w:
        params = (w.getnchannels(), w.getsampwidth(), w.getframerate())
        return np.frombuffer(w.readframes(w.getnframes()), dtype="<i2"), params


def energy_centre_s(clip: np.ndarray) -> float:
    power = clip.astype(float) ** 2
    return float((power * np.arange(clip.size)).sum() / power.sum() / RATE)


def test_the_word_is_found_whole_despite_a_pause_inside_it():
    span = find_speech(take_with_word(2.0, 0.7), RATE)
    assert span is not None
    assert abs(span.start / RATE - 0.7) < 0.02 and abs(span.end / RATE - 1.1) < 0.02
    assert span.snr_db > 40


def test_silence_and_a_click_hold_no_word():
    assert find_speech(take_with_word(2.0, 0.5, word_s=0.0), RATE) is None
    assert find_speech(take_with_word(2.0, 0.5, word_s=0.02), RATE) is None  # 20 ms click


def test_the_loudest_word_wins_over_a_cut_off_one_at_the_edge():
    audio = take_with_word(2.0, 1.2) // 4 + take_with_word(2.0, 0.0, word_s=0.15, seed=1) // 8
    span = find_speech(audio, RATE)
    assert span is not None and abs(span.start / RATE - 1.2) < 0.02


def test_the_clip_is_one_second_of_the_recording_centred_on_the_word():
    audio = take_with_word(2.0, 0.7)
    clip = centred_clip(audio, find_speech(audio, RATE), RATE)
    assert clip.size == RATE and abs(energy_centre_s(clip) - 0.5) < 0.02
    assert np.array_equal(clip, audio[int(0.4 * RATE) : int(1.4 * RATE)])  # noise kept


def test_a_word_near_the_end_gets_the_last_second_and_a_short_take_is_padded():
    late = take_with_word(2.0, 1.5)
    assert np.array_equal(centred_clip(late, find_speech(late, RATE), RATE), late[-RATE:])
    short = take_with_word(0.5, 0.05)
    padded = centred_clip(short, find_speech(short, RATE), RATE)
    assert padded.size == RATE and not padded[:4000].any() and not padded[-4000:].any()
    assert np.array_equal(padded[4000:-4000], short)


def test_speaker_tokens_are_stable_hex_and_ignore_case():
    assert speaker_token("Alice ") == speaker_token("alice")
    assert speaker_token("alice") != speaker_token("bob")
    assert len(speaker_token("alice")) == 8 and int(speaker_token("alice"), 16) >= 0


class FakeMicrophone:
    """Returns takes with the word at varying places; can fail or be interrupted."""

    def __init__(self, interrupt_on: int | None = None, silent_on: tuple[int, ...] = ()):
        self.calls = 0
        self.interrupt_on = interrupt_on
        self.silent_on = silent_on

    def __call__(self, seconds: float) -> np.ndarray:
        self.calls += 1
        if self.calls == self.interrupt_on:
            raise KeyboardInterrupt
        word_s = 0.0 if self.calls in self.silent_on else 0.4
        return take_with_word(seconds, 0.3 + 0.2 * (self.calls % 4), word_s, seed=self.calls)


def session(tmp_path, capture, words=("on", "off"), takes=2) -> RecordingSession:
    said: list[str] = []
    return RecordingSession(tmp_path, "alice", list(words), takes, capture, 2.0,
                            prompt=said.append, say=said.append)


def test_takes_are_written_in_the_speech_commands_layout(tmp_path):
    written = session(tmp_path, FakeMicrophone()).run()
    token = speaker_token("alice")
    assert sorted(p.relative_to(tmp_path).as_posix() for p in written) == [
        f"off/{token}_nohash_0.wav", f"off/{token}_nohash_1.wav",
        f"on/{token}_nohash_0.wav", f"on/{token}_nohash_1.wav"]
    for path in written:
        clip, params = read_wav(path)
        assert params == (1, 2, RATE) and clip.size == RATE
        assert abs(energy_centre_s(clip) - 0.5) < 0.06
    assert not [p for p in tmp_path.rglob("*") if p.name.endswith(".tmp")]


def test_a_take_without_a_word_is_recorded_again(tmp_path):
    capture = FakeMicrophone(silent_on=(1,))
    written = session(tmp_path, capture, words=("on",), takes=1).run()
    assert len(written) == 1 and capture.calls == 2


def test_an_interrupted_session_keeps_its_takes_and_a_rerun_continues(tmp_path):
    with pytest.raises(KeyboardInterrupt):
        session(tmp_path, FakeMicrophone(interrupt_on=4)).run()
    token = speaker_token("alice")
    assert sorted(p.name for p in (tmp_path / "on").iterdir()) == [
        f"{token}_nohash_0.wav", f"{token}_nohash_1.wav"]
    assert [p.name for p in (tmp_path / "off").iterdir()] == [f"{token}_nohash_0.wav"]
    capture = FakeMicrophone()
    rerun = session(tmp_path, capture, takes=3).run()
    assert sorted(p.relative_to(tmp_path).as_posix() for p in rerun) == [
        f"off/{token}_nohash_1.wav", f"off/{token}_nohash_2.wav", f"on/{token}_nohash_2.wav"]
    assert capture.calls == 3


def test_record_command_on_the_alsa_microphone(tmp_path, fifo_microphone):
    # The device plays a word every 1.5 s at its default 44.1 kHz; a 2 s take always
    # holds one whole word.
    device_rate = 44100
    word = take_with_word(1.5, 0.5, rate=device_rate, seed=3)
    mic = fifo_microphone(device_rate, np.tile(word, 20))
    mic.play()
    out = tmp_path / "words"
    result = subprocess.run(
        [sys.executable, "-c", RECORD, "--out", str(out), "--speaker", "bob", "--words", "on,off",
         "--takes", "1", "--device", "filemic", "--no-prompt", "--pause-s", "0"],
        capture_output=True, text=True, timeout=60, env={**os.environ, **mic.env})
    assert result.returncode == 0, result.stdout + result.stderr
    token = speaker_token("bob")
    word_energy = float((take_with_word(1.5, 0.5, seed=3).astype(float) ** 2).sum())
    for word_name in ("on", "off"):
        clip, params = read_wav(out / word_name / f"{token}_nohash_0.wav")
        assert params == (1, 2, RATE) and clip.size == RATE
        # The whole word is in the clip (centred unless the take began mid-way through
        # the device's word cycle, where the clip stops at the take's edge).
        span = find_speech(clip, RATE)
        assert span is not None and abs(span.length / RATE - 0.4) < 0.03, result.stdout
        assert 0.9 < float((clip.astype(float) ** 2).sum()) / word_energy < 1.1
    assert "at 44100 Hz" in result.stdout and "2 takes written" in result.stdout


def test_record_command_reports_a_missing_device_and_exits_1(tmp_path, fifo_microphone):
    mic = fifo_microphone(44100, np.zeros(0, dtype=np.int16))
    result = subprocess.run(
        [sys.executable, "-c", RECORD, "--out", str(tmp_path), "--device", "usb-mic"],
        capture_output=True, text=True, timeout=60, env={**os.environ, **mic.env})
    assert result.returncode == 1
    assert "device 'usb-mic' not found; available: 0 'filemic'" in result.stderr


def parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return parser.parse_args(list(argv))


def test_arguments_have_usable_defaults():
    args = parse()
    assert args.words.split(",") == list(DEFAULT_WORDS) and args.takes == 5
    assert args.others == 0 and args.others_out is None and args.model is None


def test_everyday_words_go_beside_out_unless_others_out_is_given():
    assert others_folder(Path("my_takes"), None) == Path("my_takes_others")
    assert others_folder(Path("data/my_takes/"), None) == Path("data/my_takes_others")
    assert others_folder(Path("my_takes"), Path("negatives")) == Path("negatives")


class TtyStream(io.StringIO):
    def isatty(self) -> bool:
        return True


def fake_microphone_opener(mic: FakeMicrophone, opened: list | None = None):
    """An ``open_capture`` for ``run``: the fake's takes, fed to the meter in 20 ms blocks."""

    def open_capture(device, input_rate, channels, channel_select, on_block=None):
        if opened is not None:
            opened.append(device)

        def capture(seconds: float) -> np.ndarray:
            audio = mic(seconds)
            for start in range(0, audio.size, 320):
                if on_block is not None:
                    on_block(audio[start : start + 320])
            return audio

        return capture, lambda: True, "0 'fake' at 16000 Hz"

    return open_capture


def checkpoint_words(path) -> list[str]:
    """The vocabulary stored in a checkpoint, read without traj_cnn's loader."""
    import torch

    return list(torch.load(path, map_location="cpu", weights_only=True)["vocabulary"])


def test_words_all_records_the_models_vocabulary_and_others_apart(tmp_path, capsys):
    from traj_cnn.datasets.word_lists import resembles_command
    from traj_cnn.runtime.checkpoint import default_model_path

    out = tmp_path / "my_takes"
    args = parse("--out", str(out), "--speaker", "alice", "--words", "all", "--takes", "1",
                 "--others", "3", "--others-takes", "2", "--no-prompt", "--pause-s", "0")
    assert run(args, open_capture=fake_microphone_opener(FakeMicrophone())) == 0
    vocabulary = checkpoint_words(default_model_path())
    token = speaker_token("alice")
    assert sorted(p.name for p in out.iterdir()) == sorted(vocabulary)
    for word in vocabulary:
        assert [p.name for p in (out / word).iterdir()] == [f"{token}_nohash_0.wav"]
    others = tmp_path / "my_takes_others"
    assert len(list(others.iterdir())) == 3
    for folder in others.iterdir():
        assert folder.name not in vocabulary and not resembles_command(folder.name, vocabulary)
        assert sorted(p.name for p in folder.iterdir()) == [
            f"{token}_nohash_0.wav", f"{token}_nohash_1.wav"]
    stdout = capsys.readouterr().out
    assert f"6 everyday-word takes written under {others}/<word>/" in stdout


def test_everyday_words_are_the_same_for_a_seed_and_never_commands():
    from traj_cnn.datasets.word_lists import resembles_command

    commands = ["on", "off", "peace", "grip"]
    drawn = everyday_words(40, 7, commands)
    assert len(drawn) == 40 and drawn == everyday_words(40, 7, commands)  # a rerun continues
    assert not [w for w in drawn if w in commands or resembles_command(w, commands)
                or resembles_command(w)]


def test_r_records_the_take_again_and_the_rejected_one_is_never_written(tmp_path):
    mic = FakeMicrophone()
    # Enter to record, r (record again), Enter to record, Enter (keep it).
    answers = iter(["", "r", "", ""])
    args = parse("--out", str(tmp_path), "--speaker", "alice", "--words", "on", "--takes", "1")
    assert run(args, open_capture=fake_microphone_opener(mic), ask=lambda _: next(answers)) == 0
    assert mic.calls == 2
    files = list(tmp_path.rglob("*"))
    assert [p.relative_to(tmp_path).as_posix() for p in files if p.is_file()] == [
        f"on/{speaker_token('alice')}_nohash_0.wav"]
    second = take_with_word(2.0, 0.3 + 0.2 * 2, seed=2)  # what the fake gave on its call 2
    clip, _ = read_wav(tmp_path / "on" / f"{speaker_token('alice')}_nohash_0.wav")
    assert np.array_equal(clip, centred_clip(second, find_speech(second, RATE), RATE))


def test_q_stops_the_session_and_keeps_the_takes_so_far(tmp_path, capsys):
    mic = FakeMicrophone()
    said: list[str] = []
    answers = iter(["", "q"])  # keep the first take, stop after the second
    recording = RecordingSession(tmp_path, "alice", ["on", "off"], 2, mic, 2.0,
                                 prompt=said.append, say=said.append,
                                 ask=lambda _: next(answers))
    written = recording.run()
    assert recording.stopped and mic.calls == 2 and not recording.skipped
    assert [p.relative_to(tmp_path).as_posix() for p in written] == [
        f"on/{speaker_token('alice')}_nohash_0.wav"]
    assert [p.name for p in tmp_path.rglob("*.wav")] == [written[0].name]


def test_the_meter_runs_only_on_a_terminal_and_each_take_reports_its_peak(tmp_path):
    for stream, live in ((TtyStream(), True), (io.StringIO(), False)):
        said: list[str] = []
        meter = LevelMeter(stream)
        capture, _, _ = fake_microphone_opener(FakeMicrophone())("", 0, 1, -1, meter.update)
        RecordingSession(tmp_path / str(live), "alice", ["on"], 1, capture, 2.0,
                         prompt=said.append, say=said.append, meter=meter).run()
        drawn = stream.getvalue()
        if live:
            assert drawn.count("\r") > 50 and "dBFS" in drawn and "level |" in drawn
            assert "\n" not in drawn and drawn.endswith("\r")  # one line, cleared at the end
        else:
            assert drawn == ""
        peaks = [float(s.split()[1]) for s in said if s.startswith("  peak ")]
        assert len(peaks) == 1 and -10.0 < peaks[0] < -8.0  # the -12 dBFS RMS tone's peak


def test_quiet_and_clipped_takes_are_warned_at_personalizes_levels(tmp_path):
    t = np.arange(RATE) / RATE
    tone = np.sin(2 * np.pi * 440 * t)
    assert level_warning(np.round(tone * 32768 * 10 ** (-12 / 20)).astype(np.int16)) is None
    quiet = level_warning(np.round(tone * 32768 * 10 ** (-35 / 20)).astype(np.int16))
    assert quiet is not None and quiet.startswith("too quiet: peak -35 dBFS")
    clipped = np.clip(np.round(tone * 40000), -32768, 32767).astype(np.int16)
    assert (level_warning(clipped) or "").startswith("clipped:")
    said: list[str] = []

    def loud(seconds: float) -> np.ndarray:
        return np.clip(take_with_word(seconds, 0.7).astype(np.int32) * 8, -32768, 32767
                       ).astype(np.int16)

    RecordingSession(tmp_path, "alice", ["on"], 1, loud, 2.0, prompt=said.append,
                     say=said.append).run()
    assert [s for s in said if s.startswith("  warning: clipped:")]


def test_the_level_thresholds_are_personalizes():
    from traj_cnn.training import personalization

    from audio_capture import record_command

    for name in ("QUIET_PEAK_DBFS", "CLIPPED_LEVEL", "CLIPPED_FRACTION"):
        assert getattr(record_command, name) == getattr(personalization, name), name


def test_record_imports_neither_torch_nor_traj_cnn():
    code = ("import sys, audio_capture.record_command\n"
            "sys.exit(' '.join(m for m in ('torch', 'traj_cnn') if m in sys.modules) or None)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 0, result.stderr


@pytest.mark.parametrize("argv", [
    ("--others", "-1"),
    ("--others", "2", "--others-takes", "0"),
    ("--words", "all", "--model", "missing.pt"),
    ("--model", "other.pt"),
    ("--others", "2", "--others-out", "OUT/_others"),
    ("--words", "on,Off!"),
])
def test_a_bad_value_is_one_line_and_exit_2(tmp_path, capsys, argv):
    opened: list = []
    argv = tuple(a.replace("OUT", str(tmp_path)).replace("missing.pt", str(tmp_path / "m.pt"))
                 for a in argv)
    args = parse("--out", str(tmp_path), "--speaker", "alice", *argv)
    assert run(args, open_capture=fake_microphone_opener(FakeMicrophone(), opened)) == 2
    err = capsys.readouterr().err
    assert err.startswith("speech-hand record: ") and err.count("\n") == 1, err
    assert not opened  # refused before the microphone is opened
    if "--model" in argv and "all" in argv:
        assert "m.pt does not exist" in err


def test_words_all_without_traj_cnn_is_one_line_and_exit_2(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "traj_cnn.errors", None)  # import fails, as when absent
    monkeypatch.setitem(sys.modules, "traj_cnn.datasets.word_lists", None)
    for option, named in ((("--words", "all"), "--words all"), (("--others", "2"), "--others")):
        args = parse("--out", str(tmp_path), "--speaker", "alice", *option)
        assert run(args, open_capture=fake_microphone_opener(FakeMicrophone())) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"speech-hand record: {named} needs traj_cnn"), err
        assert err.count("\n") == 1
