"""Train the TrajCNN regressor: Adam on the MSE of eq. 3, best-validation checkpointing.

Why it is kept: it is how the paper's Table I model (the reproduction) and the keyword
peers of ``bench/`` are trained. :func:`train` draws each epoch afresh from a seeded
generator over one or more Speech Commands-layout folders and keeps the epoch with the
best validation figure. Given a seed, the same data and the same torch thread count, a
CPU run is deterministic.
"""

from __future__ import annotations

import collections
import csv
import dataclasses
import json
import math
import pathlib
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from torch.nn import functional

from traj_cnn.datasets.augmentation import (
    AugmentConfig,
    augment_waveforms,
    generated_noise_bank,
    make_silence,
    spec_augment,
    vtlp_factors,
)
from traj_cnn.datasets.feature_cache import cached_features, compute_all
from traj_cnn.datasets.speech_commands import Clip, SpeechCommandsFolder, load_waveforms
from traj_cnn.errors import TrajCnnError
from traj_cnn.runtime.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from traj_cnn.runtime.features import (
    FeatureConfig,
    features_from_power,
    power_spectrogram,
    warp_frequency,
)
from traj_cnn.runtime.model import TrajCNN
from traj_cnn.runtime.normalisation import FeatureNormaliser
from traj_cnn.runtime.vocabulary import Vocabulary, load_vocabulary
from traj_cnn.training.metrics import trajectory_metrics

LR_SCHEDULES = ("constant", "cosine")
SELECTION_METRICS = ("val_rmse", "val_paper_weighted_rmse")
HISTORY_COLUMNS = ("epoch", "learning_rate", "train_rmse", "val_rmse", "val_paper_weighted_rmse",
                   "val_gesture_accuracy", "val_command_accuracy", "val_false_activation_rate",
                   "epoch_seconds", "best")


@dataclasses.dataclass
class TrainConfig:
    """Everything a training run depends on (see the module docstring and `train --help`)."""

    data_dirs: Sequence[pathlib.Path]
    out_dir: pathlib.Path
    repeats: Sequence[float] | None = None
    validation_dirs: Sequence[pathlib.Path] | None = None
    vocabulary_path: pathlib.Path | None = None
    feature: FeatureConfig = dataclasses.field(default_factory=FeatureConfig)
    per_utterance: str = "none"
    augment: AugmentConfig = dataclasses.field(default_factory=AugmentConfig)
    epochs: int = 30
    batch_size: int = 64
    learning_rate: float = 1e-3
    lr_schedule: str = "constant"
    lr_min_factor: float = 0.01
    warmup_epochs: int = 0
    weight_decay: float = 0.0
    seed: int = 0
    conv2_channels: int = 256
    dropout: float = 0.5
    final_leak_slope: float = 0.3
    unknown_ratio: float | None = None
    silence_ratio: float = 0.1
    word_balance: float = 0.0
    validation_percent: float = 10.0
    testing_percent: float = 10.0
    init_checkpoint: pathlib.Path | None = None
    freeze_all_but_last: bool = False
    renormalise: bool = False
    select_by: str = "val_rmse"
    patience: int = 0
    time_limit_min: float | None = None
    cache_dir: pathlib.Path | None = None
    num_threads: int | None = None
    progress: bool = True

    def validate(self) -> None:
        """Raise TrajCnnError for option values that cannot work."""
        if not self.data_dirs:
            raise TrajCnnError("give at least one --data folder")
        if self.repeats is not None and len(self.repeats) != len(self.data_dirs):
            raise TrajCnnError(
                f"{len(self.repeats)} --repeat values for {len(self.data_dirs)} --data folders; "
                "give one per folder, in the same order, or none"
            )
        if self.repeats is not None and min(self.repeats) < 0:
            raise TrajCnnError("--repeat values cannot be negative")
        if self.epochs < 1 or self.batch_size < 2:
            raise TrajCnnError("need at least 1 epoch and a batch size of at least 2")
        if self.learning_rate <= 0:
            raise TrajCnnError("the learning rate must be positive")
        if self.lr_schedule not in LR_SCHEDULES:
            raise TrajCnnError(f"unknown lr schedule {self.lr_schedule!r}; choose {LR_SCHEDULES}")
        if self.select_by not in SELECTION_METRICS:
            raise TrajCnnError(
                f"unknown --select-by {self.select_by!r}; choose {SELECTION_METRICS}"
            )
        if self.unknown_ratio is not None and not 0 <= self.unknown_ratio < 1:
            raise TrajCnnError("--unknown-ratio must be in [0, 1)")
        if not 0 <= self.silence_ratio < 1:
            raise TrajCnnError("--silence-ratio must be in [0, 1)")
        if not 0 <= self.word_balance <= 1:
            raise TrajCnnError("--word-balance must be in [0, 1]")
        if self.final_leak_slope < 0:
            raise TrajCnnError("--final-leak-slope cannot be negative")
        if self.freeze_all_but_last and self.init_checkpoint is None:
            raise TrajCnnError("--freeze-all-but-last fine-tunes a model: also give --init CKPT")


