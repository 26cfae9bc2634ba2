"""Train the paper's CNN on folders in the Speech Commands layout: `speech-hand train`.

Adam on the MSE between predicted and vocabulary trajectories; the epoch with the
lowest validation figure is kept. Writes OUT/model.pt, OUT/history.csv (per-epoch
train/validation RMSE), OUT/history.png and OUT/train_summary.json.

Combine folders with repeated --data and oversample one with --repeat (one value per
--data, in order); --validate-on DIR picks the kept epoch on that folder's validation
split alone. Fine-tune with --init CKPT (feature, normalisation and architecture kept),
optionally with --freeze-all-but-last and a new --vocabulary. --feature
speech_embedding trains a head on the frozen pretrained front end.

Example:
  speech-hand train --data ../shared/data/speech_commands_real --out runs/real --epochs 30
See docs/model.md#training-your-own.
"""

from __future__ import annotations

import argparse
import pathlib
import shlex
import sys

FEATURE_OPTIONS = ("feature", "n_mels", "n_mfcc", "fmin_hz", "fmax_hz")


def _add_data_arguments(parser: argparse.ArgumentParser) -> None:
    """`train`'s arguments for the clips trained on and how they are split and drawn."""
    data = parser.add_argument_group("data")
    data.add_argument("--data", action="append", required=True, type=pathlib.Path,
                      metavar="DIR", help="folder in the Speech Commands layout (repeatable)")
    data.add_argument("--repeat", action="append", type=float, metavar="R",
                      help="per --data, in order: how many times its clips appear per epoch "
                           "(fractions drawn at random; default 1 each)")
    data.add_argument("--validate-on", action="append", type=pathlib.Path, metavar="DIR",
                      help="validate (and pick the kept epoch) on this folder's validation "
                           "split instead of every --data folder's (repeatable; it need not "
                           "be a --data folder)")
    data.add_argument("--out", required=True, type=pathlib.Path, metavar="DIR",
                      help="run folder for model.pt, history.csv/png, train_summary.json")
    data.add_argument("--vocabulary", type=pathlib.Path, metavar="YAML",
                      help="word -> trajectory file (default: the packaged one, or --init's)")
    data.add_argument("--validation-percent", type=float, default=10.0,
                      help="speaker-hash share for validation when a folder has no lists")
    data.add_argument("--testing-percent", type=float, default=10.0,
                      help="speaker-hash share held out for testing (never trained on)")
    data.add_argument("--unknown-ratio", type=float, metavar="SHARE",
                      help="share of unknown-word clips among spoken clips per epoch "
                           "(default: as in the data)")
    data.add_argument("--silence-ratio", type=float, default=0.1, metavar="SHARE",
                      help="share of generated silence clips per epoch (default 0.1)")
    data.add_argument("--word-balance", type=float, default=0.0, metavar="A",
                      help="resample vocabulary words with weight count^-A (0 natural, "
                           "1 equal; default 0)")


def _add_features_arguments(parser: argparse.ArgumentParser) -> None:
    """`train`'s arguments for the log-spectrogram family of features."""
    features = parser.add_argument_group("features (default: the paper's log spectrogram)")
    features.add_argument("--feature",
                          choices=("log_spectrogram", "log_mel", "mfcc", "speech_embedding"))
    features.add_argument("--n-mels", type=int, help="mel bands for log_mel/mfcc (default 40)")
    features.add_argument("--n-mfcc", type=int, help="coefficients kept for mfcc (default 13)")
    features.add_argument("--fmin-hz", type=float, help="lowest mel frequency (default 20)")
    features.add_argument("--fmax-hz", type=float, help="highest mel frequency (default 8000)")
    features.add_argument("--per-utterance", choices=("none", "gain", "cmvn"),
                          help="per-clip normalisation before the training-set one "
                               "(default none)")


