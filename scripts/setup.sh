#!/usr/bin/env bash
# Fresh-machine set-up shared by the demo and the test command: system packages, a virtualenv
# in .venv, torch 2.13.0 (CPU build) first when absent, then this project with its extras.
# Idempotent: a second run only checks.
set -euo pipefail
cd "$(dirname "$0")/.."

# System packages the tests and demo need (one per line in scripts/system-packages.txt).
missing=()
while read -r pkg; do
    [[ -z "$pkg" || "$pkg" == \#* ]] && continue
    dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || missing+=("$pkg")
done < scripts/system-packages.txt
if ((${#missing[@]})); then
    if [[ $(id -u) -eq 0 ]]; then
        echo "setup: installing system packages: ${missing[*]}"
        apt-get update -qq >/dev/null
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
    else
        echo "setup: missing system packages (install them as root): ${missing[*]}" >&2
    fi
fi

PY=${PYTHON:-python3}
if [[ ! -x .venv/bin/python ]]; then
    echo "setup: creating .venv"
    "$PY" -m venv .venv
fi
VPY=.venv/bin/python
# A plain "torch" would pull a multi-GB CUDA build: install the pinned CPU build first.
if ! "$VPY" -c "import torch" 2>/dev/null; then
    echo "setup: installing torch==2.13.0"
    "$VPY" -m pip install -q torch==2.13.0
fi
stamp=.venv/.mininet-edge-installed
if [[ ! -f $stamp || pyproject.toml -nt $stamp ]]; then
    echo "setup: installing mininet-edge[train,dev,eval]"
    "$VPY" -m pip install -q -e ".[train,dev,eval]"
    touch "$stamp"
fi
# MAVProxy, the ground station of tests/test_camera_protocol.py (headless, camera module only).
# Not an extra: its declared dependencies pull vtk, matplotlib and the GUI opencv-python (which
# would replace the drone's opencv-python-headless under the same cv2), none of which its
# headless camera module uses; these four are what it imports. 29 MB, about 5 s.
if ! "$VPY" -c "import MAVProxy, defusedxml, pynmeagps, serial" 2>/dev/null; then
    echo "setup: installing MAVProxy 1.8.75 (without its GUI dependencies)"
    "$VPY" -m pip install -q --no-deps MAVProxy==1.8.75 defusedxml==0.7.1 pynmeagps==1.1.8 pyserial==3.5
fi
