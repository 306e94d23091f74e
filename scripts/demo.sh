#!/usr/bin/env bash
# The main job on built-in sample data, no hardware: edge-daemon on the sample video (its camera)
# with the sample flight log replayed as the autopilot over UDP loopback, sending its keyframes to
# an edge-ground started beside it; it prints the keyframes that reached the ground (with poses),
# leaves them in demo-out/daemon/run/, and ends with the URL of the ground's viewer (kept serving
# until Ctrl-C when run from a terminal). Arguments go to the daemon demo (e.g. --seconds 20).
# The model benchmark of the foundation is `python bench/models.py`.
set -euo pipefail
cd "$(dirname "$0")/.."
exec bash scripts/demo-daemon.sh "$@"