def _add_augmentation_arguments(parser: argparse.ArgumentParser) -> None:
    """`train`'s arguments for waveform and SpecAugment augmentation."""
    augment = parser.add_argument_group("augmentation")
    augment.add_argument("--no-augment", action="store_true",
                         help="switch off shift, gain and noise (uses cached features)")
    augment.add_argument("--time-shift-ms", type=float, default=100.0)
    augment.add_argument("--gain-db", type=float, default=6.0)
    augment.add_argument("--noise-probability", type=float, default=0.5)
    augment.add_argument("--snr-db", type=float, nargs=2, default=(5.0, 25.0),
                         metavar=("MIN", "MAX"))
    augment.add_argument("--speed-range", type=float, default=0.0,
                         help="speed/pitch perturbation: factor in [1-R, 1+R] (default off)")
    augment.add_argument("--vtlp-range", type=float, default=0.0,
                         help="vocal-tract-length warp factor in [1-R, 1+R] (default off)")
    augment.add_argument("--freq-masks", type=int, default=0, help="SpecAugment row masks")
    augment.add_argument("--freq-mask-rows", type=int, default=0, help="their maximum width")
    augment.add_argument("--time-masks", type=int, default=0, help="SpecAugment frame masks")
    augment.add_argument("--time-mask-frames", type=int, default=0, help="their maximum width")


def _add_model_arguments(parser: argparse.ArgumentParser) -> None:
    """`train`'s arguments for the network and the optimiser."""
    model = parser.add_argument_group("model and optimiser")
    model.add_argument("--conv2-channels", type=int, default=256,
                       help="width of the second convolution (paper: 32/128/256)")
    model.add_argument("--dropout", type=float,
                       help="default 0.5 (Table I), 0.2 (temporal_conv head)")
    model.add_argument("--final-leak-slope", type=float, default=0.3,
                       help="leaky slope of the last ReLU while training only (default 0.3; "
                            "0 = Table I's plain ReLU throughout, which with 0.01 stayed at "
                            "the all-zero output on the real set; inference is always the "
                            "plain ReLU)")
    model.add_argument("--epochs", type=int, help="default 30 (20 speech_embedding)")
    model.add_argument("--batch-size", type=int, help="default 64 (128 speech_embedding)")
    model.add_argument("--lr", type=float,
                       help="Adam learning rate (default 1e-3; 2e-3 speech_embedding)")
    model.add_argument("--lr-schedule", choices=("constant", "cosine"), default="constant")
    model.add_argument("--lr-min-factor", type=float, default=0.01,
                       help="cosine schedule ends at lr x this")
    model.add_argument("--warmup-epochs", type=int, default=0)
    model.add_argument("--weight-decay", type=float,
                       help="default 0 (1e-4 speech_embedding)")
    model.add_argument("--seed", type=int, default=0)
    model.add_argument("--select-by", choices=("val_rmse", "val_paper_weighted_rmse"),
                       default="val_rmse", help="validation figure that picks the kept epoch")
    model.add_argument("--patience", type=int, default=0,
                       help="stop after this many epochs without a better kept figure (0 = off)")
    model.add_argument("--time-limit-min", type=float,
                       help="stop after the epoch that passes this many minutes")


