"""What every benchmark here measures on: data folders, held-out sets, recipe, models.

Everything follows the Table I log-mel model (``results/table1_logmel_model.pt``,
card ``docs/cards/table1_logmel.md``): its checkpoint stores its run's training
options and, through
``--init``, those of the run it fine-tuned, so every peer is trained on the same data,
features and splits, in the same stages, the same way, and scored on the same held-out
sets as the card. Where that chain of checkpoints is not on this machine, ``CARD_STAGES``
(the card's two commands) is used; the results say which.

Held-out sets, reported separately and never blended:

- ``real``: the ``testing`` split (speaker hash, the recipe's percentages) of the real
  Speech Commands subset, speakers no model here was trained or validated on;
- ``synthetic``: every clip of the held-out-voices corpus (``../synth_heldout``: TTS
  voices no training clip came from), split ``all``.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import subprocess
import sys
from typing import Any

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src" / "traj_cnn"))
# The Table I log-mel regressor, the project's default until the pretrained front end
# (its card: docs/cards/table1_logmel.md); these benchmarks compare
# its recipe with the keyword-classifier peers.
TABLE1_MODEL = REPO / "src" / "traj_cnn" / "results" / "table1_logmel_model.pt"

import numpy as np  # noqa: E402
import torch  # noqa: E402
from machine_info import basic_notes  # noqa: E402
from traj_cnn.datasets.augmentation import NO_AUGMENTATION, AugmentConfig  # noqa: E402
from traj_cnn.datasets.speech_commands import Clip, SpeechCommandsFolder, load_waveforms  # noqa: E402
from traj_cnn.runtime.checkpoint import load_checkpoint  # noqa: E402
from traj_cnn.runtime.features import FeatureConfig  # noqa: E402
from traj_cnn.runtime.vocabulary import Vocabulary, load_vocabulary  # noqa: E402
from traj_cnn.training.table1_training import TrainConfig  # noqa: E402

RESULTS_DIR = REPO / "bench" / "results"
RUNS_DIR = REPO / "out" / "bench"  # trained peers; /out/ is git-ignored
REAL_DIR = (REPO / ".." / "shared" / "data" / "speech_commands_real").resolve()
SYNTH_TRAIN_DIR = (REPO / ".." / "synth_train").resolve()
SYNTH_HELDOUT_DIR = (REPO / ".." / "synth_heldout").resolve()
REGRESSOR_WIDTHS = (32, 128, 256)  # the paper's Fig. 4 axis: second-convolution channels
CLASSIFIER_ARCHITECTURES = ("cnn", "dscnn")
_CARD_STAGE_ONE: dict[str, Any] = {
    "data_dirs": ["../synth_train", "../shared/data/speech_commands_real"],
    "repeats": [1.0, 3.0], "validation_dirs": ["../shared/data/speech_commands_real"],
    "feature": {"name": "log_mel", "n_mels": 40, "fmin_hz": 20.0, "fmax_hz": 8000.0,
                "n_mfcc": 13},
    "per_utterance": "cmvn", "augment": dataclasses.asdict(NO_AUGMENTATION),
    "epochs": 12, "batch_size": 64, "learning_rate": 3e-3, "lr_schedule": "cosine",
    "final_leak_slope": 1.0, "dropout": 0.2, "silence_ratio": 0.1, "seed": 0,
    "select_by": "val_paper_weighted_rmse",
}
_CARD_STAGE_TWO: dict[str, Any] = {
    "data_dirs": ["../shared/data/speech_commands_real"],
    "augment": dataclasses.asdict(NO_AUGMENTATION), "epochs": 8, "batch_size": 64,
    "learning_rate": 3e-4, "lr_schedule": "cosine", "final_leak_slope": 1.0,
    "silence_ratio": 0.1, "seed": 0, "select_by": "val_paper_weighted_rmse",
    "init_checkpoint": "<stage 1>",
}
# The default model card's two `speech-hand train` commands, for a machine where the
# default checkpoint's stage-1 run folder is not at hand.
CARD_STAGES = (_CARD_STAGE_ONE, _CARD_STAGE_TWO)
_CONFIG_FIELDS = {field.name for field in dataclasses.fields(TrainConfig)}
_PATH_FIELDS = ("vocabulary_path", "cache_dir")
_NOT_RECIPE = ("out_dir", "init_checkpoint", "freeze_all_but_last", "progress",
               "num_threads", "time_limit_min", "patience")


@dataclasses.dataclass
class Recipe:
    """The training stages every peer goes through, and where they came from.

    Stage k > 0 fine-tunes stage k-1's model (its feature, normalisation and
    architecture are kept, as `speech-hand train --init` does).
    """

    stages: list[dict[str, Any]]
    source: str

    def train_config(self, stage: int, out_dir: pathlib.Path,
                     init: pathlib.Path | None = None, **overrides: Any) -> TrainConfig:
        """Stage ``stage``'s TrainConfig writing to ``out_dir``, with ``overrides``."""
        options = self.stages[stage]
        values = {k: v for k, v in options.items()
                  if k in _CONFIG_FIELDS and k not in _NOT_RECIPE}
        values["data_dirs"] = [_from_repo(d) for d in values["data_dirs"]]
        if values.get("validation_dirs"):
            values["validation_dirs"] = [_from_repo(d) for d in values["validation_dirs"]]
        values["feature"] = FeatureConfig.from_dict(values.get("feature", {}))
        values["augment"] = AugmentConfig(**values.get("augment", {}))
        for name in _PATH_FIELDS:
            if values.get(name):
                values[name] = pathlib.Path(values[name])
        if stage > 0:
            if init is None:
                raise ValueError(f"stage {stage} fine-tunes a model: pass init")
            values["init_checkpoint"] = init
            values["freeze_all_but_last"] = bool(options.get("freeze_all_but_last"))
        values.update({"out_dir": out_dir, "progress": False, "num_threads": 1, **overrides})
        return TrainConfig(**values)

    @property
    def feature(self) -> FeatureConfig:
        """The feature of the first stage (later stages keep it)."""
        return FeatureConfig.from_dict(self.stages[0].get("feature", {}))

    @property
    def per_utterance(self) -> str:
        """The first stage's per-utterance normalisation."""
        return str(self.stages[0].get("per_utterance", "none"))

    @property
    def split_percent(self) -> tuple[float, float]:
        """(validation, testing) speaker-hash percentages."""
        return (float(self.stages[0].get("validation_percent", 10.0)),
                float(self.stages[0].get("testing_percent", 10.0)))

    def describe(self) -> list[str]:
        """One line per stage: the options that differ from TrainConfig's defaults."""
        lines = []
        defaults = {f.name: f.default for f in dataclasses.fields(TrainConfig)
                    if f.default is not dataclasses.MISSING}
        for index, options in enumerate(self.stages):
            changed = {k: v for k, v in options.items()
                       if k in _CONFIG_FIELDS and k not in _NOT_RECIPE + ("cache_dir",)
                       and defaults.get(k, object()) != v}
            if index > 0:
                changed = {k: v for k, v in changed.items()
                           if k not in ("feature", "per_utterance", "dropout")}  # kept
            lines.append(f"stage {index + 1}: " + ", ".join(f"{k}={v}"
                                                            for k, v in changed.items()))
        return lines


