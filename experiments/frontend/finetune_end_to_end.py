"""The front end fine-tuned end to end with the head, measured on one CV fold.

Fine-tuning all layers costs a forward and backward pass of the 328k-weight front end
per clip and step (no cached maps), about 100x the head alone on this 2-core machine, so
it is measured on fold 1 of the same 5-fold speaker-grouped split as
experiments/frontend/frontend_levers.py, not on all five: the frozen head is trained first (the
shipped recipe), scored on the fold, then every layer is fine-tuned at a small learning
rate on freshly augmented placements and the fold is scored again with the changed
front end.

    .venv/bin/python experiments/frontend/finetune_end_to_end.py [--epochs 3] [--lr 3e-5]

Writes experiments/frontend/results/finetune_end_to_end.json.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import pathlib
import sys
import time

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "src" / "traj_cnn"))

from frontend_levers import BASE, data_dirs  # noqa: E402
from traj_cnn.datasets.speech_commands import SpeechCommandsFolder, load_waveforms  # noqa: E402
from traj_cnn.runtime.embedding_feature import place_clip  # noqa: E402
from traj_cnn.runtime.utterance_detector import DetectorConfig  # noqa: E402
from traj_cnn.training.embedding_training import (  # noqa: E402
    ClipSet,
    EmbeddingTrainConfig,
    crop,
    default_cache_dir,
    finetune_end_to_end,
    load_data,
    predict_maps,
    report_for,
    speaker_folds,
    train_head,
)


def main() -> int:
    """Frozen head vs end-to-end fine-tuning on one fold."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--clips-per-epoch", type=int, default=1536)
    parser.add_argument("--lr", type=float, default=3e-5)
    parser.add_argument("--fold", type=int, default=0)
    args = parser.parse_args()
    import torch

    torch.set_num_threads(2)
    config = EmbeddingTrainConfig(
        data_dirs=data_dirs("all"), out_dir=REPO / "out" / "finetune", cv_folds=5,
        heldout_dirs=[REPO.parent / "synth_heldout_words"], cache_dir=default_cache_dir(),
        progress=False, batch_size=32, **BASE)
    data = load_data(config, log=print)
    folds = speaker_folds(data.real.clips, 5, config.seed)
    train_set = ClipSet.join([data.real.subset(np.flatnonzero(folds != args.fold)),
                              data.synth])
    test_set = data.real.subset(np.flatnonzero(folds == args.fold))
    head_config = copy.copy(config)
    head_config.batch_size = 128
    head, normaliser, _ = train_head(train_set, data.vocabulary, head_config, config.seed,
                                     print)
    frozen = report_for(predict_maps(head, normaliser, crop(test_set.maps[0], 16)), test_set,
                        data.vocabulary)
    bank = [n for d in config.data_dirs for n in SpeechCommandsFolder(d).background_noise()]
    front_end = data.front_end
    run = finetune_end_to_end(front_end, head, normaliser, train_set.clips,
                              train_set.synthetic, data.vocabulary, config, bank,
                              args.epochs, args.clips_per_epoch, args.lr, log=print)
    started = time.monotonic()
    detector = DetectorConfig()
    spans = np.stack([place_clip(w, 16, detector)[0] for w in
                      load_waveforms(test_set.clips).astype(np.float64)])
    tuned_maps = front_end.embed_numpy(spans)
    tuned = report_for(predict_maps(head, normaliser, tuned_maps), test_set, data.vocabulary)
    keys = ("paper_weighted_rmse", "command_accuracy", "false_activation_rate", "rmse")
    result = {
        "fold": args.fold + 1, "fold_clips": len(test_set.clips),
        "epochs": args.epochs, "clips_per_epoch": args.clips_per_epoch, "lr": args.lr,
        "frozen_head": {k: frozen[k] for k in keys},
        "end_to_end": {k: tuned[k] for k in keys},
        "finetune": run, "rescore_seconds": time.monotonic() - started,
        "load": os.getloadavg(),
    }
    print(json.dumps(result, indent=2))
    out = REPO / "experiments" / "frontend" / "results" / "finetune_end_to_end.json"
    out.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
