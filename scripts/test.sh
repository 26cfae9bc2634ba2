#!/usr/bin/env bash
# `make test`: set up if needed, build, run every package's tests with colcon (pytest's
# own output on the console), then gate on `colcon test-result`, which is what fails
# the run: `colcon test` itself exits 0 when tests fail.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"

bash scripts/setup.sh  # builds the workspace when its sources changed
# shellcheck disable=SC1091
source env.sh

# Own DDS domains for this run, discovery on this machine only: parallel runs and a
# developer's live nodes never cross into the tests.
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
BASE_DOMAIN="${SPEECH_HAND_TEST_DOMAIN_ID:-$(( (RANDOM % 50) + 1 ))}"
echo "[test] ROS_DOMAIN_ID=$BASE_DOMAIN and $(( BASE_DOMAIN + 50 ))"

rm -rf build/*/pytest.xml build/*/test_results log/test_groups
# Two groups side by side, each in its own domain, packages in a group one after the other:
# the model's CPU-bound tests beside the graph tests, which mostly wait on real time (both
# are written to pass on a loaded 2-core machine). Output is printed per package as it ends.
# --durations: each package's slowest tests in the log, where the suite's time goes.
MODEL_GROUP=(traj_cnn hand_driver hand_bringup speech_hand_cli)
run_group() {  # run_group NAME DOMAIN colcon-selection...
    local name=$1 domain=$2
    shift 2
    ROS_DOMAIN_ID=$domain colcon --log-base "log/test_groups/$name" test \
        --base-paths msg_defs src tests --executor sequential "$@" \
        --event-handlers console_cohesion+ \
        --pytest-args -p no:cacheprovider -ra --durations=15 "${PYTEST_EXTRA[@]}"
}
PYTEST_EXTRA=("$@")
echo "[test] side by side: ${MODEL_GROUP[*]} | every other package"
run_group model "$BASE_DOMAIN" --packages-select "${MODEL_GROUP[@]}" &
model_pid=$!
run_group graph "$(( BASE_DOMAIN + 50 ))" --packages-skip "${MODEL_GROUP[@]}" &
graph_pid=$!
# bench/ and experiments/ are not colcon packages: their tests (the peers, the scripts'
# refusals and tables, 1-3 min) run as soon as either group is done, in its domain, while
# the other still runs (the graph group ends last on a quiet machine, the model group on a
# busy one); the JUnit file joins colcon's in the gate.
declare -A group_rc=()
first_pid=""
first_rc=0
wait -n -p first_pid "$model_pid" "$graph_pid" || first_rc=$?
group_rc[$first_pid]=$first_rc
domain=$BASE_DOMAIN
[[ $first_pid == "$graph_pid" ]] && domain=$(( BASE_DOMAIN + 50 ))
ROS_DOMAIN_ID=$domain python -m pytest bench experiments -p no:cacheprovider \
    -ra --durations=10 --junitxml=build/bench_experiments/pytest.xml || true
for pid in "$model_pid" "$graph_pid"; do
    if [[ $pid != "$first_pid" ]]; then
        rc=0
        wait "$pid" || rc=$?
        group_rc[$pid]=$rc
    fi
done
model_rc=${group_rc[$model_pid]}
graph_rc=${group_rc[$graph_pid]}
echo "[test] colcon test-result --verbose"
colcon test-result --verbose --test-result-base build
# colcon test exits 0 on failing tests but not when a package's tests could not run
if (( graph_rc || model_rc )); then
    echo "[test] colcon test itself failed (graph group $graph_rc, model group $model_rc)" >&2
    exit 1
fi
