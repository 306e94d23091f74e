"""Numerics-preserving ONNX graph rewrites that make the exported MiniNet faster on ORT's CPU EP.

Each pass takes and returns an ``onnx.ModelProto`` (modified in place) and reports how many
sites it changed. Every pass is an exact algebraic identity; only float summation order changes
(tests in ``tests/test_export_rewrites.py`` bound the difference).

The port's TF-'SAME' ``conv2d_transpose(k3, s2)`` exports as ConvTranspose(pads 0) followed by
two Slices that keep the first 2H x 2W. Passes:

- ``fold_crop_into_convtranspose``: the crop becomes ``pads=[0,0,1,1]`` on the ConvTranspose
  (an ONNX end pad removes the last output row/column), so the Slices disappear.
- ``convtranspose_to_subpixel``: a stride-2, 3x3 ConvTranspose cropped to 2H x 2W is four
  ordinary convolutions on the input, one per output phase (even/odd row x even/odd column):
  out[2i, 2j]   = W[2,2] x[i-1,j-1] + W[2,0] x[i-1,j] + W[0,2] x[i,j-1] + W[0,0] x[i,j]
  out[2i, 2j+1] = W[2,1] x[i-1,j]   + W[0,1] x[i,j]
  out[2i+1, 2j] = W[1,2] x[i,j-1]   + W[1,0] x[i,j]
  out[2i+1,2j+1]= W[1,1] x[i,j]
  Their outputs are concatenated phase-major and interleaved by DepthToSpace(DCR). Same MACs
  (9 per input pixel and channel pair) and no col2im, which ORT's ConvTranspose spends its time
  in. In FP32 on ORT 1.32 it does not pay (DepthToSpace and the NCHWc reorders around it eat the
  gain); in INT8 it does: each phase Conv becomes a QLinearConv, while ORT's CPU EP has no INT8
  ConvTranspose at all.
- ``convtranspose_to_row_phases``: the same phases without DepthToSpace, for graphs whose
  convolutions ORT runs channels-last (INT8: QLinearConv is NHWC inside ORT). One Conv per output
  row parity computes both column phases (even rows: a 2x2 kernel holding the ee taps and the eo
  taps in its right column; odd rows: a 1x2 kernel, oe and oo), a Concat on W puts each even
  row's values before the odd row's, and in channels-last memory [N, H, 2W, 2C] already *is*
  [N, 2H, 2W, C]: Transpose to NHWC -> Reshape -> Transpose back. ORT cancels both Transposes
  against its own layout transposes, so the interleave costs no pass over the data (DepthToSpace
  and the NCHW<->NHWC transposes around it were 17 % of the INT8 time). 4/3 of the phases' MACs
  (the zero taps); needs the static spatial size (batch may be dynamic).
- ``fuse_separable``: depthwise + pointwise Conv -> one dense Conv for narrow inputs (the
  3-channel image: ORT's depthwise kernel on 3 channels at full resolution is slow).
- ``binary_margin_output``: a two-class model's output layer (a Conv or ConvTranspose whose two
  output channels are the graph output) computes one channel instead, logit(class 1) −
  logit(class 0), with weight w[1] − w[0] and bias b[1] − b[0]. That is the binary logit: softmax
  gives class 1 the probability sigmoid(l1 − l0), and argmax picks class 1 exactly where it is > 0
  (ties: class 0 both ways), so every consumer that reads decisions or probabilities reads the
  same ones (edge/model_info.py). It halves the full-resolution output layer, the slowest FP32
  island of the INT8 graph, and the output the drone reads. Unlike the other passes it changes
  the output's shape; the checks compare it with l1 − l0 of the reference (export/parity.py).
- ``relu_before_data_movement``: a Relu after Reshape/Transpose/Slice (the row-phase interleave)
  moves in front of them, onto the Conv that feeds them: an element-wise op commutes with pure
  data movement, and a Relu right after a Conv is fused into it (FP32) or into QLinearConv's
  output range (INT8), where after the interleave it cost a float round trip (mininet-relu INT8:
  5 % of the time). Selu is left where it is: its INT8 form is a separate lookup either way.
"""

from __future__ import annotations

import numpy as np
import onnx
from onnx import helper, numpy_helper

__all__ = ["fold_crop_into_convtranspose", "convtranspose_to_subpixel", "fuse_separable", "subpixel_weights",
           "row_phase_weights", "relu_before_data_movement", "binary_margin_output", "REWRITES", "apply_rewrites"]