@dataclasses.dataclass
class TrainResult:
    """Where the run wrote its files and how it went."""

    checkpoint_path: pathlib.Path
    history_csv: pathlib.Path
    history_png: pathlib.Path | None
    summary_json: pathlib.Path
    best_epoch: int
    best_val_rmse: float
    history: list[dict[str, float]]


@dataclasses.dataclass
class LoadedSplit:
    """One split of all data folders, in memory."""

    clips: list[Clip]
    sources: np.ndarray
    waveforms: np.ndarray

    @property
    def words(self) -> list[str]:
        """Each clip's word."""
        return [clip.word for clip in self.clips]


def load_split(folders: Sequence[SpeechCommandsFolder], split: str) -> LoadedSplit:
    """The clips of ``split`` of every folder, with their source index and waveforms."""
    clips: list[Clip] = []
    sources: list[int] = []
    for index, folder in enumerate(folders):
        chosen = folder.split(split)
        clips.extend(chosen)
        sources.extend([index] * len(chosen))
    return LoadedSplit(clips, np.asarray(sources, dtype=np.int64), load_waveforms(clips))


def load_training_splits(config: TrainConfig) -> tuple[
        list[SpeechCommandsFolder], list[SpeechCommandsFolder], list[float], LoadedSplit,
        LoadedSplit]:
    """Training folders, validation folders, repeat factors, training and validation splits.

    Validation comes from ``config.validation_dirs`` when given, else from the same
    folders. An empty split is an error that says what to change.
    """
    folders = [SpeechCommandsFolder(d, config.validation_percent, config.testing_percent)
               for d in config.data_dirs]
    repeats = list(config.repeats) if config.repeats is not None else [1.0] * len(folders)
    train_data = load_split(folders, "training")
    val_folders = folders if config.validation_dirs is None else [
        SpeechCommandsFolder(d, config.validation_percent, config.testing_percent)
        for d in config.validation_dirs]
    val_data = load_split(val_folders, "validation")
    if not train_data.clips:
        raise TrajCnnError("the training split is empty; add clips or lower the held-out shares")
    if not val_data.clips:
        raise TrajCnnError(
            "the validation split is empty (too few speakers?); raise --validation-percent or "
            "add a validation_list.txt"
        )
    return folders, val_folders, repeats, train_data, val_data


def _stochastic_repeat(indices: np.ndarray, weights: np.ndarray,
                       rng: np.random.Generator) -> np.ndarray:
    """Each index floor(w) times, plus once more with probability frac(w)."""
    whole = np.floor(weights).astype(np.int64)
    extra = rng.random(len(weights)) < (weights - whole)
    return np.repeat(indices, whole + extra.astype(np.int64))


