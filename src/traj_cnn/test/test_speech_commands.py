import collections

import numpy as np
import pytest
import scipy.io.wavfile
from traj_cnn.datasets.speech_commands import (
    SpeechCommandsFolder,
    load_clip,
    load_waveforms,
    speaker_of,
    which_split,
)
from traj_cnn.errors import TrajCnnError


def _write_layout(root, speakers=120, words=("yes", "zero", "on"), clips=2):
    silent = np.zeros(1600, dtype=np.int16)
    for word in words:
        (root / word).mkdir(parents=True, exist_ok=True)
        for speaker in range(speakers):
            for n in range(clips):
                scipy.io.wavfile.write(root / word / f"{speaker:08x}_nohash_{n}.wav", 16000, silent)
    return root


def test_speaker_is_the_part_before_nohash():
    assert speaker_of("0a7c2a8d_nohash_3.wav") == "0a7c2a8d"
    assert speaker_of("zero/0a7c2a8d_nohash_0.wav") == "0a7c2a8d"
    assert speaker_of("my_recording.wav") == "my_recording"


def test_speaker_split_never_puts_a_speaker_in_two_splits(tmp_path):
    folder = SpeechCommandsFolder(_write_layout(tmp_path), validation_percent=20,
                                  testing_percent=20)
    splits_of_speaker = collections.defaultdict(set)
    for clip in folder.clips:
        splits_of_speaker[clip.speaker].add(clip.split)
    assert len(splits_of_speaker) == 120
    assert all(len(splits) == 1 for splits in splits_of_speaker.values())
    shares = collections.Counter(next(iter(s)) for s in splits_of_speaker.values())
    assert set(shares) == {"training", "validation", "testing"}
    assert 0.1 < shares["validation"] / 120 < 0.3  # the percentages hold roughly


def test_split_is_deterministic_and_independent_of_the_word():
    first = which_split("deadbeef_nohash_0.wav", 10, 10)
    assert all(which_split(f"{w}/deadbeef_nohash_{n}.wav", 10, 10) == first
               for w in ("a", "b") for n in range(5))


def test_official_lists_are_honoured(tmp_path):
    root = _write_layout(tmp_path, speakers=4, clips=1)
    (root / "validation_list.txt").write_text("yes/00000000_nohash_0.wav\n")
    (root / "testing_list.txt").write_text("zero/00000001_nohash_0.wav\non/00000001_nohash_0.wav\n")
    folder = SpeechCommandsFolder(root)
    assert folder.uses_official_lists
    assert [c.relative_name for c in folder.split("validation")] == ["yes/00000000_nohash_0.wav"]
    assert sorted(c.relative_name for c in folder.split("testing")) == [
        "on/00000001_nohash_0.wav", "zero/00000001_nohash_0.wav"]
    assert len(folder.split("training")) == 12 - 3
    assert len(folder.split("all")) == 12


def test_background_noise_is_read_but_is_not_a_word(tmp_path):
    root = _write_layout(tmp_path, speakers=2, clips=1)
    (root / "_background_noise_").mkdir()
    noise = (np.random.default_rng(0).standard_normal(44100 * 2) * 1000).astype(np.int16)
    scipy.io.wavfile.write(root / "_background_noise_" / "hum.wav", 44100, noise)
    folder = SpeechCommandsFolder(root)
    assert "_background_noise_" not in folder.word_counts()
    [resampled] = folder.background_noise()
    assert resampled.size == 32000


def test_clips_are_prepared_to_one_second(tmp_path):
    root = _write_layout(tmp_path, speakers=1, clips=1, words=("yes",))
    folder = SpeechCommandsFolder(root)
    assert load_clip(folder.clips[0].path).shape == (16000,)
    waveforms = load_waveforms(list(folder.clips))
    assert waveforms.shape == (1, 16000) and waveforms.dtype == np.int16


def test_bad_folders_name_the_fix(tmp_path):
    with pytest.raises(TrajCnnError, match="does not exist"):
        SpeechCommandsFolder(tmp_path / "absent")
    with pytest.raises(TrajCnnError, match="no <word>"):
        SpeechCommandsFolder(tmp_path)
    root = _write_layout(tmp_path / "ok", speakers=1, clips=1, words=("yes",))
    with pytest.raises(TrajCnnError, match="unknown split"):
        SpeechCommandsFolder(root).split("dev")
    (root / "yes" / "broken.wav").write_bytes(b"not a wav")
    with pytest.raises(TrajCnnError, match="not a RIFF/WAVE file"):
        load_clip(root / "yes" / "broken.wav")