class _Graph:
    """Lookup helpers over a GraphProto: producers, consumers, constant values."""

    def __init__(self, model: onnx.ModelProto):
        self.model = model
        self.g = model.graph
        self.inits = {t.name: t for t in self.g.initializer}
        self.const_nodes = {n.output[0]: n for n in self.g.node if n.op_type == "Constant"}
        self.consumers: dict[str, list[onnx.NodeProto]] = {}
        for n in self.g.node:
            for i in n.input:
                self.consumers.setdefault(i, []).append(n)
        self.graph_outputs = {o.name for o in self.g.output}
        self._shapes: dict[str, list] | None = None

    def shape(self, name: str) -> list | None:
        """Static shape of a tensor from ONNX shape inference (None when unknown)."""
        if self._shapes is None:
            try:
                inferred = onnx.shape_inference.infer_shapes(self.model)
            except Exception:  # shape inference is an aid here, never a requirement
                inferred = self.model
            self._shapes = {}
            for vi in list(inferred.graph.value_info) + list(inferred.graph.input) + list(inferred.graph.output):
                dims = vi.type.tensor_type.shape.dim
                self._shapes[vi.name] = [d.dim_value if d.HasField("dim_value") else None for d in dims]
        return self._shapes.get(name)

    def value(self, name: str) -> np.ndarray | None:
        if name in self.inits:
            return numpy_helper.to_array(self.inits[name])
        node = self.const_nodes.get(name)
        if node is not None:
            for a in node.attribute:
                if a.name == "value":
                    return numpy_helper.to_array(a.t)
        return None

    def only_consumer(self, name: str) -> onnx.NodeProto | None:
        cs = self.consumers.get(name, [])
        if len(cs) == 1 and name not in self.graph_outputs:
            return cs[0]
        return None

    def unique(self, base: str) -> str:
        taken = {t.name for t in self.g.initializer} | {o for n in self.g.node for o in n.output}
        taken |= {n.name for n in self.g.node}
        name, k = base, 0
        while name in taken:
            k += 1
            name = f"{base}_{k}"
        return name

    def add_init(self, base: str, arr: np.ndarray) -> str:
        name = self.unique(base)
        self.g.initializer.append(numpy_helper.from_array(arr, name))
        self.inits[name] = self.g.initializer[-1]
        return name


def _attr(node: onnx.NodeProto, name: str, default=None):
    for a in node.attribute:
        if a.name == name:
            return helper.get_attribute_value(a)
    return default


def _set_attr(node: onnx.NodeProto, name: str, value) -> None:
    for i, a in enumerate(node.attribute):
        if a.name == name:
            del node.attribute[i]
            break
    node.attribute.append(helper.make_attribute(name, value))


def _is_same_deconv(node: onnx.NodeProto, gr: _Graph) -> bool:
    """ConvTranspose k3 s2, no dilation/groups/output_padding, pads all zero, constant weight."""
    if node.op_type != "ConvTranspose":
        return False
    w = gr.value(node.input[1])
    if w is None or w.ndim != 4 or w.shape[2:] != (3, 3):
        return False
    if list(_attr(node, "strides", [1, 1])) != [2, 2] or _attr(node, "group", 1) != 1:
        return False
    if any(d != 1 for d in _attr(node, "dilations", [1, 1])) or any(_attr(node, "output_padding", [0, 0])):
        return False
    if _attr(node, "auto_pad", b"NOTSET") not in (b"NOTSET", "NOTSET") or _attr(node, "output_shape") is not None:
        return False
    return True


def _crop_slices(node: onnx.NodeProto, gr: _Graph) -> tuple[list[onnx.NodeProto], str] | None:
    """The Slice chain right after ``node`` that crops H and W by exactly one trailing element.

    Returns (slice nodes, name of the cropped output) when the crop is [0, end) with end =
    full - 1 on both spatial axes (full = 2H+1), else None. Full sizes come from the
    Slice ends: a static export knows them.
    """
    slices, out = [], node.output[0]
    axes_done = set()
    while len(slices) < 2:
        nxt = gr.only_consumer(out)
        if nxt is None or nxt.op_type != "Slice" or len(nxt.input) < 4:
            return None
        starts, ends, axes = (gr.value(nxt.input[i]) for i in (1, 2, 3))
        steps = gr.value(nxt.input[4]) if len(nxt.input) > 4 and nxt.input[4] else np.array([1])
        if starts is None or ends is None or axes is None or steps is None:
            return None
        if starts.size != 1 or int(starts[0]) != 0 or int(steps.reshape(-1)[0]) != 1:
            return None
        axis = int(axes.reshape(-1)[0])
        axis = axis + 4 if axis < 0 else axis
        if axis not in (2, 3) or axis in axes_done:
            return None
        axes_done.add(axis)
        slices.append((nxt, int(ends.reshape(-1)[0]), axis))
        out = nxt.output[0]
    return slices, out


