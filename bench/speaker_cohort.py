"""Build the speaker gate's score-normalisation cohort shipped in traj_cnn/data/.

    .venv/bin/python bench/speaker_cohort.py --data ../shared/data/speech_commands_real

writes src/traj_cnn/traj_cnn/data/speaker_cohort_partials.npz and
speaker_cohort_utterance.npz: the float32-encoder embeddings (stored as float16) of the
cohort speakers of bench/speaker_gate_data.speaker_split (every speaker with fewer than 6
clips, plus 30 drawn from the rest; never enrolled or used to choose a threshold by
bench/speaker_gate_eval.py), at most --max-clips clips per speaker (the first by file
name), so no talkative speaker dominates the top-k; and a second copy of each of those
clips passed through one of the simulated rooms speaker_gate_data.COHORT_ROOMS in turn
(reverberation, microphone band, a background noise; never the evaluation's test room),
so that the cohort's statistics also describe voices heard through a room and not only
the speakers' own phones (bench/results/speaker_gate.json, "cohort_variants": the same-room
false accepts at the clean threshold fall from 21 % to ~4 %). Embeddings only: no audio
ships.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from speaker_gate_data import (  # noqa: E402
    COHORT_MAX_CLIPS,
    COHORT_ROOMS,
    DEFAULT_CACHE,
    REPO,
    cached_embeddings,
    cohort_matrix,
    cohort_room_embeddings,
    cohort_rows,
    speaker_split,
)
from traj_cnn.datasets.speech_commands import SpeechCommandsFolder  # noqa: E402
from traj_cnn.speaker.speaker_cohort import Cohort  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    """Build and write one cohort per window scheme."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=pathlib.Path, required=True)
    parser.add_argument("--out-dir", type=pathlib.Path,
                        default=REPO / "src" / "traj_cnn" / "traj_cnn" / "data")
    parser.add_argument("--max-clips", type=int, default=COHORT_MAX_CLIPS,
                        help=f"clips per cohort speaker at most (default {COHORT_MAX_CLIPS})")
    parser.add_argument("--no-rooms", action="store_true",
                        help="the clean clips only (the cohort shipped before the rooms)")
    parser.add_argument("--cache", type=pathlib.Path, default=DEFAULT_CACHE)
    args = parser.parse_args(argv)
    folder = SpeechCommandsFolder(args.data)
    members = set(speaker_split(folder)["cohort"])
    for scheme in ("partials", "utterance"):
        setting = f"{scheme}/float32"
        clips, embeddings, encoder = cached_embeddings(folder, setting, "clean", args.cache)
        rows = cohort_rows(clips, members, args.max_clips)  # clips sorted by file name
        chosen = [clips[row] for row in rows]
        rooms = None if args.no_rooms else cohort_room_embeddings(folder, chosen, setting,
                                                                  args.cache)
        matrix = cohort_matrix(embeddings[rows], rooms)
        speakers = sorted({clip.speaker for clip in chosen})
        rooms_text = "" if rooms is None else (
            f" + each once through one of {len(COHORT_ROOMS)} simulated rooms")
        cohort = Cohort(matrix, scheme, encoder["version"], "float32", len(speakers),
                        f"Speech Commands (CC BY 4.0), {len(speakers)} speakers, {len(rows)} "
                        f"clips{rooms_text}, bench/speaker_cohort.py")
        path = args.out_dir / f"speaker_cohort_{scheme}.npz"
        cohort.save(path, speakers)
        print(f"wrote {path}: {len(matrix)} embeddings of {len(speakers)} speakers, "
              f"{path.stat().st_size / 1024:.0f} kB, digest {cohort.digest}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