def _add_embedding_arguments(parser: argparse.ArgumentParser) -> None:
    """`train`'s arguments for the pretrained front end and its heads."""
    embedding = parser.add_argument_group("pretrained front end (--feature speech_embedding)")
    embedding.add_argument("--head", choices=("temporal_conv", "table1", "posterior"),
                           default="temporal_conv", help="the trajectory head: "
                           "temporal_conv (default, a regressor), table1 (the paper's CNN "
                           "on the map) or posterior (the word posterior times the "
                           "vocabulary's trajectories, trained on their error)")
    embedding.add_argument("--word-network", action="store_true",
                           help="posterior head: also read EfficientWord-Net's word "
                                "embedding of the same audio (about 40 ms per decision)")
    embedding.add_argument("--word-crop", choices=("central", "end"), default="central",
                           help="--word-network: which 1.5 s of the ~2 s span it reads "
                                "(end: the newest, which holds the word's end)")
    embedding.add_argument("--relaxed-offset", type=float, default=0.0,
                           help="posterior head: taken off the relaxed class's logit when "
                                "deciding (not when training), so a doubtful word moves "
                                "the hand more often; 0 to 10, default 0 (the model card "
                                "says how it was chosen)")
    embedding.add_argument("--decision-grids", type=int, choices=(1, 2), default=1,
                           help="how many 80 ms embedding grids, 40 ms apart, each decision "
                                "averages (default 1; 2 costs a second front end and word "
                                "network pass, and depends less on where the grid falls)")
    embedding.add_argument("--ce-weight", type=float, default=1.0,
                           help="posterior head: weight of the word cross-entropy beside "
                                "the trajectory error (default 1)")
    embedding.add_argument("--embedding-frames", type=int, default=16,
                           help="embeddings read, 80 ms apart (default 16: 1.98 s)")
    embedding.add_argument("--channels", type=int, default=128,
                           help="temporal_conv width (default 128)")
    embedding.add_argument("--aux-weight", type=float, default=0.0,
                           help="weight of an auxiliary word cross-entropy while training "
                                "(temporal_conv; the node reads only the trajectory)")
    embedding.add_argument("--real-variants", type=int, default=2,
                           help="augmented placements cached per real clip (default 2)")
    embedding.add_argument("--synth-variants", type=int, default=0,
                           help="augmented placements cached per TTS clip (default 0)")
    embedding.add_argument("--clips-per-epoch", type=int, default=4000)
    embedding.add_argument("--other-share", type=float, default=0.45,
                           help="share of the relaxed class (unknown words, silence) per "
                                "epoch; vocabulary words share the rest equally")
    embedding.add_argument("--real-weight", type=float, default=3.0,
                           help="a real clip is drawn this many times as often as a TTS one")
    embedding.add_argument("--max-clips-per-speaker-word", type=int, default=0,
                           help="at most N real clips of one speaker saying one word, "
                                "chosen by file-name hash (default 0: all)")
    embedding.add_argument("--no-synth-commands", action="store_true",
                           help="train the vocabulary words on real clips only")
    embedding.add_argument("--real-splits", default="training,validation",
                           help="real splits trained on (default training,validation; the "
                                "testing split is scored)")
    embedding.add_argument("--cv-folds", type=int, default=0,
                           help="speaker-grouped cross-validation over all real clips "
                                "instead of one training (0 = off)")
    embedding.add_argument("--heldout", action="append", type=pathlib.Path, default=[],
                           metavar="DIR", help="folder only scored, never trained on "
                           "(held-out TTS voices and words; repeatable)")


def _add_fine_tuning_arguments(parser: argparse.ArgumentParser) -> None:
    """`train`'s arguments for fine-tuning from a checkpoint."""
    tune = parser.add_argument_group("fine-tuning")
    tune.add_argument("--init", type=pathlib.Path, metavar="CKPT",
                      help="start from this checkpoint (its feature and architecture are kept)")
    tune.add_argument("--freeze-all-but-last", action="store_true",
                      help="train only the last dense layer")
    tune.add_argument("--renormalise", action="store_true",
                      help="refit the normalisation on the new data instead of keeping --init's")


def _add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """`train`'s arguments for caching, threads and progress."""
    run_group = parser.add_argument_group("run")
    run_group.add_argument("--cache-dir", type=pathlib.Path,
                           help="feature cache (default ~/.cache/speech-hand/features)")
    run_group.add_argument("--no-cache", action="store_true", help="do not cache features")
    run_group.add_argument("--threads", type=int, help="torch threads (default: torch's choice)")
    run_group.add_argument("--quiet", action="store_true", help="no progress bar")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare `train`'s arguments (kept import-light: torch loads in ``run``)."""
    _add_data_arguments(parser)
    _add_features_arguments(parser)
    _add_augmentation_arguments(parser)
    _add_model_arguments(parser)
    _add_embedding_arguments(parser)
    _add_fine_tuning_arguments(parser)
    _add_run_arguments(parser)