def _crop_is_same(node: onnx.NodeProto, gr: _Graph, slices) -> bool:
    """A 'SAME' crop keeps 2*in of the 2*in+1 full rows/cols: each Slice end must equal twice
    the deconvolution's input size on its axis (needs a static spatial input shape)."""
    shape = gr.shape(node.input[0])
    if not shape or len(shape) != 4:
        return False
    return all(shape[axis] is not None and end == 2 * shape[axis] for _, end, axis in slices)


def fold_crop_into_convtranspose(model: onnx.ModelProto) -> int:
    """ConvTranspose(k3,s2,p0) + Slice[0:2H] + Slice[0:2W]  ->  ConvTranspose(pads=[0,0,1,1])."""
    gr = _Graph(model)
    changed, dead = 0, []
    for node in list(gr.g.node):
        if not _is_same_deconv(node, gr) or any(_attr(node, "pads", [0, 0, 0, 0])):
            continue
        found = _crop_slices(node, gr)
        if found is None or not _crop_is_same(node, gr, found[0]):
            continue
        slices, out = found
        _set_attr(node, "pads", [0, 0, 1, 1])
        node.output[0] = out
        dead += [s for s, _, _ in slices]
        changed += 1
    for s in dead:
        gr.g.node.remove(s)
    if changed:
        _drop_unused_initializers(model)
    return changed


def subpixel_weights(w: np.ndarray) -> list[tuple[str, np.ndarray, list[int]]]:
    """The four phase kernels of a 3x3 stride-2 transposed-conv weight ``w`` [Cin, Cout, 3, 3].

    Returns (phase, Conv weight [Cout, Cin, kh, kw], ONNX pads [top, left, bottom, right]) in
    DepthToSpace-DCR order: (even,even), (even,odd), (odd,even), (odd,odd).
    """
    wt = np.ascontiguousarray(w.transpose(1, 0, 2, 3))  # [Cout, Cin, 3, 3]
    even, odd = [2, 0], [1]  # taps for input offsets (-1, 0) on even outputs, (0) on odd ones
    out = []
    for name, rows, cols in (("ee", even, even), ("eo", even, odd), ("oe", odd, even), ("oo", odd, odd)):
        k = np.ascontiguousarray(wt[:, :, rows][:, :, :, cols])
        pads = [1 if len(rows) == 2 else 0, 1 if len(cols) == 2 else 0, 0, 0]
        out.append((name, k, pads))
    return out


def row_phase_weights(w: np.ndarray) -> list[tuple[str, np.ndarray, list[int]]]:
    """The two row-parity kernels of a 3x3 stride-2 transposed-conv weight ``w`` [Cin, Cout, 3, 3].

    Returns (rows, Conv weight [2*Cout, Cin, kh, 2], ONNX pads): even output rows (2x2 kernel over
    input rows i-1, i: the ee phase, then the eo phase in the right column, left column zero) and
    odd output rows (1x2 kernel over row i: oe, then oo in the right column). Output channel
    b*Cout + c is column parity b of channel c.
    """
    ee, eo, oe, oo = (k for _, k, _ in subpixel_weights(w))
    cout, cin = ee.shape[:2]
    even = np.zeros((2 * cout, cin, 2, 2), np.float32)
    even[:cout], even[cout:, :, :, 1:] = ee, eo
    odd = np.zeros((2 * cout, cin, 1, 2), np.float32)
    odd[:cout], odd[cout:, :, :, 1:] = oe, oo
    return [("even", even, [1, 1, 0, 0]), ("odd", odd, [0, 1, 0, 0])]


