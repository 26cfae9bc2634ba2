"""Broad everyday vocabularies for the relaxed class, from the Debian word list (no ROS).

Why: Speech Commands' unknown class is 27 words, the same in training and test, so a
false-activation rate measured on it flatters: a hand that closes on "banana" is unsafe.
The relaxed class is trained on thousands of everyday words said by the TTS voices and
measured on words (and voices) never trained on.

``split_dictionary`` reads ``/usr/share/dict/american-english`` (Debian ``wamerican``),
keeps lower-case a-z words of 3-8 letters, drops the vocabulary words, the words that
sound like one (``synth.VOCABULARY_SOUNDALIKES``) and Speech Commands' own words (they have
real recordings), and splits the rest by a hash of the word: one word in ten is held out
for testing, so the split is stable across machines and runs. ``resembles_command`` flags
the words that contain or resemble a command ("someone", "often", "fourteen", "tree"),
which the model card reports apart.
"""

from __future__ import annotations

import hashlib
import pathlib
import re
from collections.abc import Iterable, Sequence

from traj_cnn.datasets.synth import (
    SPEECH_COMMANDS_OTHER_WORDS,
    VOCABULARY_SOUNDALIKES,
    VOCABULARY_WORDS,
)
from traj_cnn.errors import TrajCnnError

DICTIONARY = pathlib.Path("/usr/share/dict/american-english")
DEBIAN_PACKAGE = "wamerican"
HELDOUT_EVERY = 10  # one word in ten (by hash) is held out
_WORD = re.compile(r"^[a-z]{3,8}$")  # short words: the everyday ones


def edit_distance(a: Sequence, b: Sequence) -> int:
    """Levenshtein distance over letters (or any sequence, e.g. phonemes)."""
    previous = list(range(len(b) + 1))
    for i, char_a in enumerate(a, 1):
        current = [i]
        for j, char_b in enumerate(b, 1):
            current.append(min(previous[j] + 1, current[j - 1] + 1,
                               previous[j - 1] + (char_a != char_b)))
        previous = current
    return previous[-1]


def resembles_command(word: str, commands: Iterable[str] = VOCABULARY_WORDS) -> bool:
    """True when ``word`` starts with a command ("offset", "oneness"), ends with one of
    three letters or more ("someone", "tone"), contains one of four letters or more
    ("fourteen"), or is one letter edit from one ("hero", "tree", "fine"). A spelling
    rule, so it over-flags a little ("bone"); the card reports these words apart."""
    for command in commands:
        if word.startswith(command) or edit_distance(word, command) <= 1:
            return True
        if (len(command) >= 3 and word.endswith(command)) or (
                len(command) >= 4 and command in word):
            return True
    return False


def is_heldout(word: str) -> bool:
    """The stable hash split: True for the one word in ten kept out of training."""
    digest = hashlib.sha1(word.encode("utf-8")).digest()
    return int.from_bytes(digest[:4], "big") % HELDOUT_EVERY == 0


def dictionary_words(path: pathlib.Path = DICTIONARY) -> list[str]:
    """The usable words of the dictionary file, sorted and unique."""
    if not path.is_file():
        raise TrajCnnError(f"no word list at {path}; install the Debian package "
                           f"{DEBIAN_PACKAGE} (make setup does)")
    excluded = set(VOCABULARY_WORDS) | set(VOCABULARY_SOUNDALIKES) | set(
        SPEECH_COMMANDS_OTHER_WORDS)
    words = {line.strip() for line in path.read_text(encoding="utf-8",
                                                      errors="replace").splitlines()}
    return sorted(w for w in words if _WORD.match(w) and w not in excluded)


def split_dictionary(path: pathlib.Path = DICTIONARY) -> tuple[list[str], list[str]]:
    """(training words, held-out words) of the dictionary."""
    words = dictionary_words(path)
    return [w for w in words if not is_heldout(w)], [w for w in words if is_heldout(w)]


def sample_words(words: Sequence[str], count: int, seed: int) -> list[str]:
    """``count`` words drawn without replacement by a seeded hash order (stable)."""
    keyed = sorted(words, key=lambda w: hashlib.sha1(f"{seed}:{w}".encode()).hexdigest())
    return sorted(keyed[:count])