def epoch_plan(words: Sequence[str], sources: np.ndarray, vocabulary: Vocabulary,
               repeats: Sequence[float], word_balance: float, unknown_ratio: float | None,
               silence_ratio: float, rng: np.random.Generator) -> tuple[np.ndarray, dict[str, Any]]:
    """The shuffled training indices of one epoch (-1 = a generated silence clip).

    Returns the plan and its composition (counts per word, unknown, silence, shares).
    """
    words_array = np.asarray(words)
    in_vocabulary = np.array([word in vocabulary for word in words], dtype=bool)
    weights = np.asarray(repeats, dtype=np.float64)[sources] if len(sources) else np.zeros(0)
    vocab_index = np.flatnonzero(in_vocabulary)
    unknown_index = np.flatnonzero(~in_vocabulary)

    vocab_pool = _stochastic_repeat(vocab_index, weights[vocab_index], rng)
    if word_balance > 0 and vocab_pool.size:
        pool_words = words_array[vocab_pool]
        counts = collections.Counter(pool_words.tolist())
        probability = np.array([counts[w] ** -word_balance for w in pool_words])
        vocab_pool = rng.choice(vocab_pool, size=vocab_pool.size, replace=True,
                                p=probability / probability.sum())
    unknown_pool = _stochastic_repeat(unknown_index, weights[unknown_index], rng)
    if unknown_ratio is not None:
        wanted = int(round(unknown_ratio / (1 - unknown_ratio) * vocab_pool.size))
        if wanted and not unknown_pool.size:
            raise TrajCnnError("--unknown-ratio asks for unknown words but the data has none")
        if wanted <= unknown_pool.size:
            unknown_pool = rng.choice(unknown_pool, size=wanted, replace=False)
        else:
            extra = rng.choice(unknown_pool, size=wanted - unknown_pool.size, replace=True)
            unknown_pool = np.concatenate([unknown_pool, extra])
    spoken = vocab_pool.size + unknown_pool.size
    silence = int(round(silence_ratio / (1 - silence_ratio) * spoken))
    plan = np.concatenate([vocab_pool, unknown_pool, np.full(silence, -1, dtype=np.int64)])
    if not plan.size:
        raise TrajCnnError("the epoch is empty: the --repeat values leave no training clips")
    rng.shuffle(plan)
    total = plan.size
    composition = {
        "clips_per_epoch": int(total),
        "per_word": dict(sorted(collections.Counter(words_array[vocab_pool].tolist()).items())),
        "unknown": int(unknown_pool.size),
        "silence": int(silence),
        "unknown_share": unknown_pool.size / total,
        "silence_share": silence / total,
        "unknown_or_silence_share": (unknown_pool.size + silence) / total,
    }
    return plan, composition


def epoch_batches(plan: np.ndarray, batch_size: int) -> list[np.ndarray]:
    """Split an epoch plan into batches; a last batch of one joins the one before
    (batch norm needs two samples)."""
    batches = [plan[i:i + batch_size] for i in range(0, len(plan), batch_size)]
    if len(batches) > 1 and len(batches[-1]) < 2:
        batches[-2] = np.concatenate([batches[-2], batches.pop()])
    return batches


def run_options(config: TrainConfig) -> dict[str, Any]:
    """The training options as plain data, stored in checkpoints and summaries."""
    options = {k: (str(v) if isinstance(v, pathlib.Path) else v)
               for k, v in dataclasses.asdict(config).items()}
    options["data_dirs"] = [str(d) for d in config.data_dirs]
    if config.validation_dirs is not None:
        options["validation_dirs"] = [str(d) for d in config.validation_dirs]
    return options


def learning_rate_at(epoch: int, config: TrainConfig) -> float:
    """Linear warm-up, then constant or cosine decay to lr x lr_min_factor."""
    base = config.learning_rate
    if epoch < config.warmup_epochs:
        return base * (epoch + 1) / config.warmup_epochs
    if config.lr_schedule == "constant":
        return base
    floor = base * config.lr_min_factor
    progress = (epoch - config.warmup_epochs) / max(1, config.epochs - config.warmup_epochs)
    return floor + (base - floor) * 0.5 * (1.0 + math.cos(math.pi * progress))


