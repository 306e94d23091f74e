#!/usr/bin/env bash
# The test command: sets everything up, then runs the whole suite (CI runs exactly this).
# --fast leaves out the tests marked slow (subprocesses, real sockets and brokers, sleeps, long
# model runs): a quick loop while editing, not a substitute for the whole suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
args=()
for a in "$@"; do
    if [[ $a == --fast ]]; then args+=(-m "not slow"); else args+=("$a"); fi
done
exec .venv/bin/python -m pytest -q ${args[@]+"${args[@]}"}
