import numpy as np
import pytest
from peers.sphinx_recognizer import (
    SphinxWordRecognizer,
    dictionary_word,
    first_vocabulary_word,
    trajectories_for_words,
)
from traj_cnn.datasets.synth import Speaker, TtsRequest, missing_engine_binaries, synthesize_tts
from traj_cnn.errors import TrajCnnError
from traj_cnn.runtime.vocabulary import Vocabulary, load_vocabulary

pytest.importorskip("pocketsphinx")
VOCABULARY = load_vocabulary()


def test_hypothesis_tokens_are_read_as_plain_words():
    assert dictionary_word("zero(2)") == "zero"
    assert dictionary_word("ON ") == "on"
    assert first_vocabulary_word(["<s>", "<sil>", "why(2)", "one", "cat", "</s>"],
                                 VOCABULARY) == "one"
    assert first_vocabulary_word(["<s>", "[NOISE]", "cat", "</s>"], VOCABULARY) is None


def test_nothing_recognised_is_the_relaxed_hand():
    trajectories = trajectories_for_words(["two", None, "cat"], VOCABULARY)
    assert trajectories[0].tolist() == VOCABULARY.trajectory("two").tolist()
    assert not trajectories[1].any() and not trajectories[2].any()


@pytest.mark.parametrize("mode", ["keywords", "dictation"])
def test_quiet_noise_is_no_word(mode):
    rng = np.random.default_rng(0)
    recognizer = SphinxWordRecognizer(VOCABULARY, mode, kws_threshold=1e5)
    assert recognizer.recognize(rng.normal(0, 30, 16000)) is None


@pytest.mark.parametrize("mode", ["keywords", "dictation"])
def test_a_clearly_synthesized_vocabulary_word_is_recognised(mode, tmp_path):
    if missing_engine_binaries(["flite"]):
        pytest.skip("flite is not installed; run 'make setup'")
    from scipy.signal import resample_poly

    (raw, rate), = synthesize_tts(Speaker("flite", "slt", "t0", "slt"),
                                  [TtsRequest("zero", 1.0, None, 1.0)], tmp_path)
    audio = resample_poly(raw, 16000, rate) if rate != 16000 else raw
    clip = np.zeros(16000)
    clip[2000:2000 + min(14000, audio.size)] = audio[:14000] / np.max(np.abs(audio)) * 16000
    recognizer = SphinxWordRecognizer(VOCABULARY, mode, kws_threshold=1e5)
    assert recognizer.recognize(clip) == "zero"


def test_a_word_missing_from_the_dictionary_is_a_clear_error():
    with pytest.raises(TrajCnnError, match="dictionary lacks qwxzv"):
        SphinxWordRecognizer(Vocabulary({"qwxzv": [1, 1, 1, 1, 1]}))
    with pytest.raises(TrajCnnError, match="unknown PocketSphinx mode"):
        SphinxWordRecognizer(VOCABULARY, "grammar")
