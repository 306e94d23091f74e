"""ONNX export of the text verifier (``mininet.verifier`` trains it, ``edge.text_verifier`` runs it)."""

from __future__ import annotations

import json
from pathlib import Path

import onnx
import torch

from edge.text_verifier import FEATURES, META_VERIFIER, CropSpec
from export.onnx_export import OPSET, _quiet
from mininet.verifier import TextVerifierNet, VerifierRecipe

__all__ = ["export_verifier"]


def export_verifier(net: TextVerifierNet, path: str | Path, spec: CropSpec, recipe: VerifierRecipe,
                    extra: dict | None = None, map_threshold: float = 0.0) -> Path:
    """ONNX with inputs ``crops``/``features``, output ``text_probability``, dynamic region count,
    and the settings ``edge.text_verifier`` reads (``META_VERIFIER``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    net = net.eval()
    crops = torch.zeros(2, net.body[0][0].in_channels, spec.height, spec.width)
    feats = torch.zeros(2, len(FEATURES))
    regions = torch.export.Dim("regions", min=1, max=4096)
    # _quiet: the exporter's progress lines would corrupt --json; its warning that both inputs
    # share one dynamic axis is what is meant
    with torch.no_grad(), _quiet():
        program = torch.onnx.export(net, (crops, feats), input_names=["crops", "features"],
                                    output_names=["text_probability"], opset_version=OPSET, dynamo=True,
                                    external_data=False, optimize=True,
                                    dynamic_shapes=({0: regions}, {0: regions}))
    model = program.model_proto
    for node in model.graph.node:  # stack traces name the build machine's paths; not for a shipped file
        del node.metadata_props[:]
    settings = {"crop_width": spec.width, "crop_height": spec.height, "margin": spec.margin,
                "threshold": recipe.threshold, "map_threshold": map_threshold, "features": list(FEATURES),
                "positive_fraction": recipe.positive_fraction, **(extra or {})}
    entry = model.metadata_props.add()
    entry.key, entry.value = META_VERIFIER, json.dumps(settings, sort_keys=True)
    onnx.checker.check_model(model, full_check=True)
    onnx.save(model, str(path))
    return path