def predict_normalised(model: TrajCNN, inputs: np.ndarray, batch_size: int = 256) -> np.ndarray:
    """Eval-mode, clamped predictions for normalised features (clips x rows x frames)."""
    model.eval()
    outputs = []
    with torch.inference_mode():
        for start in range(0, len(inputs), batch_size):
            batch = torch.from_numpy(np.ascontiguousarray(inputs[start:start + batch_size]))
            outputs.append(model(batch).clamp_(0.0, 1.0).numpy())
    return np.concatenate(outputs) if outputs else np.zeros((0, 5), dtype=np.float32)


class _BatchMaker:
    """Turns plan indices into (inputs, targets) tensors, augmenting when configured."""

    def __init__(self, config: TrainConfig, feature: FeatureConfig, normaliser: FeatureNormaliser,
                 data: LoadedSplit, clean: np.ndarray, targets: np.ndarray,
                 bank: list[np.ndarray], silence_features: np.ndarray) -> None:
        self.config = config
        self.feature = feature
        self.normaliser = normaliser
        self.data = data
        self.clean = clean
        self.targets = targets
        self.bank = bank
        self.silence_features = silence_features
        self._next_silence = 0

    def __call__(self, batch: np.ndarray, rng: np.random.Generator) -> tuple[torch.Tensor,
                                                                          torch.Tensor]:
        clip_index = batch[batch >= 0]
        silence_count = int(np.sum(batch < 0))
        augment = self.config.augment
        if augment.changes_waveforms:
            waves = np.concatenate([self.data.waveforms[clip_index].astype(np.float64),
                                    make_silence(silence_count, self.bank, rng)])
            waves = augment_waveforms(waves, augment, self.bank, rng)
            power = power_spectrogram(waves)
            for row, alpha in enumerate(vtlp_factors(len(power), augment, rng)):
                if alpha != 1.0:
                    power[row] = warp_frequency(power[row], alpha)
            features = features_from_power(power, self.feature)
        else:
            pool = self.silence_features
            picks = (self._next_silence + np.arange(silence_count)) % max(1, len(pool))
            self._next_silence += silence_count
            features = np.concatenate([np.asarray(self.clean[clip_index]), pool[picks]])
        inputs = self.normaliser.apply(features)
        if augment.freq_masks or augment.time_masks:
            inputs = spec_augment(inputs, augment, rng)
        # Silence rows are all zero: the relaxed hand for trajectories, "no word" for the
        # one-hot word targets of keyword_training (hence the targets' own width).
        targets = np.concatenate([self.targets[clip_index],
                                  np.zeros((silence_count, self.targets.shape[1]),
                                           dtype=np.float32)])
        return torch.from_numpy(inputs), torch.from_numpy(targets)


def _noise_bank(folders: Sequence[SpeechCommandsFolder], seed: int) -> tuple[list[np.ndarray],
                                                                            str]:
    bank = [noise for folder in folders for noise in folder.background_noise()]
    if bank:
        return bank, f"{len(bank)} _background_noise_ recordings"
    return generated_noise_bank(np.random.default_rng([seed, 7])), "generated white/pink/brown"


def write_history(path: pathlib.Path, history: list[dict[str, Any]],
                  columns: Sequence[str] = HISTORY_COLUMNS) -> None:
    """The per-epoch CSV (floats with six decimals), rewritten after every epoch."""
    with path.open("w", newline="") as stream:
        writer = csv.DictWriter(stream, fieldnames=list(columns))
        writer.writeheader()
        for row in history:
            writer.writerow({key: (f"{value:.6f}" if isinstance(value, float) else value)
                             for key, value in row.items()})