def _from_repo(path: str | pathlib.Path) -> pathlib.Path:
    """A stored folder; relative ones were given from the repository root."""
    given = pathlib.Path(path)
    return given if given.is_absolute() else (REPO / given).resolve()


def _stages_of(path: pathlib.Path) -> list[dict[str, Any]] | None:
    """The options of a checkpoint's run and, through --init, of the runs before it."""
    options = load_checkpoint(path).metrics.get("options")
    if not options:
        return None
    init = options.get("init_checkpoint")
    if not init:
        return [dict(options)]
    if not pathlib.Path(init).is_file():
        return None
    earlier = _stages_of(pathlib.Path(init))
    return None if earlier is None else [*earlier, dict(options)]


def default_recipe() -> Recipe:
    """The shipped default model's training stages (from its checkpoints) or the card's."""
    path = TABLE1_MODEL
    stages = _stages_of(path) if path.is_file() else None
    if stages:
        return Recipe(stages, f"the options stored in {path.relative_to(REPO)} and its "
                              "--init chain")
    return Recipe([dict(stage) for stage in CARD_STAGES],
                  "the default model card's two training commands (bench/benchmark_inputs."
                  "CARD_STAGES)")


def peer_checkpoint(name: str) -> pathlib.Path | None:
    """The last stage's checkpoint of run ``name`` of bench/train_peers.py, if trained."""
    summary = RESULTS_DIR / "train_peers.json"
    if not summary.is_file():
        return None
    run = json.loads(summary.read_text()).get("runs", {}).get(name)
    path = pathlib.Path(run["checkpoint"]) if run else None
    return path if path is not None and path.is_file() else None


