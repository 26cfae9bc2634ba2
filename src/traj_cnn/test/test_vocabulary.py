import numpy as np
import pytest
from traj_cnn.errors import TrajCnnError
from traj_cnn.runtime.vocabulary import (
    FINGER_NAMES,
    Vocabulary,
    default_vocabulary_path,
    load_vocabulary,
)

DEFAULT = {
    "zero": [1, 1, 1, 1, 1], "one": [1, 0, 1, 1, 1], "two": [1, 0, 0, 1, 1],
    "three": [1, 0, 0, 0, 1], "four": [1, 0, 0, 0, 0], "five": [0, 0, 0, 0, 0],
    "on": [0.7, 0.8, 0.8, 0.8, 0.8], "off": [0, 0, 0, 0, 0],
}


def test_packaged_default_is_the_projects_vocabulary():
    assert default_vocabulary_path().is_file()
    vocabulary = load_vocabulary()
    assert vocabulary.words == tuple(DEFAULT)
    for word, values in DEFAULT.items():
        np.testing.assert_allclose(vocabulary.trajectory(word), values)
    assert FINGER_NAMES == ("thumb", "index", "middle", "ring", "pinky")


def test_unknown_word_relaxes_the_hand():
    vocabulary = load_vocabulary()
    trajectory = vocabulary.trajectory("banana")
    assert trajectory.dtype == np.float32
    np.testing.assert_array_equal(trajectory, np.zeros(5))
    assert not vocabulary.is_command("banana")
    assert not vocabulary.is_command("off")
    assert vocabulary.is_command("on")


def test_nearest_word_and_its_distance():
    vocabulary = load_vocabulary()
    word, distance = vocabulary.nearest(np.array([0.9, 0.1, 0.95, 1.0, 1.0]))
    assert word == "one"
    assert distance == pytest.approx(np.sqrt(0.01 + 0.01 + 0.0025))
    assert vocabulary.nearest(np.zeros(5)) == ("five", 0.0)


def test_trajectory_is_a_copy():
    vocabulary = load_vocabulary()
    vocabulary.trajectory("zero")[:] = 0
    np.testing.assert_array_equal(vocabulary.trajectory("zero"), np.ones(5))


def test_yaml_booleans_as_words_are_refused_with_the_fix(tmp_path):
    path = tmp_path / "vocabulary.yaml"
    path.write_text("words:\n  on: [1, 1, 1, 1, 1]\n")
    with pytest.raises(TrajCnnError, match="quote keys"):
        load_vocabulary(path)


@pytest.mark.parametrize("words, message", [
    ({"grip": [1, 1, 1]}, "one per finger"),
    ({"grip": [1, 1, 1, 1, 2]}, "outside"),
    ({}, "no words"),
])
def test_bad_vocabularies_name_the_fix(words, message):
    with pytest.raises(TrajCnnError, match=message):
        Vocabulary(words)


def test_missing_file_and_wrong_finger_order(tmp_path):
    with pytest.raises(TrajCnnError, match="does not exist"):
        load_vocabulary(tmp_path / "nope.yaml")
    path = tmp_path / "v.yaml"
    path.write_text("fingers: [index, thumb, middle, ring, pinky]\nwords: {grip: [1,1,1,1,1]}\n")
    with pytest.raises(TrajCnnError, match="order"):
        load_vocabulary(path)


def test_dict_round_trip():
    vocabulary = load_vocabulary()
    assert Vocabulary.from_dict(vocabulary.to_dict()) == vocabulary