def convtranspose_to_subpixel(model: onnx.ModelProto, only=None, keep_output_layer: bool = False,
                              interleave: str = "depth_to_space") -> int:
    """'SAME'-cropped ConvTranspose(k3, s2) -> 4 phase Convs + Concat + DepthToSpace(DCR), or with
    ``interleave="row_phases"`` 2 row-parity Convs + Concat(W) + channels-last Reshape (module doc).

    Accepts either form: ConvTranspose(pads 0) + crop Slices, or ConvTranspose(pads [0,0,1,1]).
    ``only(cin, cout)``: rewrite just the deconvolutions it accepts (None: all).
    ``keep_output_layer``: leave the deconvolution that writes the graph output (MiniNet's
    full-resolution logits) alone: in INT8 its interleave + dequantization at full resolution
    cost more than its FP32 ConvTranspose (measured, see docs/export.md).
    ``row_phases`` skips a deconvolution whose input height or width is not static.
    """
    if interleave not in ("depth_to_space", "row_phases"):
        raise ValueError(f"interleave must be depth_to_space or row_phases, not {interleave!r}")
    gr = _Graph(model)
    changed, dead = 0, []
    new_nodes: dict[int, list[onnx.NodeProto]] = {}
    for idx, node in enumerate(list(gr.g.node)):
        if not _is_same_deconv(node, gr):
            continue
        pads = list(_attr(node, "pads", [0, 0, 0, 0]))
        if pads == [0, 0, 1, 1]:
            slices, out = [], node.output[0]
        elif pads == [0, 0, 0, 0]:
            found = _crop_slices(node, gr)
            if found is None or not _crop_is_same(node, gr, found[0]):
                continue
            slices, out = found
        else:
            continue
        if keep_output_layer and out in gr.graph_outputs:
            continue
        w = gr.value(node.input[1]).astype(np.float32)
        if only is not None and not only(w.shape[0], w.shape[1]):
            continue
        bias = gr.value(node.input[2]) if len(node.input) > 2 and node.input[2] else None
        base = node.name or f"deconv{idx}"
        make = _row_phase_nodes if interleave == "row_phases" else _depth_to_space_nodes
        nodes = make(gr, node, w, bias, base, out)
        if nodes is None:
            continue
        new_nodes[id(node)] = nodes
        dead.append(node)
        dead += [s for s, _, _ in slices]
        changed += 1
    if changed:
        order = []
        for n in gr.g.node:
            if id(n) in new_nodes:
                order += new_nodes[id(n)]
            elif n not in dead:
                order.append(n)
        del gr.g.node[:]
        gr.g.node.extend(order)
        _drop_unused_initializers(model)
    return changed


def _depth_to_space_nodes(gr: _Graph, node: onnx.NodeProto, w: np.ndarray, bias, base: str, out: str):
    """The four phase Convs + Concat + DepthToSpace(DCR) replacing one deconvolution ``node``."""
    phase_outs, nodes = [], []
    for phase, k, ph_pads in subpixel_weights(w):
        inputs = [node.input[0], gr.add_init(f"{base}_{phase}_w", k)]
        if bias is not None:
            inputs.append(gr.add_init(f"{base}_{phase}_b", bias.astype(np.float32)))
        o = gr.unique(f"{base}_{phase}_out")
        nodes.append(helper.make_node("Conv", inputs, [o], name=gr.unique(f"{base}_{phase}"),
                                      kernel_shape=list(k.shape[2:]), pads=ph_pads))
        phase_outs.append(o)
    cat = gr.unique(f"{base}_phases")
    nodes.append(helper.make_node("Concat", phase_outs, [cat], name=gr.unique(f"{base}_cat"), axis=1))
    nodes.append(helper.make_node("DepthToSpace", [cat], [out], name=gr.unique(f"{base}_d2s"),
                                  blocksize=2, mode="DCR"))
    return nodes


