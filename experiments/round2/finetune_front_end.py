"""Round 2l (README.md here): the front end fine-tuned end to end with the shipped head.

Per outer fold the shipped recipe is trained on the cached maps exactly as round 2g's
outer model (same data, seed and two grids), scored, and then speech_embedding and the
head are fine-tuned together on freshly augmented placements of the same training clips
(the word network stays frozen; its vector is computed for each new placement). The fold
is scored again with the changed front end. One fixed recipe, no inner choice, so the
outer rows are already the nested estimate.

    .venv/bin/python experiments/round2/finetune_front_end.py --outer 0,1,2   # one per core
    .venv/bin/python experiments/round2/finetune_front_end.py --outer 3,4
    .venv/bin/python experiments/round2/finetune_front_end.py --combine
"""

from __future__ import annotations

import copy
import math
import pathlib
import sys
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import relaxed_offset  # noqa: E402
import torch  # noqa: E402
import variants  # noqa: E402
from levers import RESULTS, ClipSet  # noqa: E402
from relaxed_offset import OFFSETS  # noqa: E402
from torch.nn import functional  # noqa: E402
from traj_cnn.datasets.speech_commands import load_waveforms  # noqa: E402
from traj_cnn.runtime.embedding_feature import DEFAULT_AUGMENT, place_clip  # noqa: E402
from traj_cnn.runtime.utterance_detector import DetectorConfig  # noqa: E402
from traj_cnn.training.embedding_training import (  # noqa: E402
    class_index,
    crop,
    sampling_weights,
    train_head,
)
from two_grid import EVAL, outer_data, outputs  # noqa: E402

# the fine-tuning recipe, fixed before the run (README.md: round 2l)
EPOCHS, CLIPS_PER_EPOCH, BATCH, LEARNING_RATE = 2, 4000, 64, 3e-5
FRAMES = 16
ROWS = ("shipped", "finetuned")  # two grids; "_one" rows: the 40 ms grid alone
REFERENCE, CANDIDATE = "shipped|1.5", "finetuned|1.5"
OUT = RESULTS / "finetune_front_end"


def names() -> list[str]:
    """Every row "row|b" (the reference first), two grids then one."""
    rows = [*ROWS, *(f"{r}_one" for r in ROWS)]
    return [REFERENCE] + [f"{r}|{b}" for r in rows for b in OFFSETS if f"{r}|{b}" != REFERENCE]


def cosine_rate(step: int, total: int) -> float:
    """The learning rate at ``step`` of ``total``: cosine decay from LEARNING_RATE."""
    return LEARNING_RATE * 0.5 * (1 + math.cos(math.pi * step / total))


def finetune(front_end, head, normaliser, train: ClipSet, vocabulary, config, bank, network,
             seed: int) -> dict:
    """Fine-tune ``front_end`` and ``head`` in place on fresh augmented placements of
    ``train``'s clips (MSE + the recipe's cross-entropy); returns the head and history."""
    torch.manual_seed(seed)
    rng = np.random.default_rng([seed, 77])
    probability = sampling_weights(train, vocabulary, config)
    targets = np.stack([vocabulary.trajectory(w) for w in train.words]).astype(np.float32)
    classes = class_index(train.words, vocabulary)
    mean = torch.from_numpy(normaliser.mean[:, None].astype(np.float32))
    inverse_std = torch.from_numpy((1.0 / normaliser.std)[:, None].astype(np.float32))
    parameters = [*front_end.parameters(), *head.parameters()]
    optimiser = torch.optim.Adam(parameters, lr=LEARNING_RATE)
    steps = CLIPS_PER_EPOCH // BATCH
    detector = DetectorConfig()  # the one the cached placements used
    started, step, history = time.monotonic(), 0, []
    for _ in range(EPOCHS):
        front_end.train()
        front_end.embedding.stem_norm.eval()  # its statistics stay the pretrained ones
        head.train()
        squared, seen = 0.0, 0
        for _ in range(steps):
            index = rng.choice(len(train.clips), size=BATCH, p=probability)
            waves = load_waveforms([train.clips[i] for i in index]).astype(np.float64)
            spans = np.stack([place_clip(w, FRAMES, detector, rng, DEFAULT_AUGMENT, bank)[0]
                              for w in waves]).astype(np.float32)
            word = torch.from_numpy(np.asarray(network.embed(list(spans), "end"), np.float32))
            for group in optimiser.param_groups:
                group["lr"] = cosine_rate(step, EPOCHS * steps)
            maps = (front_end(torch.from_numpy(spans)) - mean) * inverse_std
            output, logits = head.forward_with_logits(maps, word)
            loss = functional.mse_loss(output, torch.from_numpy(targets[index]))
            total = loss + config.ce_weight * functional.cross_entropy(
                logits, torch.from_numpy(classes[index]))
            optimiser.zero_grad(set_to_none=True)
            total.backward()
            optimiser.step()
            squared, seen, step = squared + loss.item() * BATCH, seen + BATCH, step + 1
        history.append({"train_rmse": math.sqrt(squared / seen),
                        "seconds": time.monotonic() - started})
        print(f"  fine-tune epoch {len(history)}/{EPOCHS}: train RMSE "
              f"{history[-1]['train_rmse']:.4f}, {history[-1]['seconds']:.0f} s",
              file=sys.stderr, flush=True)
    front_end.eval()
    return {"head": head.eval(), "history": history, "seconds": time.monotonic() - started}


