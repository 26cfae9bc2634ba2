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
# An override is 1-33: the other lanes add 33 and 66, and ROS keeps domains to 0-101 on Linux.
BASE_DOMAIN="${SPEECH_HAND_TEST_DOMAIN_ID:-$(( (RANDOM % 33) + 1 ))}"
MODEL_DOMAIN=$BASE_DOMAIN GRAPH_DOMAIN=$(( BASE_DOMAIN + 33 )) FAULT_DOMAIN=$(( BASE_DOMAIN + 66 ))
echo "[test] ROS_DOMAIN_ID=$MODEL_DOMAIN, $GRAPH_DOMAIN and $FAULT_DOMAIN"

rm -rf build/*/pytest.xml build/*/test_results log/test_groups
# Three lanes side by side, each in its own domain, one package (or file set) after another:
# the model's CPU-bound tests; the other packages' tests, most of them graphs that wait on
# real time; and the two longest real-time files (the chaos schedule, the link faults;
# deselected in the second lane, as "--ignore" would be colcon's --ignore-user-meta), then
# bench/ and experiments/ (not colcon packages). The gate reads their JUnit files too.
# Output is printed per package as it ends; --durations: where the time goes.
MODEL_GROUP=(traj_cnn hand_bringup speech_hand_cli)
FAULT_TESTS=(test/test_chaos_short.py test/test_two_hosts.py)
PYTEST_EXTRA=("$@")
run_group() {  # run_group NAME DOMAIN colcon-selection... -- extra pytest arguments...
    local name=$1 domain=$2
    shift 2
    local selection=()
    while (( $# )) && [[ $1 != -- ]]; do selection+=("$1"); shift; done
    (( $# )) && shift
    ROS_DOMAIN_ID=$domain colcon --log-base "log/test_groups/$name" test \
        --base-paths msg_defs src tests --executor sequential "${selection[@]}" \
        --event-handlers console_cohesion+ \
        --pytest-args -p no:cacheprovider -ra --durations=15 "$@" "${PYTEST_EXTRA[@]}"
}
run_fault_lane() {  # pytest's exit status 1 is failed tests (the gate says which); others
    local rc=0     # mean it could not run them, which fails the run below
    (cd tests && ROS_DOMAIN_ID=$FAULT_DOMAIN python -m pytest "${FAULT_TESTS[@]}" \
        -p no:cacheprovider -ra --durations=15 --junit-prefix=speech_hand_tests \
        --junit-xml="$ROOT/build/speech_hand_tests_faults/pytest.xml" "${PYTEST_EXTRA[@]}") \
        || rc=$?
    ROS_DOMAIN_ID=$FAULT_DOMAIN python -m pytest bench experiments -p no:cacheprovider \
        -ra --durations=10 --junitxml=build/bench_experiments/pytest.xml || rc=$(( rc > 1 ? rc : $? ))
    return $(( rc > 1 ? rc : 0 ))
}
echo "[test] side by side: ${MODEL_GROUP[*]} | every other package | ${FAULT_TESTS[*]##*/}, bench, experiments"
run_group model "$MODEL_DOMAIN" --packages-select "${MODEL_GROUP[@]}" &
model_pid=$!
run_group graph "$GRAPH_DOMAIN" --packages-skip "${MODEL_GROUP[@]}" -- \
    "${FAULT_TESTS[@]/#/--deselect=}" &
graph_pid=$!
run_fault_lane &
fault_pid=$!
model_rc=0 graph_rc=0 fault_rc=0
wait "$model_pid" || model_rc=$?
wait "$graph_pid" || graph_rc=$?
wait "$fault_pid" || fault_rc=$?
echo "[test] colcon test-result --verbose"
colcon test-result --verbose --test-result-base build
# colcon test exits 0 on failing tests but not when a package's tests could not run
if (( graph_rc || model_rc || fault_rc )); then
    echo "[test] tests could not run (graph group $graph_rc, model group $model_rc," \
        "fault lane $fault_rc)" >&2
    exit 1
fi
