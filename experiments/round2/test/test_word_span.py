"""The node-like set keeps the evaluation maps and takes the instant's word vectors."""

import pathlib

import numpy as np
import word_span
from traj_cnn.datasets.speech_commands import Clip
from traj_cnn.training.embedding_training import ClipSet


def test_the_node_like_set_has_the_grids_maps_and_the_instants_word_vectors():
    clips = [Clip(pathlib.Path(f"/x/{i}.wav"), "one", "s", "all") for i in range(3)]
    maps = np.arange(2 * 3 * 96 * 16, dtype=np.float16).reshape(2, 3, 96, 16)
    at_grid = ClipSet(clips, maps, np.zeros(3, bool), np.zeros((2, 3, 4), np.float16))
    at_instant = ClipSet(clips, maps[:1] + 1, np.zeros(3, bool), np.ones((1, 3, 4), np.float16))
    mixed = word_span.node_like(at_grid, at_instant)
    np.testing.assert_array_equal(mixed.maps, maps[:1])
    np.testing.assert_array_equal(mixed.word_vectors, np.ones((1, 3, 4)))
    assert mixed.words == at_grid.words
