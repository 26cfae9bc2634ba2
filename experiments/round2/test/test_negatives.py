"""Round 2e's word lists, voice groups and rule, without the corpora."""

import pathlib

import negatives
import numpy as np
from traj_cnn.datasets import word_lists
from traj_cnn.datasets.speech_commands import Clip
from traj_cnn.datasets.synth import UNKNOWN_WORDS
from traj_cnn.training.embedding_training import ClipSet


def test_near_words_are_sound_neighbours_of_training_words_only():
    training = ["shoe", "wan", "ones", "zeros", "offed", "banana", "free", "throw", "tomato"]
    near = negatives.near_words(training, {"tomato"})
    assert {"shoe", "wan", "throw"} <= set(near)  # one phoneme from two / one / three
    assert not {"ones", "zeros", "offed"} & set(near)  # a command plus s/es/ed
    assert "free" not in near  # already an UNKNOWN_WORDS word of synth_commands
    assert not {"banana", "tomato"} & set(near)


def test_the_extra_words_are_new_training_words():
    training, heldout = word_lists.split_dictionary()
    more = negatives.broad_more_words(training)
    assert len(more) == negatives.BROAD_MORE
    broad = negatives.broad_words(training)
    assert len(broad) == negatives.BROAD_WORDS and not set(more) & broad
    assert not set(more) & set(heldout)
    near = set(negatives.near_words(training, broad))
    assert near and not near & (set(heldout) | set(UNKNOWN_WORDS) | broad)
    # the lists make_training_corpora.sh reads are these
    for name, words in (("synth_neg_broad", more), ("synth_neg_near", sorted(near))):
        assert (negatives.WORD_LISTS / f"{name}.txt").read_text().split() == words


def clip_set(speakers: list[str]) -> ClipSet:
    clips = [Clip(pathlib.Path(f"/x/{i}.wav"), "bed", s, "all")
             for i, s in enumerate(speakers)]
    return ClipSet(clips, np.zeros((1, len(clips), 96, 16), np.float16),
                   np.ones(len(clips), bool))


def test_an_extra_clip_joins_its_voices_group_and_a_new_voice_is_never_validated():
    groups = negatives.extra_groups(clip_set(["a", "b", "c"]), clip_set(["b", "z", "a"]),
                                    np.array([0, 3, 1]))
    assert groups.tolist() == [3, -1, 0]


def pooled(right: float, sc_fired: int, tts_fired: int) -> dict:
    """Counts: ``right`` per cent of 1,000 moving commands, FA per mille of 1,000."""
    return {"moving_right": round(10 * right), "moving": 1000, "sc_fired": sc_fired,
            "sc": 1000, "tts_fired": tts_fired, "tts": 1000}


def test_the_rule_measures_every_offset_against_the_shipped_models_counts():
    grid = {"shipped": pooled(85, 5, 20), "0.0": pooled(84, 3, 12), "0.5": pooled(86, 4, 14),
            "1.0": pooled(88, 5, 18), "1.5": pooled(90, 6, 23), "2.0": pooled(92, 9, 24),
            "3.0": pooled(94, 12, 30)}
    assert negatives.choose(grid) == "1.5"  # 2.0 raises the SC rate by 0.4 points
    # within 0.5 points of the best: the shipped model first
    assert negatives.choose({**grid, "0.5": pooled(85.2, 4, 14), "1.0": pooled(85, 5, 20),
                             "1.5": pooled(85.4, 5, 20)}
                            ) == "shipped"
    # nothing within the false-activation rise: the shipped model
    worse = {b: pooled(95, 9, 40) for b in grid}
    assert negatives.choose({**worse, "shipped": pooled(85, 5, 20)}) == "shipped"
