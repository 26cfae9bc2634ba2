# shellcheck shell=bash
# Source me (`source env.sh`) after `make setup`: puts the project venv, the ROS 2 wheels'
# libraries and the built workspace overlay on hand, so the nodes, `speech-hand` and
# `colcon` work in this shell. With a system ROS 2 Jazzy install you don't need this file:
# `source /opt/ros/jazzy/setup.bash && colcon build && source install/setup.bash`.

SPEECH_HAND_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]:-$0}")" && pwd)"
export SPEECH_HAND_ROOT

if [ ! -x "$SPEECH_HAND_ROOT/.venv/bin/python" ]; then
    echo "env.sh: no project venv at $SPEECH_HAND_ROOT/.venv; run 'make setup' first." >&2
    return 1 2>/dev/null || exit 1
fi

# The sourced setup files reference unset variables; tolerate that even under `set -u`.
case $- in *u*) _sh_nounset=1; set +u ;; *) _sh_nounset=0 ;; esac

_sh_prepend() {  # _sh_prepend VAR DIR: put DIR first in the path list VAR, once.
    local var="$1" dir="$2" cur
    cur="${!var:-}"
    case ":$cur:" in
        *":$dir:"*) ;;
        *) export "$var=$dir${cur:+:$cur}" ;;
    esac
}

# shellcheck disable=SC1091
VIRTUAL_ENV_DISABLE_PROMPT=1 source "$SPEECH_HAND_ROOT/.venv/bin/activate"

# The wheels install ROS 2 as an ament prefix inside the venv.
_sh_prepend AMENT_PREFIX_PATH "$VIRTUAL_ENV"
_sh_prepend CMAKE_PREFIX_PATH "$VIRTUAL_ENV"
# What ros_wheels_bootstrapper would otherwise do by re-executing every Python process.
_sh_prepend LD_LIBRARY_PATH "$VIRTUAL_ENV/lib"
for _sh_libs in "$VIRTUAL_ENV"/lib/python3.11/site-packages/ros_*.libs; do
    [ -d "$_sh_libs" ] && _sh_prepend LD_LIBRARY_PATH "$_sh_libs"
done
export _ROS_WHEELS_BOOTSTRAP_COMPLETE=1

# Keep DDS discovery on this machine unless the user chose otherwise.
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"

if [ -f "$SPEECH_HAND_ROOT/install/local_setup.bash" ]; then
    # shellcheck disable=SC1091
    source "$SPEECH_HAND_ROOT/install/local_setup.bash"
    _sh_prepend PATH "$SPEECH_HAND_ROOT/install/speech_hand_cli/lib/speech_hand_cli"
else
    echo "env.sh: the workspace is not built yet; run 'make setup'." >&2
fi
unset -f _sh_prepend
unset _sh_libs
if [ "$_sh_nounset" = 1 ]; then set -u; fi
unset _sh_nounset
