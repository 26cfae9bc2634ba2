"""Round 2j's cost rule and its shared word vector, without the corpora."""

import numpy as np
import shared_word


def _counts(right, sc, tts):
    return {"moving_right": right, "moving": 100, "sc_fired": sc, "sc": 1000,
            "tts_fired": tts, "tts": 1000}


def test_only_cheap_modes_are_chosen_and_the_reference_when_none_passes():
    names = shared_word.candidates()
    assert names[0] == shared_word.REFERENCE and all(
        n.split("|")[0] in shared_word.CHEAP for n in names[1:])
    pooled = {n: _counts(80, 10, 10) for n in shared_word.reported()}
    pooled[shared_word.REFERENCE] = _counts(90, 10, 10)
    assert shared_word.choose(pooled) == "g2first|0.0"  # passes; ties go to the first
    for name in names[1:]:
        pooled[name] = _counts(95, 20, 10)  # every cheap one fires 1 point more
    assert shared_word.choose(pooled) == shared_word.REFERENCE


def test_a_shared_vector_mixes_one_grids_maps_with_the_others_vector():
    table = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]], np.float32)
    e, p = shared_word.EVAL, shared_word.PAIR
    logits = {(e, e): np.array([[5.0, 0, 0]]), (p, p): np.array([[0, 5.0, 0]]),
              (p, e): np.array([[5.0, 0, 0]]), (e, p): np.array([[0, 5.0, 0]])}
    first = shared_word.outputs(logits, table, "g2first", 0.0)
    newest = shared_word.outputs(logits, table, "g2newest", 0.0)
    both = shared_word.outputs(logits, table, "g2", 0.0)
    assert first[0, 0] > 0.9 and newest[0, 1] > 0.9
    np.testing.assert_allclose(both[0, 0], both[0, 1], atol=1e-6)