def embedding_config_from_args(args: argparse.Namespace):
    """The EmbeddingTrainConfig the options describe."""
    from traj_cnn.errors import TrajCnnError
    from traj_cnn.training.embedding_training import EmbeddingTrainConfig, default_cache_dir

    if args.init is not None:
        raise TrajCnnError("--init is not supported with --feature speech_embedding")
    splits = tuple(x.strip() for x in args.real_splits.split(",") if x.strip())
    if not splits or set(splits) - {"training", "validation", "testing"}:
        raise TrajCnnError("--real-splits lists training, validation and/or testing")
    config = EmbeddingTrainConfig(
        data_dirs=list(args.data), out_dir=args.out, heldout_dirs=list(args.heldout),
        vocabulary_path=args.vocabulary, embedding_frames=args.embedding_frames,
        head=args.head, channels=args.channels,
        dropout=0.2 if args.dropout is None else args.dropout, aux_weight=args.aux_weight,
        ce_weight=args.ce_weight, word_network=args.word_network, word_crop=args.word_crop,
        relaxed_offset=args.relaxed_offset, decision_grids=args.decision_grids,
        max_clips_per_speaker_word=args.max_clips_per_speaker_word,
        real_variants=0 if args.no_augment else args.real_variants,
        synth_variants=0 if args.no_augment else args.synth_variants,
        epochs=args.epochs or 20, clips_per_epoch=args.clips_per_epoch,
        batch_size=args.batch_size or 128, learning_rate=args.lr or 2e-3,
        weight_decay=1e-4 if args.weight_decay is None else args.weight_decay,
        other_share=args.other_share, real_weight=args.real_weight,
        use_synth_commands=not args.no_synth_commands, cv_folds=args.cv_folds,
        real_splits=splits, validation_percent=args.validation_percent,
        testing_percent=args.testing_percent, seed=args.seed,
        cache_dir=None if args.no_cache else (args.cache_dir or default_cache_dir()),
        num_threads=args.threads, progress=not args.quiet)
    config.validate()
    return config


def run_embedding(args: argparse.Namespace, argv: str) -> int:
    """Train or cross-validate a head on the pretrained front end's map."""
    import json

    from traj_cnn.training.embedding_training import cross_validate, load_data, train_final

    config = embedding_config_from_args(args)
    data = load_data(config, log=_log)
    if config.cv_folds:
        report = cross_validate(config, data)
        report["argv"] = argv
        config.out_dir.mkdir(parents=True, exist_ok=True)
        path = config.out_dir / "cv_report.json"
        path.write_text(json.dumps(report, indent=2) + "\n")
        summary = report["real"]["summary"]
        print(f"{config.cv_folds}-fold speaker-grouped CV over {report['speakers']} real "
              "speakers (mean +- std over folds):")
        for key, value in summary.items():
            if value.get("mean") is not None:
                print(f"  {key:<40}{value['mean']:.4f} +- {value['std']:.4f}")
        if report["heldout_synthetic"]:
            held = report["heldout_synthetic"]["summary"]
            print("held-out synthetic voices/words (mean over fold models):")
            for key, value in held.items():
                if value.get("mean") is not None:
                    print(f"  {key:<40}{value['mean']:.4f}")
        print(f"wrote {path}")
        return 0
    summary = train_final(config, data, extra_metadata={"argv": argv})
    print(f"model: {summary['checkpoint']}")
    for name, report in summary["evaluation"].items():
        print(f"{name}: paper-weighted RMSE {report['paper_weighted_rmse']:.4f}, command "
              f"accuracy {_fmt(report['command_accuracy'])}, false activations "
              f"{_fmt(report['false_activation_rate'])}")
    return 0


def _fmt(value) -> str:
    return "n/a" if value is None else f"{value:.4f}"


