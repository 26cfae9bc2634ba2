#!/usr/bin/env bash
# `make test`: set up if needed, build, run every package's tests with colcon (pytest's
# own output on the console), then gate on `colcon test-result`, which is what fails
# the run: `colcon test` itself exits 0 when tests fail.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"

bash scripts/setup.sh
bash scripts/colcon_build.sh
# shellcheck disable=SC1091
source env.sh

# Own DDS domain for this run, discovery on this machine only: parallel runs and a
# developer's live nodes never cross into the tests.
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export ROS_DOMAIN_ID="${SPEECH_HAND_TEST_DOMAIN_ID:-$(( (RANDOM % 100) + 1 ))}"
echo "[test] ROS_DOMAIN_ID=$ROS_DOMAIN_ID"

rm -rf build/*/pytest.xml build/*/test_results
# Sequential: the graph tests start several nodes and time real-time behaviour on 2 cores.
# --durations: each package's slowest tests in the log, where the suite's time goes.
colcon test --base-paths msg_defs src tests --executor sequential \
    --event-handlers console_direct+ --pytest-args -p no:cacheprovider -ra --durations=15 "$@"
# bench/ and experiments/ are not colcon packages: their tests (the peers, the scripts'
# refusals and tables, 2-3 min) run here; the JUnit file joins colcon's in the gate below.
python -m pytest bench experiments -p no:cacheprovider -ra --durations=10 \
    --junitxml=build/bench_experiments/pytest.xml || true
echo "[test] colcon test-result --verbose"
colcon test-result --verbose --test-result-base build
