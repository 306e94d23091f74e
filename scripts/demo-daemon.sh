#!/usr/bin/env bash
# The daemon's main job on built-in samples, no hardware: edge-daemon runs on the sample video
# (edge/samples/text_sign.mp4) as its camera while the sample flight log (a real ArduCopter
# flight, edge/samples/flight_slice.tlog) is replayed as the autopilot over UDP loopback; its
# uplink sends each keyframe to an edge-ground started beside it. It shows the keyframes that
# reached the ground (table + demo-out/daemon/run/keyframes/*.jpg) with their poses, and the URL
# of the ground's viewer (docs/ground.md).
#
#   scripts/demo-daemon.sh [--seconds N] [--no-serve]   (MODEL=path/to/model.onnx to choose the model)
#
# Model: $MODEL if set; else the shipped selection model (models/mininet-text/selection.int8.onnx);
# else the shipped text model (models/mininet-text/*.pt), or failing that the
# briefly trained models/dev/mininet-text-quick.pt, exported with edge-export as the selection
# model the docs recommend (INT8 at 256x128, dynamic batch: docs/keyframes.md, "Cost"); else, with
# a warning, an untrained MiniNet (the plumbing runs the same, but its text scores mean nothing).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
PY=.venv/bin/python
out=demo-out/daemon
rm -rf "$out"
mkdir -p "$out"
model="${MODEL:-}"
# The shipped selection model: the text model exported as docs/keyframes.md says, INT8 behind the
# accuracy gate on 100 validation images (models/mininet-text/selection-export-report.md).
shipped=models/mininet-text/selection.int8.onnx
if [[ -z "$model" && -f "$shipped" ]]; then
    model="$shipped"
fi
if [[ -z "$model" ]]; then
    # The shipped model when there is one, else the briefly trained development model.
    ckpt=$(ls models/mininet-text/*.pt 2>/dev/null | head -n 1 || true)
    [[ -n "$ckpt" ]] || ckpt=models/dev/mininet-text-quick.pt
    if [[ -f "$ckpt" ]]; then
        echo "demo-daemon: exporting $ckpt with edge-export" >&2
        .venv/bin/edge-export "$ckpt" -o "$out/model" --input-size 256x128 --batch dynamic \
            --int8 --calib edge/samples/text_sign.mp4 >"$out/export.log" 2>&1 \
            || { echo "demo-daemon: edge-export failed, see $out/export.log" >&2; exit 1; }
        model="$out/model/model.int8.onnx"
    else
        echo "demo-daemon: WARNING: $ckpt not found; using an UNTRAINED MiniNet (scores are meaningless)" >&2
        model="$out/untrained-mininet.onnx"
        "$PY" - "$model" <<'PYEOF'
import json, sys
import torch
from export.onnx_export import export_onnx, save_model
from mininet.models import MiniNet
torch.manual_seed(0)
meta = {"class_names": json.dumps(["background", "text"]), "input_width": "512", "input_height": "256",
        "precision": "fp32", "architecture": "mininet"}
save_model(export_onnx(MiniNet(2), (512, 256), meta, dynamic_batch=True), sys.argv[1])
PYEOF
    fi
fi
exec .venv/bin/edge-daemon demo --model "$model" --out "$out/run" "$@"