def plot_history(history: list[dict[str, float]], path: pathlib.Path, title: str,
                 baseline_val_rmse: float | None = None) -> pathlib.Path:
    """Train and validation RMSE per epoch, best epoch marked (the paper's Fig. 4 kind).

    ``baseline_val_rmse`` draws the all-zero output's validation RMSE, the figure a
    model has to beat before it does anything.
    """
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot

    epochs = [row["epoch"] for row in history]
    figure, axes = pyplot.subplots(figsize=(6.4, 4.0), dpi=120)
    axes.plot(epochs, [row["train_rmse"] for row in history], label="training RMSE")
    axes.plot(epochs, [row["val_rmse"] for row in history], label="validation RMSE")
    if baseline_val_rmse is not None:
        axes.axhline(baseline_val_rmse, color="grey", linestyle="--", linewidth=1,
                     label="validation RMSE of the all-zero output")
    best = [row for row in history if row["best"]]
    if best:
        axes.scatter([best[-1]["epoch"]], [best[-1]["val_rmse"]], color="black", zorder=3,
                     label=f"kept: epoch {best[-1]['epoch']}")
    axes.set_xlabel("epoch")
    axes.set_ylabel("RMSE")
    axes.set_title(title)
    axes.grid(alpha=0.3)
    axes.legend()
    figure.tight_layout()
    figure.savefig(path)
    pyplot.close(figure)
    return path


def silence_pool_features(config: TrainConfig, feature: FeatureConfig, train_data: LoadedSplit,
                          vocabulary: Vocabulary, repeats: np.ndarray,
                          bank: list[np.ndarray], rng: np.random.Generator,
                          ) -> tuple[dict[str, int], np.ndarray]:
    """The first epoch's composition, and the silence clips' features when cached.

    Without waveform augmentation the silence clips are a fixed pool, cycled through;
    fractional --repeat values make the per-epoch count vary a little, so it has some
    spare. With augmentation each batch makes its own (an empty pool here).
    """
    _, composition = epoch_plan(train_data.words, train_data.sources, vocabulary, repeats,
                                config.word_balance, config.unknown_ratio,
                                config.silence_ratio, np.random.default_rng([config.seed, 0]))
    silence_features = np.zeros((0, *feature.shape), dtype=np.float32)
    if not config.augment.changes_waveforms and config.silence_ratio > 0:
        silence_pool = make_silence(int(composition["silence"] * 1.1) + 16, bank, rng)
        silence_features = compute_all(silence_pool, feature)
    return composition, silence_features


def start_epoch(epoch: int, config: TrainConfig, optimiser: torch.optim.Optimizer,
                train_data: LoadedSplit, vocabulary: Vocabulary, repeats: np.ndarray,
                ) -> tuple[float, np.random.Generator, list[np.ndarray]]:
    """Set the epoch's learning rate and draw its clip plan and batches.

    Shared with the keyword-classifier peer (``bench/peers/keyword_training.py``), so both
    see the same clips in the same order for a seed: the comparison is of models only.
    """
    learning_rate = learning_rate_at(epoch, config)
    for group in optimiser.param_groups:
        group["lr"] = learning_rate
    epoch_rng = np.random.default_rng([config.seed, epoch])
    plan, _ = epoch_plan(train_data.words, train_data.sources, vocabulary, repeats,
                         config.word_balance, config.unknown_ratio, config.silence_ratio,
                         epoch_rng)
    return learning_rate, epoch_rng, epoch_batches(plan, config.batch_size)


def validation_columns(metrics: dict[str, Any]) -> dict[str, Any]:
    """The history's val_* columns from :func:`trajectory_metrics`' report."""
    return {f"val_{key}": metrics[key] for key in (
        "rmse", "paper_weighted_rmse", "gesture_accuracy", "command_accuracy",
        "false_activation_rate")}


def stop_reason(config: TrainConfig, epochs_without_gain: int, started: float) -> str | None:
    """Why training stops after this epoch (patience or time limit), or None."""
    if config.patience and epochs_without_gain >= config.patience:
        return f"no better {config.select_by} for {config.patience} epochs"
    if config.time_limit_min and time.monotonic() - started > 60 * config.time_limit_min:
        return f"the {config.time_limit_min} min time limit is reached"
    return None