def _log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def config_from_args(args: argparse.Namespace):
    """Build the TrainConfig; raises TrajCnnError for conflicting options."""
    from traj_cnn.datasets.augmentation import NO_AUGMENTATION, AugmentConfig
    from traj_cnn.datasets.feature_cache import default_cache_dir
    from traj_cnn.errors import TrajCnnError
    from traj_cnn.runtime.features import FeatureConfig
    from traj_cnn.training.table1_training import TrainConfig

    if args.decision_grids != 1 or args.relaxed_offset:
        raise TrajCnnError("--decision-grids and --relaxed-offset need --feature "
                           "speech_embedding")
    given = {name: getattr(args, name) for name in FEATURE_OPTIONS
             if getattr(args, name) is not None}
    if args.init is not None and given:
        flags = ", ".join("--" + name.replace("_", "-") for name in given)
        raise TrajCnnError(f"--init keeps the checkpoint's feature; drop {flags}")
    if args.init is not None and args.per_utterance is not None and not args.renormalise:
        raise TrajCnnError("--per-utterance with --init also needs --renormalise")
    feature_arguments = {("name" if k == "feature" else k): v for k, v in given.items()}
    feature = FeatureConfig(**feature_arguments)
    masks = dict(freq_masks=args.freq_masks, freq_mask_rows=args.freq_mask_rows,
                 time_masks=args.time_masks, time_mask_frames=args.time_mask_frames)
    if args.no_augment:
        augment = AugmentConfig(**{**NO_AUGMENTATION.to_dict(), **masks})
    else:
        augment = AugmentConfig(
            time_shift_ms=args.time_shift_ms, gain_db=args.gain_db,
            noise_probability=args.noise_probability, snr_db_min=args.snr_db[0],
            snr_db_max=args.snr_db[1], speed_range=args.speed_range,
            vtlp_range=args.vtlp_range, **masks)
    args.epochs = args.epochs or 30
    args.batch_size = args.batch_size or 64
    args.lr = args.lr or 1e-3
    args.dropout = 0.5 if args.dropout is None else args.dropout
    args.weight_decay = args.weight_decay or 0.0
    return TrainConfig(
        data_dirs=list(args.data), out_dir=args.out, repeats=args.repeat,
        validation_dirs=args.validate_on,
        vocabulary_path=args.vocabulary, feature=feature,
        per_utterance=args.per_utterance or "none", augment=augment, epochs=args.epochs,
        batch_size=args.batch_size, learning_rate=args.lr, lr_schedule=args.lr_schedule,
        lr_min_factor=args.lr_min_factor, warmup_epochs=args.warmup_epochs,
        weight_decay=args.weight_decay, seed=args.seed, conv2_channels=args.conv2_channels,
        dropout=args.dropout, final_leak_slope=args.final_leak_slope,
        unknown_ratio=args.unknown_ratio, silence_ratio=args.silence_ratio,
        word_balance=args.word_balance, validation_percent=args.validation_percent,
        testing_percent=args.testing_percent, init_checkpoint=args.init,
        freeze_all_but_last=args.freeze_all_but_last, renormalise=args.renormalise,
        select_by=args.select_by, patience=args.patience, time_limit_min=args.time_limit_min,
        cache_dir=None if args.no_cache else (args.cache_dir or default_cache_dir()),
        num_threads=args.threads, progress=not args.quiet,
    )


def run(args: argparse.Namespace) -> int:
    """Train; print where the model went. Exit 0, or 2 with a message for a user error."""
    from traj_cnn.errors import TrajCnnError
    from traj_cnn.training.table1_training import train

    argv = " ".join(shlex.quote(a) for a in sys.argv)
    if args.feature == "speech_embedding":
        try:
            return run_embedding(args, argv)
        except TrajCnnError as error:
            print(f"speech-hand train: {error}", file=sys.stderr)
            return 2
    try:
        config = config_from_args(args)
        result = train(config, extra_metadata={"argv": argv})
    except TrajCnnError as error:
        print(f"speech-hand train: {error}", file=sys.stderr)
        return 2
    print(f"model: {result.checkpoint_path}")
    print(f"history: {result.history_csv}, {result.history_png}")
    print(f"kept epoch {result.best_epoch}, validation RMSE {result.best_val_rmse:.4f}")
    return 0
