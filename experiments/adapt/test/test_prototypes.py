"""Adapt round 3's prototype evidence, its decision and its rule, without data."""

import numpy as np
import prototypes
from traj_cnn.runtime.trajectory_decision import decide
from traj_cnn.runtime.vocabulary import load_vocabulary


def test_the_vectorised_decision_is_the_nodes():
    vocabulary = load_vocabulary()
    decider = prototypes.Decider(vocabulary)
    outputs = np.random.default_rng(3).uniform(-0.2, 1.2, (400, 5)).astype(np.float32)
    outputs[:8] = np.stack([vocabulary.trajectory(w) for w in vocabulary.words]) + 0.05
    decided, moves = decider(outputs)
    for output, index, moved in zip(outputs, decided, moves, strict=True):
        d = decide(output, vocabulary, max_distance=0.4, on_uncertain="relax")
        assert (index >= 0) == (d.decision == "command")
        if index >= 0:
            assert np.allclose(vocabulary.trajectory(decider.words[index]),
                               vocabulary.trajectory(d.nearest_word))
        assert moved == bool(np.any(d.published > 0.5))


def test_a_prototype_adds_evidence_only_above_its_threshold():
    table = np.array([[1, 1, 1, 1, 1], [1, 0, 0, 0, 0], [0, 0, 0, 0, 0]], np.float32)
    logits = np.zeros((2, 3))
    vectors = np.array([[1.0, 0.0], [0.0, 1.0]])
    out = prototypes.fused(logits, vectors, {0: np.array([1.0, 0.0])}, table, 0.3, 20.0)
    assert out[0, 1] > 0.99  # cosine 1 with word 0's prototype: its row
    np.testing.assert_allclose(out[1], table.mean(axis=0), rtol=1e-6)  # cosine 0: no change


def run_with(points: dict[str, dict]) -> dict:
    """One fold file with one user whose k = 3 counts per grid point are ``points``."""
    full = {p: points.get(p, points["base"]) for p in ["base", *prototypes.GRID]}
    return {"fold": 0, "users": {"u": {"3": {"takes": {}, "points": full}}}}


def counts(right: int, others: int = 0, tts: int = 10, speakers: int = 900) -> dict:
    return {"adapted_right": right, "adapted": 100, "others_fired": others, "others": 200,
            "tts_fired": tts, "tts": 1000, "other_speakers_right": speakers,
            "other_speakers": 1000}


def test_the_rule_keeps_the_bars_and_breaks_ties_towards_caution():
    strong, mild = "tau=0.30,gamma=40", "tau=0.45,gamma=10"
    assert prototypes.choose([run_with({"base": counts(80), strong: counts(95)})]) == strong
    # the user's other words fire 1 point more: over the bar
    assert prototypes.choose([run_with({"base": counts(80), strong: counts(95, others=2),
                                        mild: counts(85)})]) == mild
    # other speakers lose 2 points: over the bar
    assert prototypes.choose([run_with({"base": counts(80), strong: counts(95, speakers=880),
                                        mild: counts(85)})]) == mild
    # all tied: the highest tau, then the smallest gamma
    assert prototypes.choose([run_with({"base": counts(80)})]) == mild