def _log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def train(config: TrainConfig, log: Callable[[str], None] = _log,
          extra_metadata: dict[str, Any] | None = None) -> TrainResult:
    """Run one training, as follows.

    Data: the training splits of one or more Speech Commands-layout folders (e.g. a
    synthetic corpus plus real recordings), validated on their validation splits, or on
    those of ``validation_dirs`` instead (e.g. only the real recordings, so that the epoch
    kept is the best on real speech rather than on a synthetic validation split ten times
    its size; a folder named there need not be trained on). Each epoch is drawn afresh
    from a seeded generator:

    - every clip of folder i appears ``repeats[i]`` times (a fraction is drawn at random),
      so a small real set can be oversampled beside a large synthetic one;
    - ``word_balance`` a in [0, 1] resamples the vocabulary clips with weights
      n_word^-a (0: as they come, 1: every word equally often);
    - ``unknown_ratio`` fixes the share of unknown-word clips among the words (None: as they
      come); ``silence_ratio`` adds generated "nothing said" clips as that share of the
      epoch. The epoch's composition is printed and stored with the model.

    With waveform augmentation on, features are computed per batch from the augmented
    clips; otherwise the cached clean features are used directly. Given a seed, the same
    data and the same torch thread count, a CPU run is deterministic.

    Outputs in ``out_dir``: ``model.pt`` (the epoch with the lowest validation figure named
    by ``select_by``), ``history.csv`` (per-epoch train/validation RMSE and validation
    metrics), ``history.png`` (the paper's Fig. 4 kind of plot) and ``train_summary.json``.
    """
    config.validate()
    started = time.monotonic()
    if config.num_threads:
        torch.set_num_threads(config.num_threads)
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    out_dir = pathlib.Path(config.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)

    init, vocabulary, feature = _starting_point(config)

    folders, val_folders, repeats, train_data, val_data = load_training_splits(config)
    bank, bank_source = _noise_bank(folders, config.seed)
    train_clean = cached_features(train_data.clips, train_data.waveforms, feature,
                                  config.cache_dir)
    val_clean = cached_features(val_data.clips, val_data.waveforms, feature, config.cache_dir)

    if init is not None and not config.renormalise:
        normaliser = init.normaliser
    else:
        normaliser = FeatureNormaliser.fit(train_clean, config.per_utterance)
    val_inputs = normaliser.apply(val_clean)
    val_targets = np.stack([vocabulary.trajectory(w) for w in val_data.words])
    train_targets = np.stack([vocabulary.trajectory(w) for w in train_data.words])

    model = _model_to_train(config, init, feature)
    optimiser = torch.optim.Adam([p for p in model.parameters() if p.requires_grad],
                                 lr=config.learning_rate, weight_decay=config.weight_decay)

    first_composition, silence_features = silence_pool_features(
        config, feature, train_data, vocabulary, repeats, bank, rng)
    make_batch = _BatchMaker(config, feature, normaliser, train_data, train_clean, train_targets,
                             bank, silence_features)

    data_summary = _data_summary(config, folders, val_folders, repeats, train_data, val_data,
                                 bank_source, first_composition)
    log(f"training on {len(train_data.clips)} clips ({data_summary['training_speakers']} speakers)"
        f", validating on {len(val_data.clips)} ({data_summary['validation_speakers']} speakers); "
        f"noise: {bank_source}")
    log(f"epoch composition: {first_composition['clips_per_epoch']} clips, "
        f"unknown {first_composition['unknown_share']:.1%}, silence "
        f"{first_composition['silence_share']:.1%}, words {first_composition['per_word']}")

    run = _Run(config, model, optimiser, make_batch, train_data, val_data, val_inputs,
               val_targets, vocabulary, repeats, feature, normaliser, data_summary,
               run_options(config), extra_metadata or {}, started, out_dir, log)
    history, best_epoch, best_val_rmse = _fit(run)
    return _finish(run, history, best_epoch, best_val_rmse)


def _starting_point(config: TrainConfig) -> tuple[Checkpoint | None, Vocabulary,
                                                  FeatureConfig]:
    """``--init``'s checkpoint (or None), the vocabulary and the feature trained on."""
    init: Checkpoint | None = (load_checkpoint(config.init_checkpoint)
                               if config.init_checkpoint else None)
    if config.vocabulary_path is not None:
        vocabulary = load_vocabulary(config.vocabulary_path)
    else:
        vocabulary = init.vocabulary if init else load_vocabulary()
    return init, vocabulary, init.feature_config if init else config.feature


