"""Round 2h's spans, candidates and two-grid inputs, without the corpora."""

import pathlib

import instant_span
import numpy as np
import pytest
from scipy.io import wavfile
from traj_cnn.datasets.speech_commands import Clip
from traj_cnn.runtime.embedding_feature import place_clip
from traj_cnn.runtime.speech_embedding import load_wheel_front_end
from traj_cnn.runtime.utterance_detector import DetectorConfig
from traj_cnn.training.embedding_training import CACHE_FRAMES, ClipSet, EmbeddingCache


@pytest.fixture(scope="module")
def front_end():
    return load_wheel_front_end()


def _word_clip(tmp_path: pathlib.Path) -> Clip:
    rng = np.random.default_rng(0)
    t = np.arange(16000) / 16000.0
    wave = 20 * rng.standard_normal(16000)
    wave[4000:11000] += 6000 * np.sin(2 * np.pi * 300 * t[4000:11000])
    path = tmp_path / "one" / "a_nohash_0.wav"
    path.parent.mkdir()
    wavfile.write(path, 16000, wave.astype(np.int16))
    return Clip(path, "one", "a", "all")


def test_instant_spans_are_the_same_streams_cut_at_the_instant(front_end, tmp_path):
    clip = _word_clip(tmp_path)
    bank = [np.random.default_rng(1).standard_normal(48000) * 30]
    grid = EmbeddingCache(front_end, None, bank, 0, False)
    instant = instant_span.InstantSpans(front_end, None, bank, 0, False)
    wave = wavfile.read(clip.path)[1].astype(np.float64)
    np.testing.assert_array_equal(
        instant.spans([clip], 0)[0],
        place_clip(wave, CACHE_FRAMES, DetectorConfig(), grid_offset=0)[0])
    for variant in (1, 2):
        at_grid, at_instant = grid.spans([clip], variant)[0], instant.spans([clip], variant)[0]
        assert at_grid.size == at_instant.size
        # the grid's span ends g samples before the instant's, on the same stream
        shifts = [g for g in range(1280)
                  if np.array_equal(at_grid[g:], at_instant[:at_instant.size - g])]
        assert shifts, "the grid's span is not the instant's stream shifted by < 80 ms"
    assert instant._key([clip], 1) != grid._key([clip], 1)
    with pytest.raises(ValueError, match="at the instant"):
        instant.spans([clip], 1, grid_offset=640)


def test_the_reference_first_then_both_modes_at_every_offset():
    names = instant_span.candidates()
    assert names[0] == instant_span.REFERENCE == "shipped|1.0"
    assert len(names) == len(set(names)) == 1 + 2 * len(instant_span.OFFSETS)


def test_both_grids_share_the_instants_word_vector():
    clips = [Clip(pathlib.Path(f"/x/{i}.wav"), "one", "s", "all") for i in range(2)]
    vectors = np.ones((1, 2, 4), np.float16)
    at_instant = ClipSet(clips, np.zeros((3, 2, 96, 16), np.float16), np.zeros(2, bool),
                         np.concatenate([vectors, 2 * vectors, 3 * vectors]))
    pair = ClipSet(clips, np.full((1, 2, 96, 16), 5, np.float16), np.zeros(2, bool),
                   np.zeros((1, 2, 4), np.float16))
    mixed = instant_span.pair_map(at_instant, pair)
    np.testing.assert_array_equal(mixed.maps, pair.maps)
    np.testing.assert_array_equal(mixed.word_vectors, vectors)
