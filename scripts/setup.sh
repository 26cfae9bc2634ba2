#!/usr/bin/env bash
# One idempotent setup for speech-hand: Debian packages, the project venv with pinned
# wheels, the repair of the ROS wheels' CMake paths, then `colcon build`.
# Each step checks a stamp first, so a second run only does what changed (seconds).
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
VENV="$ROOT/.venv"
say() { printf '[setup] %s\n' "$*"; }

# --- 1. Debian packages ---------------------------------------------------------------
# libportaudio2: sounddevice (PortAudio); alsa-utils + libasound2-plugins: the ALSA `file`
# PCM used as a real capture device in tests; espeak-ng, flite, festival (+ a voice), sox:
# offline speech synthesis; wamerican: the everyday words the relaxed class is trained
# and tested on (traj_cnn/datasets/word_lists.py); cmake, g++, make: the hand_msgs interface build;
# chromium: the headless browser that tests the page `speech-hand view` serves.
APT_PACKAGES=(
    libportaudio2 libasound2-data alsa-utils libasound2-plugins gcc
    espeak-ng flite festival festvox-kallpc16k festvox-kdlpc16k festvox-us-slt-hts sox
    wamerican
    cmake g++ make git
    chromium
)
PY_BIN="${PYTHON:-python3}"
if ! "$PY_BIN" -c 'import ensurepip' >/dev/null 2>&1; then
    APT_PACKAGES+=(python3-venv)
fi
if ! "$PY_BIN" -c 'import sysconfig, os, sys; sys.exit(not os.path.isfile(os.path.join(sysconfig.get_paths()["include"], "Python.h")))'; then
    APT_PACKAGES+=(python3-dev)
fi
missing=()
for pkg in "${APT_PACKAGES[@]}"; do
    if ! dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q 'install ok installed'; then
        missing+=("$pkg")
    fi
done
if [ ${#missing[@]} -gt 0 ]; then
    SUDO=""
    if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi
    say "installing Debian packages: ${missing[*]}"
    $SUDO apt-get update -qq
    $SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
        "${missing[@]}" >/dev/null
fi

# --- 2. Project venv with pinned wheels ------------------------------------------------
if ! "$PY_BIN" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))'; then
    echo "[setup] the ROS 2 Jazzy wheels are built for CPython 3.11; $PY_BIN is $("$PY_BIN" -V 2>&1)." >&2
    echo "[setup] install python3.11 and rerun with PYTHON=python3.11 make setup" >&2
    exit 1
fi
if [ ! -x "$VENV/bin/python" ]; then
    say "creating $VENV"
    "$PY_BIN" -m venv "$VENV"
fi
touch "$VENV/COLCON_IGNORE"  # the wheels ship package.xml files colcon must not crawl
req_hash="$(cat requirements.txt requirements-nodeps.txt | sha256sum | cut -d' ' -f1)"
if [ "$(cat "$VENV/.requirements.sha256" 2>/dev/null)" != "$req_hash" ]; then
    say "installing pinned Python packages (requirements.txt)"
    # pip byte-compiles on one core, compileall on all of them; compiled they must be:
    # under PYTHONDONTWRITEBYTECODE=1 (common in CI) every import would recompile.
    pip_install=("$VENV/bin/python" -m pip install -q --disable-pip-version-check --no-compile)
    "${pip_install[@]}" 'pip>=23' 'setuptools<80'
    "${pip_install[@]}" -r requirements.txt
    "${pip_install[@]}" --no-deps -r requirements-nodeps.txt
    # A few vendored files are not Python 3 (pip skips them too): failures are not fatal.
    # Packages' own tests/ are never imported here (a fifth of the files).
    "$VENV/bin/python" -m compileall -q -j 0 -x '/tests/' "$("$VENV/bin/python" -c \
        'import sysconfig; print(sysconfig.get_paths()["purelib"])')" >/dev/null || true
    echo "$req_hash" > "$VENV/.requirements.sha256"
fi

# --- 3. Repair the wheels' baked-in /opt/python include paths -------------------------
"$VENV/bin/python" scripts/repair_ros_wheels.py

# --- 4. Build the workspace when its sources changed ----------------------------------
src_hash="$(
    { git ls-files -co --exclude-standard -- msg_defs src tests colcon.meta 2>/dev/null \
        || find msg_defs src tests colcon.meta -type f; } \
    | LC_ALL=C sort | while read -r f; do [ -f "$f" ] && sha256sum "$f"; done | sha256sum | cut -d' ' -f1
)"
if [ "$(cat install/.sources.sha256 2>/dev/null)" != "$src_hash" ] || [ "${SPEECH_HAND_FORCE_BUILD:-0}" = 1 ]; then
    say "colcon build"
    bash scripts/colcon_build.sh
    echo "$src_hash" > install/.sources.sha256
else
    say "workspace up to date"
fi
say "done: 'source env.sh' to use the nodes and 'speech-hand'"