def _row_phase_nodes(gr: _Graph, node: onnx.NodeProto, w: np.ndarray, bias, base: str, out: str):
    """The row-phase replacement of one deconvolution ``node`` writing ``out``; None when the
    input's spatial size is not static."""
    shape = gr.shape(node.input[0])
    if shape is None or len(shape) != 4 or not all(isinstance(d, int) and d > 0 for d in shape[2:]):
        return None
    h, wd = shape[2], shape[3]
    cout = w.shape[1]
    nodes, rows = [], []
    for parity, k, pads in row_phase_weights(w):
        inputs = [node.input[0], gr.add_init(f"{base}_{parity}_w", k)]
        if bias is not None:
            inputs.append(gr.add_init(f"{base}_{parity}_b", np.concatenate([bias, bias]).astype(np.float32)))
        o = gr.unique(f"{base}_{parity}_rows")
        nodes.append(helper.make_node("Conv", inputs, [o], name=gr.unique(f"{base}_{parity}"),
                                      kernel_shape=list(k.shape[2:]), pads=pads))
        rows.append(o)
    cat, nhwc, up = (gr.unique(f"{base}_{s}") for s in ("rows", "nhwc", "up_nhwc"))
    shape_init = gr.add_init(f"{base}_up_shape", np.array([-1, 2 * h, 2 * wd, cout], np.int64))
    nodes += [
        helper.make_node("Concat", rows, [cat], name=gr.unique(f"{base}_rows_cat"), axis=3),  # [N, 2C, H, 2W]
        helper.make_node("Transpose", [cat], [nhwc], name=gr.unique(f"{base}_to_nhwc"), perm=[0, 2, 3, 1]),
        helper.make_node("Reshape", [nhwc, shape_init], [up], name=gr.unique(f"{base}_interleave")),
        helper.make_node("Transpose", [up], [out], name=gr.unique(f"{base}_to_nchw"), perm=[0, 3, 1, 2]),
    ]
    return nodes


def _drop_unused_initializers(model: onnx.ModelProto) -> None:
    """Remove initializers and Constant nodes nothing reads any more (e.g. removed Slices' args)."""
    while True:
        used = {i for n in model.graph.node for i in n.input} | {o.name for o in model.graph.output}
        dead = [n for n in model.graph.node if n.op_type == "Constant" and n.output[0] not in used]
        if not dead:
            break
        for n in dead:
            model.graph.node.remove(n)
    keep = [t for t in model.graph.initializer if t.name in used]
    del model.graph.initializer[:]
    model.graph.initializer.extend(keep)


def fuse_separable(model: onnx.ModelProto, max_in_channels: int = 3) -> int:
    """Depthwise Conv (no bias) -> pointwise 1x1 Conv  ->  one dense Conv, where Cin is small.

    K[o, i] = pw[o, i] * dw[i]: exact. It multiplies MACs by ~Cout*k/(k+Cout) but replaces two
    kernels (a depthwise one that ORT's NCHWc path cannot block for 3 channels) by one GEMM.
    Only pays for narrow inputs: ``max_in_channels`` is the measured break-even.
    """
    gr = _Graph(model)
    changed, dead = 0, []
    for dw in list(gr.g.node):
        if dw.op_type != "Conv" or len(dw.input) > 2 and dw.input[2]:
            continue
        wd = gr.value(dw.input[1])
        if wd is None or wd.ndim != 4 or wd.shape[1] != 1:
            continue
        c = wd.shape[0]
        if _attr(dw, "group", 1) != c or c > max_in_channels:
            continue
        pw = gr.only_consumer(dw.output[0])
        if pw is None or pw.op_type != "Conv" or _attr(pw, "group", 1) != 1:
            continue
        wp = gr.value(pw.input[1])
        if wp is None or wp.shape[1:] != (c, 1, 1) or any(_attr(pw, "pads", [0, 0, 0, 0])) \
                or any(s != 1 for s in _attr(pw, "strides", [1, 1])):
            continue
        k = (wp[:, :, 0, 0][:, :, None, None] * wd[:, 0][None]).astype(np.float32)  # [O, C, kh, kw]
        inputs = [dw.input[0], gr.add_init(f"{pw.name or 'sep'}_fused_w", k)]
        if len(pw.input) > 2 and pw.input[2]:
            inputs.append(pw.input[2])
        fused = helper.make_node("Conv", inputs, [pw.output[0]], name=gr.unique(f"{dw.name or 'sep'}_fused"),
                                 kernel_shape=list(k.shape[2:]))
        for a in dw.attribute:
            if a.name in ("strides", "pads", "dilations", "auto_pad"):
                fused.attribute.append(a)
        pw.CopyFrom(fused)
        dead.append(dw)
        changed += 1
    for n in dead:
        gr.g.node.remove(n)
    if changed:
        _drop_unused_initializers(model)
    return changed


_DATA_MOVEMENT = ("Reshape", "Transpose", "Slice")


