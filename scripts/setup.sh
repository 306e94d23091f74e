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
