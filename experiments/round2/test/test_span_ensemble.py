"""Round 2i's candidates and its means over (model, grid) posteriors, without corpora."""

import numpy as np
import span_ensemble as ensemble
from relaxed_offset import trajectories


def test_every_mode_at_every_offset_the_shipped_model_first():
    names = ensemble.candidates()
    assert names[0] == ensemble.REFERENCE == "g2|1.5"
    assert len(names) == len(set(names)) == len(ensemble.MODES) * len(ensemble.OFFSETS)


def test_each_mode_is_the_mean_of_its_models_and_grids():
    table = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]], np.float32)  # two words, relaxed
    logits = {("g", ensemble.EVAL): np.array([[5.0, 0.0, 0.0]]),
              ("g", ensemble.PAIR): np.array([[5.0, 0.0, 0.0]]),
              ("i", ensemble.EVAL): np.array([[0.0, 5.0, 0.0]]),
              ("i", ensemble.PAIR): np.array([[0.0, 0.0, 5.0]])}
    got = {m: ensemble.outputs(logits, table, m, 0.0) for m in ensemble.MODES}
    first = trajectories(logits["g", ensemble.EVAL], table, 0.0)
    np.testing.assert_allclose(got["g2"], first, atol=1e-6)  # both grids agree
    relaxed = trajectories(logits["i", ensemble.PAIR], table, 0.0)
    np.testing.assert_allclose(got["ens1"], 0.5 * (first + relaxed), atol=1e-6)
    four = sum(trajectories(v, table, 0.0) for v in logits.values()) / 4
    np.testing.assert_allclose(got["ens2"], four, atol=1e-6)
