"""ONNX export of the text verifier (``mininet.verifier`` trains it, ``edge.text_verifier`` runs it),
alone or as an ensemble of several trained verifiers in one graph."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import onnx
from onnx import helper

from edge.onnx_session import first_line
from edge.text_verifier import FEATURES, META_VERIFIER, CropSpec

if TYPE_CHECKING:
    from mininet.verifier import TextVerifierNet, VerifierRecipe

__all__ = ["export_verifier", "ensemble_verifiers", "ENSEMBLE_SHARED"]

# Settings every member of an ensemble must agree on: the regions, crops and threshold are the
# runtime's, once for all members. The rest (data, views) may differ and is kept per member.
ENSEMBLE_SHARED = ("crop_width", "crop_height", "margin", "threshold", "map_threshold", "features",
                   "positive_fraction", "model_sha256")
_INPUTS = ("crops", "features")
_OUTPUT = "text_probability"


def export_verifier(net: "TextVerifierNet", path: str | Path, spec: CropSpec, recipe: "VerifierRecipe",
                    extra: dict | None = None, map_threshold: float = 0.0) -> Path:
    """ONNX with inputs ``crops``/``features``, output ``text_probability``, dynamic region count,
    and the settings ``edge.text_verifier`` reads (``META_VERIFIER``)."""
    import torch

    from export.onnx_export import OPSET, _quiet

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    net = net.eval()
    crops = torch.zeros(2, net.body[0][0].in_channels, spec.height, spec.width)
    feats = torch.zeros(2, len(FEATURES))
    regions = torch.export.Dim("regions", min=1, max=4096)
    # _quiet: the exporter's progress lines would corrupt --json; its warning that both inputs
    # share one dynamic axis is what is meant
    with torch.no_grad(), _quiet():
        program = torch.onnx.export(net, (crops, feats), input_names=list(_INPUTS),
                                    output_names=[_OUTPUT], opset_version=OPSET, dynamo=True,
                                    external_data=False, optimize=True,
                                    dynamic_shapes=({0: regions}, {0: regions}))
    model = program.model_proto
    for node in model.graph.node:  # stack traces name the build machine's paths; not for a shipped file
        del node.metadata_props[:]
    settings = {"crop_width": spec.width, "crop_height": spec.height, "margin": spec.margin,
                "threshold": recipe.threshold, "map_threshold": map_threshold, "features": list(FEATURES),
                "positive_fraction": recipe.positive_fraction, **(extra or {})}
    _set_settings(model, settings)
    onnx.checker.check_model(model, full_check=True)
    onnx.save(model, str(path))
    return path


def _set_settings(model: onnx.ModelProto, settings: dict) -> None:
    entry = model.metadata_props.add()
    entry.key, entry.value = META_VERIFIER, json.dumps(settings, sort_keys=True)


def _settings(model: onnx.ModelProto, name: str) -> dict:
    meta = {p.key: p.value for p in model.metadata_props}
    if META_VERIFIER not in meta:
        raise ValueError(f"{name}: not a text verifier (no {META_VERIFIER} metadata)")
    try:
        return json.loads(meta[META_VERIFIER])
    except ValueError:
        raise ValueError(f"{name}: its {META_VERIFIER} metadata is not JSON") from None


def ensemble_verifiers(paths: Sequence[str | Path], out: str | Path) -> Path:
    """One verifier file whose ``text_probability`` is the mean of the members' probabilities.

    Every member sees the same ``crops`` and ``features``, so the runtime finds the regions and
    cuts the crops once; only the small networks run once each. The members must be verifiers of
    the same MiniNet model with the same crops and threshold (``ENSEMBLE_SHARED``). The file's
    settings are those, plus ``members``: each member's SHA-256, data and views."""
    if len(paths) < 2:
        raise ValueError("an ensemble needs at least two verifier files")
    models, members = [], []
    for p in map(Path, paths):
        if not p.is_file():
            raise ValueError(f"text verifier not found: {p}")
        raw = p.read_bytes()
        try:
            m = onnx.load_model_from_string(raw)
        except Exception as e:  # noqa: BLE001 - protobuf's decode errors have no common type
            raise ValueError(f"{p}: not an ONNX file ({first_line(e)})") from None
        s = _settings(m, str(p))
        if "members" in s:
            raise ValueError(f"{p}: already an ensemble; give its members instead")
        if [i.name for i in m.graph.input] != list(_INPUTS) or [o.name for o in m.graph.output] != [_OUTPUT]:
            raise ValueError(f"{p}: inputs/outputs are not crops, features -> {_OUTPUT}")
        if m.functions or any(a.type in (onnx.AttributeProto.GRAPH, onnx.AttributeProto.GRAPHS)
                              for n in m.graph.node for a in n.attribute):
            raise ValueError(f"{p}: has local functions or subgraphs, which this merge does not rename")
        models.append(m)
        members.append((p, s, hashlib.sha256(raw).hexdigest()))
    first_path, first, _ = members[0]
    for p, s, _ in members[1:]:
        diff = [k for k in ENSEMBLE_SHARED if s.get(k) != first.get(k)]
        if diff:
            raise ValueError(f"{p} differs from {first_path} in {', '.join(diff)}: not members of one ensemble")
    if len({tuple((o.domain, o.version) for o in m.opset_import) for m in models}) != 1:
        raise ValueError("the members were exported with different opsets")
    if len({m.graph.input[0].type.SerializeToString() for m in models}) != 1:
        raise ValueError("the members' crops inputs differ in shape")

    nodes, inits, infos, outs = [], [], [], []
    for i, m in enumerate(models):
        prefix = f"m{i}/"

        def rename(name: str) -> str:
            return name if name in _INPUTS or not name else prefix + name

        for t in m.graph.initializer:
            t = onnx.TensorProto.FromString(t.SerializeToString())
            t.name = rename(t.name)
            inits.append(t)
        for n in m.graph.node:
            n = onnx.NodeProto.FromString(n.SerializeToString())
            n.input[:] = [rename(x) for x in n.input]
            n.output[:] = [rename(x) for x in n.output]
            n.name = prefix + n.name if n.name else ""
            nodes.append(n)
        for v in m.graph.value_info:
            v = onnx.ValueInfoProto.FromString(v.SerializeToString())
            v.name = rename(v.name)
            infos.append(v)
        outs.append(rename(_OUTPUT))
    nodes.append(helper.make_node("Mean", outs, [_OUTPUT], name="ensemble_mean"))
    graph = helper.make_graph(nodes, "text_verifier_ensemble", list(models[0].graph.input),
                              list(models[0].graph.output), inits, value_info=infos)
    model = helper.make_model(graph, opset_imports=list(models[0].opset_import),
                              ir_version=max(m.ir_version for m in models),
                              producer_name="mininet-edge edge-ensemble-verifier")
    settings = {k: first[k] for k in ENSEMBLE_SHARED if k in first}
    settings["members"] = [{"sha256": sha, "data": s.get("data"), "views": s.get("views")} for _, s, sha in members]
    _set_settings(model, settings)
    onnx.checker.check_model(model, full_check=True)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(model, str(out))
    return out