def logits_of(front_end, head, normaliser, cache, sets: dict[int, ClipSet],
              reembed: bool) -> dict[int, np.ndarray]:
    """Each grid's logits: from the cached maps, or (``reembed``) from ``front_end``'s
    maps of the same evaluation spans; the word vectors are the cached ones either way."""
    out = {}
    for offset, clip_set in sets.items():
        if reembed:
            maps = np.concatenate([front_end.embed_numpy(np.stack(cache.spans(
                clip_set.clips[i:i + 64], 0, offset if offset != EVAL else None)))
                for i in range(0, len(clip_set.clips), 64)])
        else:
            maps = np.asarray(clip_set.maps[0], np.float32)
        inputs = normaliser.apply(np.asarray(crop(maps, FRAMES), np.float32))
        with torch.inference_mode():
            out[offset] = head.logits(torch.from_numpy(inputs), torch.from_numpy(
                np.asarray(clip_set.word_vectors[0], np.float32))).numpy()
    return out


def scored(test_logits, held_logits, table, test_set, heldout_set, vocabulary) -> dict:
    """Outer rows of one model on two grids ("two") and on the 40 ms grid ("one")."""
    return variants.outer_scores(("one", "two"), lambda part, m, b: outputs(
        test_logits if part == "real" else held_logits, table, m, b), test_set, heldout_set,
        vocabulary)


def run_outer(fold: int, real: dict[int, ClipSet], synth: ClipSet, extra: ClipSet,
              heldout: dict[int, ClipSet], vocabulary, folds: np.ndarray, cache,
              network) -> dict:
    """One outer fold: the shipped model's rows, then the fine-tuned one's."""
    started = time.monotonic()
    test_index = np.flatnonzero(folds == fold)
    train_set = ClipSet.join([real[EVAL].subset(np.flatnonzero(folds != fold)), synth, extra])
    config = relaxed_offset.shipped_config()
    head, normaliser, _ = train_head(train_set, vocabulary, config, fold, lambda _m: None)
    table = head.table.numpy().copy()
    test = {o: s.subset(test_index) for o, s in real.items()}
    # the re-embedding path, checked on the unchanged front end against the cached maps
    cached = logits_of(cache.front_end, head, normaliser, cache, test, False)
    again = logits_of(cache.front_end, head, normaliser, cache, test, True)
    reembed_gap = max(float(np.abs(cached[o] - again[o]).max()) for o in cached)
    print(f"outer {fold}: re-embedded logits differ from the cached by <= {reembed_gap:.4f}",
          file=sys.stderr, flush=True)
    tuned = copy.deepcopy(cache.front_end)
    run = finetune(tuned, copy.deepcopy(head), normaliser, train_set, vocabulary, config,
                   cache.bank, network, fold)
    rows = {}
    for name, front_end, model, reembed in (("shipped", cache.front_end, head, False),
                                            ("finetuned", tuned, run.pop("head"), True)):
        by_grid = scored(logits_of(front_end, model, normaliser, cache, test, reembed),
                         logits_of(front_end, model, normaliser, cache, heldout, reembed),
                         table, test[EVAL], heldout[EVAL], vocabulary)
        rows[name], rows[f"{name}_one"] = by_grid["two"], by_grid["one"]
    return variants.outer_result(fold, {n: {} for n in names()}, CANDIDATE, rows, started,
                                 finetune=run, reembed_gap=reembed_gap)


def combine() -> int:
    """Every row's outer figures from the fold files (no inner choice: fixed recipe)."""

    def what(name: str, _out: dict) -> str:
        if name == "nested":
            return "the fine-tuned recipe at b = 1.5 (fixed, no inner choice)"
        row, b = name.split("|")
        grids = "the 40 ms grid alone" if row.endswith("_one") else "two grids"
        model = ("front end and head fine-tuned end to end" if row.startswith("finetuned")
                 else "the shipped recipe")
        return f"{model}, {grids}, relaxed logit - {b}"

    out = variants.combine_folds(OUT, names(), REFERENCE, lambda _pooled: CANDIDATE, what,
                                 lambda runs: {"finetune": {
                                     "epochs": EPOCHS, "clips_per_epoch": CLIPS_PER_EPOCH,
                                     "batch": BATCH, "learning_rate": LEARNING_RATE,
                                     "seconds": [r["finetune"]["seconds"] for r in runs]}})
    return 0 if out else 1


def main() -> int:
    """Run the named outer folds (one JSON each) or combine them."""
    return variants.fold_main(__doc__.splitlines()[0], combine, run_folds)


def run_folds(outer: list[int]) -> None:
    """Load every set once, then run and write each named outer fold."""
    real, synth, extra, heldout, vocabulary, folds, cache, network = outer_data()
    variants.write_folds(OUT, outer, lambda fold: run_outer(
        fold, real, synth, extra, heldout, vocabulary, folds, cache, network))


if __name__ == "__main__":
    sys.exit(main())