@dataclasses.dataclass
class HeldOutSet:
    """One held-out set in memory."""

    name: str
    description: str
    clips: list[Clip]
    waveforms: np.ndarray  # clips x 16000, float64 on the int16 scale
    vocabulary: Vocabulary

    @property
    def words(self) -> list[str]:
        """Each clip's word."""
        return [clip.word for clip in self.clips]

    @property
    def targets(self) -> np.ndarray:
        """Each clip's vocabulary trajectory (relaxed for other words and silence)."""
        return np.stack([self.vocabulary.trajectory(word) for word in self.words])


def _load(name: str, description: str, clips: list[Clip], vocabulary: Vocabulary) -> HeldOutSet:
    return HeldOutSet(name, description, clips, load_waveforms(clips).astype(np.float64),
                      vocabulary)


def heldout_sets(recipe: Recipe, real_dir: pathlib.Path = REAL_DIR,
                 synth_dir: pathlib.Path = SYNTH_HELDOUT_DIR) -> list[HeldOutSet]:
    """The real testing split and the held-out synthetic voices (see the module docstring)."""
    vocabulary = load_vocabulary()
    validation, testing = recipe.split_percent
    sets = [_load("real", f"{real_dir.name}, split testing ({testing:g} % of speakers by "
                          "hash)", SpeechCommandsFolder(real_dir, validation, testing)
                  .split("testing"), vocabulary)]
    if synth_dir.is_dir():
        sets.append(_load("synthetic", f"{synth_dir.name} (held-out TTS voices), split all",
                          SpeechCommandsFolder(synth_dir, validation, testing).split("all"),
                          vocabulary))
    return sets


def real_validation_set(recipe: Recipe, real_dir: pathlib.Path = REAL_DIR) -> HeldOutSet:
    """The real validation split: what the default model's kept epoch was chosen on."""
    validation, testing = recipe.split_percent
    return _load("real-validation", f"{real_dir.name}, split validation",
                 SpeechCommandsFolder(real_dir, validation, testing).split("validation"),
                 load_vocabulary())


def start_traj_cnn(params: dict[str, Any], model: pathlib.Path | None,
                   node_log: pathlib.Path) -> subprocess.Popen:
    """traj_cnn_node as its own process with ``params`` (and ``model_path`` when given),
    its output in ``node_log``; stop it with ``node_common.testing.stop_node``."""
    argv = [sys.executable, "-m", "traj_cnn.traj_cnn_node", "--ros-args"]
    for name, value in {**params, **({"model_path": model.resolve()} if model else {})}.items():
        argv += ["-p", f"{name}:={value}"]
    node_log.parent.mkdir(parents=True, exist_ok=True)
    with node_log.open("w") as log_stream:
        return subprocess.Popen(argv, stdout=log_stream, stderr=subprocess.STDOUT,
                                start_new_session=True, cwd=REPO)


def machine_notes() -> dict[str, Any]:
    """CPU, cores, load, library versions: what a reader needs to compare timings."""
    return {**basic_notes(), "torch": torch.__version__, "numpy": np.__version__}


def write_json(path: pathlib.Path, data: Any) -> pathlib.Path:
    """Write ``data`` as indented JSON, creating the folder."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2, default=str) + "\n")
    return path


def fmt(value: Any, digits: int = 3) -> str:
    """A table cell: numbers rounded, None as n/a."""
    if value is None:
        return "n/a"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)