@dataclasses.dataclass
class _Run:
    """What the epochs of one :func:`train` share."""

    config: TrainConfig
    model: TrajCNN
    optimiser: torch.optim.Optimizer
    make_batch: Callable
    train_data: Any
    val_data: Any
    val_inputs: np.ndarray
    val_targets: np.ndarray
    vocabulary: Vocabulary
    repeats: list
    feature: FeatureConfig
    normaliser: FeatureNormaliser
    data_summary: dict[str, Any]
    options: dict[str, Any]
    extra_metadata: dict[str, Any]
    started: float
    out_dir: pathlib.Path
    log: Callable[[str], None]

    @property
    def checkpoint_path(self) -> pathlib.Path:
        return self.out_dir / "model.pt"

    @property
    def csv_path(self) -> pathlib.Path:
        return self.out_dir / "history.csv"


def _fit(run: _Run) -> tuple[list[dict[str, Any]], int, float]:
    """The epochs: train, validate, keep the best by ``select_by``, stop early if told;
    returns the history, the kept epoch and its validation RMSE."""
    config, model, optimiser = run.config, run.model, run.optimiser
    history: list[dict[str, Any]] = []
    best_value = math.inf
    best_epoch = 0
    best_val_rmse = math.inf
    epochs_without_gain = 0
    for epoch in range(config.epochs):
        epoch_started = time.monotonic()
        learning_rate, epoch_rng, batches = start_epoch(epoch, config, optimiser,
                                                        run.train_data, run.vocabulary,
                                                        run.repeats)
        train_rmse = _train_epoch(model, optimiser, batches, run.make_batch, epoch_rng,
                                  f"epoch {epoch + 1}/{config.epochs}", config.progress)
        val_predictions = predict_normalised(model, run.val_inputs)
        val_metrics = trajectory_metrics(val_predictions, run.val_targets, run.val_data.words,
                                         run.vocabulary)
        row: dict[str, Any] = {
            "epoch": epoch + 1,
            "learning_rate": learning_rate,
            "train_rmse": train_rmse,
            **validation_columns(val_metrics),
            "epoch_seconds": time.monotonic() - epoch_started,
            "best": 0,
        }
        value = row[config.select_by]
        if value is not None and value < best_value:
            best_value, best_epoch, best_val_rmse = value, epoch + 1, row["val_rmse"]
            row["best"] = 1
            epochs_without_gain = 0
        else:
            epochs_without_gain += 1
        history.append(row)
        write_history(run.csv_path, history)
        if row["best"]:
            metrics = {
                "best_epoch": best_epoch,
                "selected_by": config.select_by,
                "validation": val_metrics,
                "history": history,
                "data": run.data_summary,
                "options": run.options,
                "training_seconds_so_far": time.monotonic() - run.started,
                "torch_threads": torch.get_num_threads(),
                **run.extra_metadata,
            }
            save_checkpoint(run.checkpoint_path, model, run.feature, run.normaliser,
                            run.vocabulary, metrics)
        run.log(f"epoch {epoch + 1}/{config.epochs}: " + _epoch_line(row))
        reason = stop_reason(config, epochs_without_gain, run.started)
        if reason:
            run.log(f"stopping: {reason}")
            break
    return history, best_epoch, best_val_rmse


