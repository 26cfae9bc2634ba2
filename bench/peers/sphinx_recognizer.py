"""The classic ASR route the paper names: CMU PocketSphinx -> word -> vocabulary table.

PocketSphinx (pip ``pocketsphinx``) ships its US-English acoustic model, pronouncing
dictionary and trigram language model inside the wheel, so this needs no download. Two
modes, both on the clip as the regressor sees it (one second, 16 kHz, int16):

- ``keywords``: keyword spotting restricted to the vocabulary. Every vocabulary word is a
  keyphrase with one detection threshold (``kws_threshold``; lower detects more); the
  search has no language model, so anything else is, in effect, the garbage
  alternative. Of several detections in a clip, ``pick`` chooses the one with the
  highest posterior ("posterior") or the longest ("longest").
- ``dictation``: free large-vocabulary decoding with the shipped language model; the
  first vocabulary word in the hypothesis counts, anything else relaxes the hand.

No vocabulary word recognised -> the relaxed hand, as the regressor is trained to do for
unknown words and silence.
"""

from __future__ import annotations

import pathlib
import re
import tempfile
from collections.abc import Sequence

import numpy as np
from traj_cnn.errors import TrajCnnError
from traj_cnn.runtime.vocabulary import Vocabulary

SPHINX_MODES = ("keywords", "dictation")
KEYWORD_PICKS = ("posterior", "longest")
_ALTERNATE_PRONUNCIATION = re.compile(r"\(\d+\)$")


def dictionary_word(token: str) -> str:
    """A hypothesis token as a plain word: 'zero(2)' -> 'zero', 'ON ' -> 'on'."""
    return _ALTERNATE_PRONUNCIATION.sub("", token.strip()).lower()


def first_vocabulary_word(tokens: Sequence[str], vocabulary: Vocabulary) -> str | None:
    """The first token that is a vocabulary word (fillers like <sil> and [NOISE] are not)."""
    for token in tokens:
        word = dictionary_word(token)
        if word in vocabulary:
            return word
    return None


def _pcm_bytes(samples: np.ndarray) -> bytes:
    """16 kHz mono on the int16 scale -> little-endian 16-bit PCM."""
    return np.clip(np.rint(np.asarray(samples, dtype=np.float64)), -32768, 32767).astype(
        "<i2").tobytes()


class SphinxWordRecognizer:
    """One PocketSphinx decoder set up for the vocabulary in one mode."""

    def __init__(self, vocabulary: Vocabulary, mode: str = "keywords",
                 kws_threshold: float = 1e-20, pick: str = "posterior") -> None:
        if mode not in SPHINX_MODES:
            raise TrajCnnError(f"unknown PocketSphinx mode {mode!r}; choose "
                               f"{', '.join(SPHINX_MODES)}")
        if pick not in KEYWORD_PICKS:
            raise TrajCnnError(f"unknown keyword pick {pick!r}; choose {', '.join(KEYWORD_PICKS)}")
        if not 1e-80 <= kws_threshold <= 1e80:
            raise TrajCnnError(f"kws_threshold must be in [1e-80, 1e80], got {kws_threshold}")
        try:
            from pocketsphinx import Decoder
        except ImportError:
            raise TrajCnnError("pocketsphinx is not installed; run 'make setup' (it is "
                               "pinned in requirements.txt)") from None
        self.vocabulary = vocabulary
        self.mode = mode
        self.kws_threshold = kws_threshold
        self.pick = pick
        probe = Decoder(loglevel="FATAL")
        missing = [word for word in vocabulary.words if probe.lookup_word(word) is None]
        if missing:
            raise TrajCnnError(f"PocketSphinx's dictionary lacks {', '.join(missing)}; add "
                               "their pronunciations or drop them from the vocabulary")
        if mode == "dictation":
            self._decoder = probe
            return
        self._keyword_dir = tempfile.TemporaryDirectory(prefix="speech-hand-kws-")
        keyword_file = pathlib.Path(self._keyword_dir.name) / "keywords.txt"
        keyword_file.write_text("".join(f"{word} /{kws_threshold:.0e}/\n"
                                        for word in vocabulary.words))
        self._decoder = Decoder(loglevel="FATAL", lm=None, kws=str(keyword_file))

    def recognize(self, samples: np.ndarray) -> str | None:
        """The vocabulary word heard in a clip (16 kHz, int16 scale), or None."""
        decoder = self._decoder
        decoder.start_utt()
        decoder.process_raw(_pcm_bytes(samples), full_utt=True)
        decoder.end_utt()
        segments = list(decoder.seg() or [])
        if self.mode == "dictation":
            return first_vocabulary_word([segment.word for segment in segments],
                                         self.vocabulary)
        found = [(segment.prob if self.pick == "posterior"
                  else segment.end_frame - segment.start_frame, dictionary_word(segment.word))
                 for segment in segments if dictionary_word(segment.word) in self.vocabulary]
        return max(found)[1] if found else None

    def recognize_many(self, waveforms: np.ndarray) -> list[str | None]:
        """``recognize`` for each row of clips x samples."""
        return [self.recognize(row) for row in waveforms]

    def trajectories(self, waveforms: np.ndarray) -> np.ndarray:
        """Clips x samples -> trajectories through the vocabulary table (None: relaxed)."""
        words = self.recognize_many(waveforms)
        return trajectories_for_words(words, self.vocabulary)


def trajectories_for_words(words: Sequence[str | None], vocabulary: Vocabulary) -> np.ndarray:
    """The table step for recognised words; None (nothing recognised) is the relaxed hand."""
    trajectories = np.zeros((len(words), 5), dtype=np.float32)
    for row, word in enumerate(words):
        if word is not None:
            trajectories[row] = vocabulary.trajectory(word)
    return trajectories
