#!/usr/bin/env bash
# The offline TTS corpora the default model is trained and tested with (model card).
# Usage: bash scripts/make_training_corpora.sh [OUT_ROOT]   (default: .. beside the repo)
# Voices: the training families below; the held-out families (flite rms, espeak Annie,
# f2, klatt4, m3, travis) say only the held-out corpus. Words: the Debian dictionary
# split by word_lists (one word in ten held out by hash).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
OUT="${1:-$ROOT/..}"
NOISE="$ROOT/../shared/data/speech_commands_real/_background_noise_"
JOBS="${JOBS:-2}"
# shellcheck disable=SC1091
source "$ROOT/env.sh"
TRAIN_VOICES='espeak-en-us,espeak-en-gb,espeak-en-gb-scotland,espeak-en-gb-x-gbclan,espeak-en-gb-x-rp,espeak-en-gb-x-gbcwmd,espeak-en-029,espeak-en-us-nyc,espeak-*-m1,espeak-*-m2,espeak-*-m4,espeak-*-m5,espeak-*-m6,espeak-*-m7,espeak-*-m8,espeak-*-f1,espeak-*-f3,espeak-*-f4,espeak-*-f5,espeak-*-croak,espeak-*-klatt,espeak-*-klatt2,espeak-*-klatt3,espeak-*-klatt5,espeak-*-klatt6,espeak-*-adam,espeak-*-Alex,espeak-*-Alicia,espeak-*-Andrea,espeak-*-Andy,espeak-*-AnxiousAndy,espeak-*-antonio,espeak-*-aunty,espeak-*-belinda,espeak-*-benjamin,espeak-*-boris,espeak-*-caleb,espeak-*-david,espeak-*-Denis,espeak-*-Diogo,espeak-*-ed,espeak-*-edward,espeak-*-edward2,espeak-*-Gene,espeak-*-Gene2,espeak-*-grandma,espeak-*-grandpa,espeak-*-gustave,espeak-*-Henrique,espeak-*-Hugo,espeak-*-iven,espeak-*-iven2,espeak-*-iven3,espeak-*-iven4,espeak-*-Jacky,espeak-*-john,espeak-*-kaukovalta,espeak-*-Lee,espeak-*-linda,espeak-*-marcelo,espeak-*-Marco,espeak-*-Mario,espeak-*-max,espeak-*-Michael,espeak-*-michel,espeak-*-miguel,espeak-*-Mike,espeak-*-Nguyen,espeak-*-norbert,espeak-*-pablo,espeak-*-paul,espeak-*-pedro,espeak-*-quincy,espeak-*-RicishayMax,espeak-*-RicishayMax2,espeak-*-RicishayMax3,espeak-*-rob,espeak-*-robert,espeak-*-sandro,espeak-*-shelby,espeak-*-steph,espeak-*-steph2,espeak-*-steph3,espeak-*-Storm,espeak-*-victor,espeak-*-zac,espeak-*-anika,flite-kal16-*,flite-awb-*,flite-slt-*,festival-*'
HELDOUT_VOICES='flite-rms-*,espeak-*-Annie,espeak-*-f2,espeak-*-klatt4,espeak-*-m3,espeak-*-travis'
# 1. Commands, the 82 short unknown words of synth.UNKNOWN_WORDS, and noise-only clips.
speech-hand synth --out "$OUT/synth_commands" --seed 0 --clips-per-word 150 \
    --unknown-clips-per-word 10 --silence-clips 300 --noise-dir "$NOISE" --jobs "$JOBS" \
    --voices "$TRAIN_VOICES" --quiet
# 2. 4,000 everyday words of the dictionary's training split, one clip each.
speech-hand synth --out "$OUT/synth_broad" --seed 2 --words none \
    --unknown-words broad:training:4000 --unknown-clips-per-word 1 --silence-clips 0 \
    --noise-dir "$NOISE" --jobs "$JOBS" --voices "$TRAIN_VOICES" --quiet
# 3. Round 2e's negatives (model card): 8,000 more everyday training-split words (the next
#    of synth_broad's draw order), and 222 that sound or are spelled near a command, 3 each.
#    The lists are written by experiments/round2/negatives.py --make-corpora.
speech-hand synth --out "$OUT/synth_neg_broad" --seed 4 --words none \
    --unknown-words "@$ROOT/scripts/corpora/synth_neg_broad.txt" --unknown-clips-per-word 1 \
    --silence-clips 0 --noise-dir "$NOISE" --jobs "$JOBS" --voices "$TRAIN_VOICES" --quiet
speech-hand synth --out "$OUT/synth_neg_near" --seed 5 --words none \
    --unknown-words "@$ROOT/scripts/corpora/synth_neg_near.txt" --unknown-clips-per-word 3 \
    --silence-clips 0 --noise-dir "$NOISE" --jobs "$JOBS" --voices "$TRAIN_VOICES" --quiet
# 4. Held out (never trained on): held-out voices saying the commands and 600 words of
#    the dictionary's held-out split.
speech-hand synth --out "$OUT/synth_heldout_words" --seed 3 --clips-per-word 30 \
    --unknown-words broad:heldout:600 --unknown-clips-per-word 2 --silence-clips 0 \
    --noise-dir "$NOISE" --jobs "$JOBS" --voices "$HELDOUT_VOICES" --quiet