def _finish(run: _Run, history: list[dict[str, Any]], best_epoch: int,
            best_val_rmse: float) -> TrainResult:
    """The history plot and ``train_summary.json``; the run's result."""
    png_path: pathlib.Path | None = plot_history(
        history, run.out_dir / "history.png",
        f"TrajCNN {run.feature.name}, conv2 {run.model.conv2_channels}: RMSE per epoch",
        baseline_val_rmse=float(np.sqrt(np.mean(np.square(run.val_targets)))))
    summary = {
        "checkpoint": str(run.checkpoint_path),
        "best_epoch": best_epoch,
        "selected_by": run.config.select_by,
        "best_val_rmse": best_val_rmse,
        "epochs_run": len(history),
        "training_seconds": time.monotonic() - run.started,
        "torch_threads": torch.get_num_threads(),
        "data": run.data_summary,
        "options": run.options,
        **run.extra_metadata,
    }
    summary_path = run.out_dir / "train_summary.json"
    summary_path.write_text(json.dumps(summary, indent=2, default=str) + "\n")
    run.log(f"kept epoch {best_epoch} (val RMSE {best_val_rmse:.4f}) in "
            f"{run.checkpoint_path}; {summary['training_seconds']:.0f} s in all")
    return TrainResult(run.checkpoint_path, run.csv_path, png_path, summary_path, best_epoch,
                       best_val_rmse, history)


def _model_to_train(config: TrainConfig, init: Checkpoint | None,
                    feature: FeatureConfig) -> TrajCNN:
    """``--init``'s network, or a fresh Table I network for the feature."""
    if init is not None:
        model = init.model
        model.final_leak_slope = config.final_leak_slope
    else:
        model = TrajCNN(feature.shape, conv2_channels=config.conv2_channels,
                        dropout=config.dropout, final_leak_slope=config.final_leak_slope)
    if config.freeze_all_but_last:
        model.freeze_all_but_last()
    return model


def _data_summary(config: TrainConfig, folders: list, val_folders: list, repeats: list,
                  train_data: Any, val_data: Any, bank_source: str,
                  first_composition: dict) -> dict[str, Any]:
    """What the run was trained and validated on, stored with the model."""
    return {
        "folders": [str(folder.root) for folder in folders],
        "validation_folders": [str(folder.root) for folder in val_folders],
        "repeats": repeats,
        "official_split_lists": [folder.uses_official_lists for folder in folders],
        "split_percent": {"validation": config.validation_percent,
                          "testing": config.testing_percent},
        "training_words": dict(sorted(collections.Counter(train_data.words).items())),
        "validation_words": dict(sorted(collections.Counter(val_data.words).items())),
        "training_speakers": len({(c.speaker, s) for c, s in zip(train_data.clips,
                                                                 train_data.sources,
                                                                 strict=True)}),
        "validation_speakers": len({(c.speaker, s) for c, s in zip(val_data.clips,
                                                                   val_data.sources,
                                                                   strict=True)}),
        "noise": bank_source,
        "epoch_composition": first_composition,
    }


def _train_epoch(model: TrajCNN, optimiser: torch.optim.Optimizer, batches: Any,
                 make_batch: Callable, epoch_rng: np.random.Generator, label: str,
                 progress: bool) -> float:
    """One pass over the epoch's batches; the training RMSE."""
    from tqdm import tqdm

    model.train()
    squared_sum, seen = 0.0, 0
    bar = tqdm(batches, desc=label, unit="batch", disable=not progress, leave=False,
               file=sys.stderr)
    for batch in bar:
        inputs, targets = make_batch(batch, epoch_rng)
        loss = functional.mse_loss(model(inputs), targets)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        squared_sum += loss.item() * len(batch)
        seen += len(batch)
        bar.set_postfix(rmse=f"{math.sqrt(squared_sum / seen):.4f}")
    bar.close()
    return math.sqrt(squared_sum / seen)


def _epoch_line(row: dict[str, Any]) -> str:
    """An epoch's figures in one log line."""
    return (f"lr {row['learning_rate']:.2e}  train RMSE {row['train_rmse']:.4f}  val RMSE "
            f"{row['val_rmse']:.4f}  paper-weighted {_fmt(row['val_paper_weighted_rmse'])}  "
            f"command acc {_fmt(row['val_command_accuracy'])}  false act "
            f"{_fmt(row['val_false_activation_rate'])}  {row['epoch_seconds']:.1f} s"
            + ("  *kept*" if row["best"] else ""))


def _fmt(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.4f}"
