"""Words and the 5-finger trajectories they command.

A trajectory is five finger positions in [0, 1] (0 open, 1 closed) in the order of
``FINGER_NAMES``. Every word the vocabulary does not list, and silence, maps to the
all-zero relaxed hand: that is what the regressor is trained to output for anything it
should not act on, so an unknown word can never close a finger on purpose.
"""

from __future__ import annotations

import importlib.resources
import pathlib
from collections.abc import Iterator, Mapping

import numpy as np
import yaml
from node_common.hand_graph import FINGER_NAMES

from traj_cnn.errors import TrajCnnError

RELAXED: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)


class Vocabulary:
    """An ordered mapping word -> trajectory (5 floats in [0, 1])."""

    def __init__(self, words: Mapping[str, object]) -> None:
        if not words:
            raise TrajCnnError("the vocabulary lists no words; add at least one under 'words:'")
        self._words: dict[str, np.ndarray] = {}
        for word, value in words.items():
            if not isinstance(word, str):
                raise TrajCnnError(
                    f"vocabulary key {word!r} is not a word; quote keys such as 'on', 'off', "
                    "'yes' and 'no' in YAML, which otherwise reads them as booleans"
                )
            trajectory = np.asarray(value, dtype=np.float32)
            if trajectory.shape != (len(FINGER_NAMES),):
                raise TrajCnnError(
                    f"word {word!r} has {trajectory.size} values; give one per finger "
                    f"({', '.join(FINGER_NAMES)})"
                )
            if not np.all(np.isfinite(trajectory)) or trajectory.min() < 0 or trajectory.max() > 1:
                raise TrajCnnError(
                    f"word {word!r} has positions outside [0, 1]: {trajectory.tolist()}; "
                    "use 0 for open and 1 for closed"
                )
            self._words[word] = trajectory

    @property
    def words(self) -> tuple[str, ...]:
        """The listed words in file order."""
        return tuple(self._words)

    def __contains__(self, word: object) -> bool:
        return word in self._words

    def __iter__(self) -> Iterator[str]:
        return iter(self._words)

    def __len__(self) -> int:
        return len(self._words)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Vocabulary):
            return NotImplemented
        return self.to_dict() == other.to_dict()

    def trajectory(self, word: str) -> np.ndarray:
        """Return the word's trajectory, or the relaxed hand for a word not listed."""
        found = self._words.get(word)
        return np.array(RELAXED, dtype=np.float32) if found is None else found.copy()

    def is_command(self, word: str) -> bool:
        """True for a listed word whose trajectory moves a finger (not the relaxed hand)."""
        found = self._words.get(word)
        return found is not None and bool(np.any(found > 0))

    def nearest(self, trajectory: np.ndarray) -> tuple[str, float]:
        """Return the listed word whose trajectory is closest (Euclidean) and the distance.

        Ties go to the word listed first, so with the default file an all-zero output
        reads as "five" (the first relaxed word); callers that need "nothing said"
        should compare the distance to the relaxed hand themselves.
        """
        point = np.asarray(trajectory, dtype=np.float32).reshape(-1)
        if point.shape != (len(FINGER_NAMES),):
            raise TrajCnnError(f"a trajectory has {len(FINGER_NAMES)} values, got {point.size}")
        best_word, best_distance = "", float("inf")
        for word, target in self._words.items():
            distance = float(np.linalg.norm(point - target))
            if distance < best_distance:
                best_word, best_distance = word, distance
        return best_word, best_distance

    def to_dict(self) -> dict[str, list[float]]:
        """Plain-data form, as stored in checkpoints: word -> list of 5 floats."""
        return {word: [float(v) for v in values] for word, values in self._words.items()}

    @classmethod
    def from_dict(cls, words: Mapping[str, object]) -> Vocabulary:
        """Inverse of ``to_dict``."""
        return cls(words)


def default_vocabulary_path() -> pathlib.Path:
    """Path of the packaged default vocabulary (``traj_cnn/data/vocabulary.yaml``)."""
    return pathlib.Path(str(importlib.resources.files("traj_cnn") / "data" / "vocabulary.yaml"))


def load_vocabulary(path: str | pathlib.Path | None = None) -> Vocabulary:
    """Read a vocabulary YAML file (``fingers:`` and ``words:``); None = the packaged default."""
    source = default_vocabulary_path() if path is None else pathlib.Path(path)
    try:
        document = yaml.safe_load(source.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise TrajCnnError(
            f"vocabulary file {source} does not exist; pass an existing YAML file or omit "
            "the option to use the packaged default"
        ) from None
    except yaml.YAMLError as error:
        raise TrajCnnError(
            f"vocabulary file {source} is not valid YAML ({error}); fix it"
        ) from None
    if not isinstance(document, dict) or not isinstance(document.get("words"), dict):
        raise TrajCnnError(
            f"vocabulary file {source} has no 'words:' mapping; write 'words: {{zero: "
            "[1, 1, 1, 1, 1], ...}}' as in the packaged default"
        )
    fingers = document.get("fingers", list(FINGER_NAMES))
    if tuple(fingers) != FINGER_NAMES:
        raise TrajCnnError(
            f"vocabulary file {source} lists fingers {fingers}; the order must be "
            f"{list(FINGER_NAMES)}"
        )
    return Vocabulary(document["words"])
