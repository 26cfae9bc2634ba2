"""Checks on the real Speech Commands subset in ../shared (skipped where it is absent)."""

import collections
import pathlib

import pytest
from traj_cnn.datasets.speech_commands import SpeechCommandsFolder

REAL_DATA = pathlib.Path(__file__).resolve().parents[3].parent / "shared" / "data" / \
    "speech_commands_real"

pytestmark = pytest.mark.skipif(
    not REAL_DATA.is_dir(),
    reason=f"real Speech Commands subset not found at {REAL_DATA} (only in the dev checkout)")


def test_real_subset_reads_with_a_speaker_disjoint_split():
    folder = SpeechCommandsFolder(REAL_DATA)
    assert len(folder.clips) == 2307
    assert not folder.uses_official_lists
    splits_of_speaker = collections.defaultdict(set)
    for clip in folder.clips:
        splits_of_speaker[clip.speaker].add(clip.split)
    assert len(splits_of_speaker) == 176
    assert all(len(splits) == 1 for splits in splits_of_speaker.values())
    sizes = collections.Counter(clip.split for clip in folder.clips)
    # The salted hash spreads this subset (drawn from one official split) as asked.
    assert sizes["training"] > 0.7 * len(folder.clips)
    assert sizes["validation"] > 100 and sizes["testing"] > 100
    assert folder.word_counts()["zero"] == 44


def test_real_background_noise_is_six_long_recordings():
    noises = SpeechCommandsFolder(REAL_DATA).background_noise()
    assert len(noises) == 6
    assert all(noise.size >= 16000 * 30 for noise in noises)
