"""Build the speaker gate's score-normalisation cohort shipped in traj_cnn/data/.

    .venv/bin/python bench/speaker_cohort.py --data ../shared/data/speech_commands_real

writes src/traj_cnn/traj_cnn/data/speaker_cohort_partials.npz and
speaker_cohort_utterance.npz: the float32-encoder embeddings (stored as float16) of the
cohort speakers of bench/speaker_gate_data.speaker_split (every speaker with fewer than 6
clips, plus 30 drawn from the rest; never enrolled or used to choose a threshold by
bench/speaker_gate_eval.py), at most --max-clips clips per speaker (the first by file
name), so no talkative speaker dominates the top-k. Embeddings only: no audio ships.
"""

from __future__ import annotations

import argparse
import collections
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from speaker_gate_data import DEFAULT_CACHE, REPO, cached_embeddings, speaker_split  # noqa: E402
from traj_cnn.datasets.speech_commands import SpeechCommandsFolder  # noqa: E402
from traj_cnn.speaker.speaker_cohort import Cohort  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    """Build and write one cohort per window scheme."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=pathlib.Path, required=True)
    parser.add_argument("--out-dir", type=pathlib.Path,
                        default=REPO / "src" / "traj_cnn" / "traj_cnn" / "data")
    parser.add_argument("--max-clips", type=int, default=10,
                        help="clips per cohort speaker at most (default 10)")
    parser.add_argument("--cache", type=pathlib.Path, default=DEFAULT_CACHE)
    args = parser.parse_args(argv)
    folder = SpeechCommandsFolder(args.data)
    members = set(speaker_split(folder)["cohort"])
    for scheme in ("partials", "utterance"):
        clips, embeddings, encoder = cached_embeddings(folder, f"{scheme}/float32", "clean",
                                                       args.cache)
        taken: collections.Counter = collections.Counter()
        rows = []
        for row, clip in enumerate(clips):  # sorted by file name
            if clip.speaker in members and taken[clip.speaker] < args.max_clips:
                taken[clip.speaker] += 1
                rows.append(row)
        cohort = Cohort(embeddings[rows], scheme, encoder["version"], "float32",
                        len(taken), f"Speech Commands (CC BY 4.0), {len(taken)} speakers, "
                        f"{len(rows)} clips, bench/speaker_cohort.py")
        path = args.out_dir / f"speaker_cohort_{scheme}.npz"
        cohort.save(path, sorted(taken))
        print(f"wrote {path}: {len(rows)} embeddings of {len(taken)} speakers, "
              f"{path.stat().st_size / 1024:.0f} kB, digest {cohort.digest}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