def relu_before_data_movement(model: onnx.ModelProto) -> int:
    """Relu(Reshape|Transpose|Slice(...(x))) -> Reshape|Transpose|Slice(...(Relu(x))), through chains
    whose intermediate results have no other reader; returns how many ops a Relu moved past."""
    moved = 0
    while True:
        gr = _Graph(model)
        producer = {o: n for n in gr.g.node for o in n.output}
        step = None
        for relu in gr.g.node:
            if relu.op_type != "Relu":
                continue
            mover = producer.get(relu.input[0])
            if mover is not None and mover.op_type in _DATA_MOVEMENT and gr.only_consumer(mover.output[0]) is relu:
                step = relu, mover
                break
        if step is None:
            return moved
        relu, mover = step
        x, mid, out = mover.input[0], mover.output[0], relu.output[0]
        # mover(x) -> mid -> relu -> out   becomes   x -> relu -> fresh -> mover -> out; ``mid``
        # (and its recorded shape) is gone, ``out`` keeps its shape
        fresh = gr.unique(f"{x}_relu")
        relu.input[0], relu.output[0] = x, fresh
        mover.input[0], mover.output[0] = fresh, out
        for k in [k for k, vi in enumerate(gr.g.value_info) if vi.name == mid][::-1]:
            del gr.g.value_info[k]
        nodes = list(gr.g.node)
        gr.g.node.remove(relu)
        gr.g.node.insert(nodes.index(mover), relu)       # keep the node list topologically sorted
        moved += 1


def binary_margin_output(model: onnx.ModelProto) -> int:
    """Two-channel output layer -> one channel, logit(1) - logit(0) (module doc); 1 or 0 sites."""
    gr = _Graph(model)
    if len(gr.g.output) != 1:
        return 0
    out = gr.g.output[0]
    node = next((n for n in gr.g.node if out.name in n.output), None)
    if node is None or node.op_type not in ("Conv", "ConvTranspose") or _attr(node, "group", 1) != 1:
        return 0
    axis = 1 if node.op_type == "ConvTranspose" else 0  # ONNX weight layout: [Cin, Cout, ...] vs [Cout, Cin, ...]
    w = gr.value(node.input[1])
    if w is None or w.ndim != 4 or w.shape[axis] != 2 or len(gr.consumers.get(node.input[1], [])) != 1:
        return 0
    b = gr.value(node.input[2]) if len(node.input) > 2 and node.input[2] else np.zeros(2, w.dtype)
    if b is None or b.shape != (2,):
        return 0
    wd = np.take(w, [1], axis=axis) - np.take(w, [0], axis=axis)
    node.input[1] = gr.add_init(f"{node.name or 'output'}_margin_weight", np.ascontiguousarray(wd, dtype=w.dtype))
    bias = gr.add_init(f"{node.name or 'output'}_margin_bias", np.array([b[1] - b[0]], dtype=b.dtype))
    if len(node.input) > 2:
        node.input[2] = bias
    else:
        node.input.append(bias)
    dims = out.type.tensor_type.shape.dim
    if len(dims) > 1:
        dims[1].ClearField("dim_param")
        dims[1].dim_value = 1
    for k in [k for k, vi in enumerate(gr.g.value_info) if vi.name == out.name][::-1]:
        del gr.g.value_info[k]
    _drop_unused_initializers(model)
    return 1


# Name -> pass, in the order ``apply_rewrites`` runs them.
REWRITES = {
    "fold_crop_into_convtranspose": fold_crop_into_convtranspose,
    "convtranspose_to_subpixel": convtranspose_to_subpixel,
    "convtranspose_to_subpixel_hidden": lambda m: convtranspose_to_subpixel(m, keep_output_layer=True),
    "convtranspose_to_row_phases_hidden": lambda m: convtranspose_to_subpixel(m, keep_output_layer=True,
                                                                              interleave="row_phases"),
    "fuse_separable": fuse_separable,
    "relu_before_data_movement": relu_before_data_movement,
    "binary_margin_output": binary_margin_output,
}


def apply_rewrites(model: onnx.ModelProto, names: list[str]) -> dict[str, int]:
    """Run the named passes in order; returns {pass: sites changed}."""
    done = {}
    for name in names:
        if name not in REWRITES:
            raise ValueError(f"unknown rewrite {name!r}; known: {', '.join(REWRITES)}")
        done[name] = REWRITES[name](model)
    return done
