#!/usr/bin/env bash
# `make test-fast`: the unit tests for the edit loop (under 2 minutes): every package's
# tests that start no ROS node or process, less the few that train a model. `make test`
# runs everything, these included.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
bash scripts/setup.sh >/dev/null
# shellcheck disable=SC1091
source env.sh
SLOW=(test_adapt.py test_personalization.py test_posterior_personalization.py
      test_training.py test_default_model.py test_embedding_training.py test_real_data.py
      test_word_gate.py test_speaker_cohort.py test_voice_conversion.py
      test_alsa_microphone.py)
files=()
for f in src/*/test/test_*.py; do
    name="$(basename "$f")"
    if grep -qE 'rclpy\.init|node_process|ManagedProcess|subprocess|create_node' "$f"; then
        continue
    fi
    if [[ " ${SLOW[*]} " == *" $name "* ]]; then continue; fi
    files+=("$f")
done
exec python -m pytest -q -p no:cacheprovider "${files[@]}" "$@"
