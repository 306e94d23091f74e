"""Every graph rewrite is an exact identity: outputs equal within float re-association error.

References are independent of the rewrite code: PyTorch's own ConvTranspose2d + crop (the
model's ``SameConvTranspose2d``) on the same weights, and ORT on the unrewritten graph.
Tolerance: 1e-5 relative to the largest output (float32 sums of <= 9 * 64 products).
"""

from __future__ import annotations

import collections

import numpy as np
import onnx
import pytest
import torch
from onnx import TensorProto, helper, numpy_helper

from export.rewrites import apply_rewrites, convtranspose_to_subpixel, fold_crop_into_convtranspose
from edge.onnx_session import make_session
from mininet.models.layers import SameConvTranspose2d

REL_TOL = 1e-5


def deconv_graph(cin, cout, h, w, seed=0, crop=True, stride=2, bias=True, crop_end=None):
    """ConvTranspose(k3, s2, p0) + Slice(H) + Slice(W), as torch's exporter writes the 'SAME' crop."""
    rng = np.random.default_rng(seed)
    wt = rng.standard_normal((cin, cout, 3, 3)).astype(np.float32) * 0.3
    b = rng.standard_normal(cout).astype(np.float32)
    inits = [numpy_helper.from_array(wt, "W")]
    ins = ["x", "W"]
    if bias:
        inits.append(numpy_helper.from_array(b, "B"))
        ins.append("B")
    nodes = [helper.make_node("ConvTranspose", ins, ["full"], kernel_shape=[3, 3], strides=[stride, stride])]
    out = "full"
    if crop:
        eh, ew = crop_end or (2 * h, 2 * w)
        for axis, end in ((2, eh), (3, ew)):
            for nm, v in ((f"s{axis}", 0), (f"e{axis}", end), (f"a{axis}", axis), (f"t{axis}", 1)):
                inits.append(numpy_helper.from_array(np.array([v], np.int64), nm))
            nodes.append(helper.make_node("Slice", [out, f"s{axis}", f"e{axis}", f"a{axis}", f"t{axis}"], [f"c{axis}"]))
            out = f"c{axis}"
    nodes.append(helper.make_node("Relu", [out], ["y"]))  # a consumer, so the crop is not the graph output
    g = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, cin, h, w])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["n", "c", "h", "w"])], inits)
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 18)]), wt, b


def run(model, x):
    return make_session(model.SerializeToString()).run(None, {"x": x})[0]


def torch_same_deconv(wt, b, x):
    m = SameConvTranspose2d(wt.shape[0], wt.shape[1])
    with torch.no_grad():
        m.deconv.weight.copy_(torch.from_numpy(wt))
        m.deconv.bias.copy_(torch.from_numpy(b))
        return torch.relu(m(torch.from_numpy(x))).numpy()


@pytest.mark.parametrize("cin,cout,h,w", [(5, 3, 4, 6), (16, 8, 7, 5), (28, 2, 8, 16)])
@pytest.mark.parametrize("passes", [["fold_crop_into_convtranspose"], ["convtranspose_to_subpixel"],
                                    ["fold_crop_into_convtranspose", "convtranspose_to_subpixel"]])
def test_deconv_rewrites_match_torch_same_convtranspose(cin, cout, h, w, passes):
    model, wt, b = deconv_graph(cin, cout, h, w, seed=cin)
    x = np.random.default_rng(1).standard_normal((1, cin, h, w)).astype(np.float32)
    ref = torch_same_deconv(wt, b, x)
    sites = apply_rewrites(model, passes)
    assert all(v == 1 for v in sites.values())
    onnx.checker.check_model(model, full_check=True)
    ops = collections.Counter(n.op_type for n in model.graph.node)
    assert ops["Slice"] == 0
    if "convtranspose_to_subpixel" in passes:
        assert ops["ConvTranspose"] == 0 and ops["Conv"] == 4 and ops["DepthToSpace"] == 1
    got = run(model, x)
    assert got.shape == ref.shape == (1, cout, 2 * h, 2 * w)
    assert np.abs(got - ref).max() <= REL_TOL * np.abs(ref).max()


@pytest.mark.parametrize("cin,cout,h,w", [(5, 3, 4, 6), (16, 8, 7, 5), (28, 2, 8, 16)])
@pytest.mark.parametrize("bias", [True, False])
def test_row_phases_match_torch_same_convtranspose_at_any_batch(cin, cout, h, w, bias):
    model, wt, b = deconv_graph(cin, cout, h, w, seed=cin, bias=bias)
    model.graph.input[0].type.tensor_type.shape.dim[0].dim_param = "n"  # a dynamic batch
    x = np.random.default_rng(1).standard_normal((3, cin, h, w)).astype(np.float32)
    ref = torch_same_deconv(wt, b if bias else np.zeros(cout, np.float32), x)
    assert apply_rewrites(model, ["fold_crop_into_convtranspose"])["fold_crop_into_convtranspose"] == 1
    assert convtranspose_to_subpixel(model, interleave="row_phases") == 1
    onnx.checker.check_model(model, full_check=True)
    ops = collections.Counter(n.op_type for n in model.graph.node)
    assert ops["ConvTranspose"] == ops["DepthToSpace"] == 0 and ops["Conv"] == 2 and ops["Reshape"] == 1
    got = run(model, x)
    assert got.shape == ref.shape == (3, cout, 2 * h, 2 * w)
    assert np.abs(got - ref).max() <= REL_TOL * np.abs(ref).max()


def test_row_phases_leave_a_deconvolution_of_unknown_size_alone():
    model, _, _ = deconv_graph(4, 4, 4, 4)
    assert fold_crop_into_convtranspose(model) == 1
    dims = model.graph.input[0].type.tensor_type.shape.dim
    dims[2].dim_param, dims[3].dim_param = "h", "w"
    assert convtranspose_to_subpixel(model, interleave="row_phases") == 0
    assert convtranspose_to_subpixel(model) == 1  # the DepthToSpace form needs no sizes
    with pytest.raises(ValueError, match="interleave"):
        convtranspose_to_subpixel(model, interleave="pixel_shuffle")


def test_subpixel_without_bias():
    model, wt, _ = deconv_graph(6, 4, 5, 5, bias=False)
    x = np.random.default_rng(2).standard_normal((1, 6, 5, 5)).astype(np.float32)
    ref = run(model, x)
    assert convtranspose_to_subpixel(model) == 1
    got = run(model, x)
    assert np.abs(got - ref).max() <= REL_TOL * np.abs(ref).max()


@pytest.mark.parametrize("kwargs", [dict(crop=False), dict(stride=1), dict(crop_end=(7, 8)), dict(crop_end=(6, 8))])
def test_patterns_that_are_not_a_same_crop_are_left_alone(kwargs):
    """No crop, a stride-1 deconv, or a crop of another size (odd, or even but not 2x the input):
    rewriting would change the output."""
    model, _, _ = deconv_graph(4, 4, 4, 4, **kwargs)
    before = model.SerializeToString()
    assert fold_crop_into_convtranspose(model) == 0
    assert convtranspose_to_subpixel(model) == 0
    assert model.SerializeToString() == before


def test_unknown_rewrite_name_is_rejected():
    model, _, _ = deconv_graph(2, 2, 2, 2)
    with pytest.raises(ValueError, match="unknown rewrite 'nope'"):
        apply_rewrites(model, ["nope"])


@pytest.fixture(scope="module")
def mininet_onnx():
    from export.onnx_export import export_onnx
    from mininet.models import MiniNet

    torch.manual_seed(0)
    net = MiniNet(3).eval()
    with torch.no_grad():  # non-zero biases, so a dropped bias would show
        for mod in net.modules():
            if getattr(mod, "bias", None) is not None:
                mod.bias.normal_(0, 0.1)
    return net, export_onnx(net, (128, 64))


@pytest.mark.slow
def test_rewrites_on_the_exported_mininet_keep_outputs(mininet_onnx):
    net, raw = mininet_onnx
    x = np.random.default_rng(3).random((1, 3, 64, 128), dtype=np.float32) - 0.5
    with torch.no_grad():
        ref = net(torch.from_numpy(x)).numpy()
    for passes in (["fold_crop_into_convtranspose"], ["fold_crop_into_convtranspose", "convtranspose_to_subpixel"],
                   ["fold_crop_into_convtranspose", "convtranspose_to_row_phases_hidden"]):
        m = onnx.ModelProto()
        m.CopyFrom(raw)
        sites = apply_rewrites(m, passes)
        assert sites["fold_crop_into_convtranspose"] == 6  # every Upsample of MiniNet
        ops = collections.Counter(n.op_type for n in m.graph.node)
        assert ops["Slice"] == 1  # only the decoder module's channel slice stays
        got = make_session(m.SerializeToString()).run(None, {"input": x})[0]
        assert np.abs(got - ref).max() <= 1e-4 * np.abs(ref).max()
        assert (got.argmax(1) == ref.argmax(1)).mean() > 0.999


@pytest.mark.slow
@pytest.mark.parametrize("stride", [1, 2])
def test_fuse_separable_matches_torch_separable_conv(stride):
    from export.onnx_export import export_onnx  # noqa: F401  (same exporter as the product)
    from export.rewrites import fuse_separable
    from mininet.models.layers import SeparableConv2d

    torch.manual_seed(stride)
    sep = SeparableConv2d(3, 12, (3, 3), stride=stride).eval()
    with torch.no_grad():
        sep.pointwise.bias.normal_()

    class Net(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.sep = sep

        def forward(self, x):
            return torch.nn.functional.selu(self.sep(x))

    net = Net().eval()
    raw = export_onnx(net, (128, 64))
    x = np.random.default_rng(4).random((1, 3, 64, 128), dtype=np.float32) - 0.5
    with torch.no_grad():
        ref = net(torch.from_numpy(x)).numpy()
    assert fuse_separable(raw) == 1
    ops = collections.Counter(n.op_type for n in raw.graph.node)
    assert ops["Conv"] == 1 and ops["Pad"] == 0
    got = make_session(raw.SerializeToString()).run(None, {"input": x})[0]
    assert got.shape == ref.shape
    assert np.abs(got - ref).max() <= REL_TOL * np.abs(ref).max()


def test_fuse_separable_leaves_wide_inputs_alone():
    from export.rewrites import fuse_separable

    rng = np.random.default_rng(0)
    inits = [numpy_helper.from_array(rng.standard_normal((16, 1, 3, 3)).astype(np.float32), "dw"),
             numpy_helper.from_array(rng.standard_normal((8, 16, 1, 1)).astype(np.float32), "pw")]
    nodes = [helper.make_node("Conv", ["x", "dw"], ["d"], group=16, kernel_shape=[3, 3], pads=[1, 1, 1, 1]),
             helper.make_node("Conv", ["d", "pw"], ["y"], kernel_shape=[1, 1])]
    g = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 16, 8, 8])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 8, 8, 8])], inits)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 18)])
    assert fuse_separable(m) == 0  # 16 > 3 input channels: more MACs than it saves
    assert fuse_separable(m, max_in_channels=16) == 1
    x = rng.standard_normal((1, 16, 8, 8)).astype(np.float32)
    import torch.nn.functional as F
    ref = F.conv2d(F.conv2d(torch.from_numpy(x), torch.tensor(numpy_helper.to_array(inits[0])), padding=1,
                            groups=16), torch.tensor(numpy_helper.to_array(inits[1]))).numpy()
    got = run(m, x)
    assert np.abs(got - ref).max() <= REL_TOL * np.abs(ref).max()


def test_subpixel_can_keep_the_output_layer():
    model, _, _ = deconv_graph(4, 2, 4, 4)
    # make the crop the graph output (MiniNet's logits layer)
    relu = [n for n in model.graph.node if n.op_type == "Relu"][0]
    model.graph.node.remove(relu)
    model.graph.output[0].name = "c3"
    assert convtranspose_to_subpixel(model, keep_output_layer=True) == 0
    assert convtranspose_to_subpixel(model) == 1


def test_compare_logits_counts_agreement_and_label_miou():
    from export.parity import compare_logits

    a = np.zeros((1, 3, 2, 2), np.float32)
    a[0, 0] = 1.0  # every pixel class 0
    b = a.copy()
    b[0, 2, 0, 0] = 5.0  # one pixel becomes class 2
    r = compare_logits([a], [b])
    assert r["argmax_agreement_pct"] == 75.0
    assert r["max_abs_logit_diff"] == 5.0
    # class 0: IoU 3/4, class 2: 0/1 -> mean 37.5
    assert r["label_miou_pct"] == pytest.approx(37.5)
    with pytest.raises(ValueError, match="shapes differ"):
        compare_logits([a], [b[:, :2]])


@pytest.mark.slow
def test_relu_moves_before_the_row_phase_interleave_and_outputs_stay():
    from export.onnx_export import export_onnx
    from mininet.models import MiniNetReLU

    torch.manual_seed(1)
    net = MiniNetReLU(2).eval()
    with torch.no_grad():
        for mod in net.modules():
            if getattr(mod, "bias", None) is not None:
                mod.bias.normal_(0, 0.1)
    m = export_onnx(net, (128, 64))
    sites = apply_rewrites(m, ["fold_crop_into_convtranspose", "convtranspose_to_row_phases_hidden",
                               "relu_before_data_movement"])
    # each of the 5 row-phase interleaves is Transpose -> Reshape -> Transpose: 3 ops per Relu
    assert sites["convtranspose_to_row_phases_hidden"] == 5 and sites["relu_before_data_movement"] == 15
    producer = {o: n for n in m.graph.node for o in n.output}
    fed_by = collections.Counter(producer[n.input[0]].op_type for n in m.graph.node if n.op_type == "Relu")
    assert not set(fed_by) & {"Reshape", "Transpose", "Slice"} and fed_by["Conv"] > 0
    onnx.checker.check_model(m, full_check=True)
    x = np.random.default_rng(4).random((1, 3, 64, 128), dtype=np.float32) - 0.5
    with torch.no_grad():
        ref = net(torch.from_numpy(x)).numpy()
    got = make_session(m.SerializeToString()).run(None, {"input": x})[0]
    assert np.abs(got - ref).max() <= 1e-4 * np.abs(ref).max()
    # a graph without Relu after data movement (MiniNet v1: Selu) is left alone
    from mininet.models import MiniNet

    v1 = export_onnx(MiniNet(2).eval(), (128, 64))
    apply_rewrites(v1, ["fold_crop_into_convtranspose", "convtranspose_to_row_phases_hidden"])
    assert apply_rewrites(v1, ["relu_before_data_movement"])["relu_before_data_movement"] == 0


def _output_layer_graph(cout, op="ConvTranspose", seed=1):
    """The output layer alone as the graph output: ConvTranspose(k3, s2, pads [0,0,1,1]) or Conv(k3)."""
    rng = np.random.default_rng(seed)
    cin = 4
    shape = (cin, cout, 3, 3) if op == "ConvTranspose" else (cout, cin, 3, 3)
    wt = rng.standard_normal(shape).astype(np.float32) * 0.3
    b = rng.standard_normal(cout).astype(np.float32)
    attrs = dict(kernel_shape=[3, 3], strides=[2, 2], pads=[0, 0, 1, 1]) if op == "ConvTranspose" else dict(pads=[1, 1, 1, 1])
    g = helper.make_graph([helper.make_node(op, ["x", "W", "B"], ["logits"], name="out", **attrs)], "g",
                          [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["n", cin, 6, 8])],
                          [helper.make_tensor_value_info("logits", TensorProto.FLOAT, ["n", cout, None, None])],
                          [numpy_helper.from_array(wt, "W"), numpy_helper.from_array(b, "B")])
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 18)])


@pytest.mark.parametrize("op", ["ConvTranspose", "Conv"])
def test_binary_margin_output_is_the_margin_of_the_two_logits(op):
    from export.rewrites import binary_margin_output

    model = _output_layer_graph(2, op)
    x = np.random.default_rng(2).standard_normal((3, 4, 6, 8)).astype(np.float32)
    ref = run(model, x)
    assert binary_margin_output(model) == 1
    onnx.checker.check_model(model, full_check=True)
    got = run(model, x)
    assert got.shape == (3, 1) + ref.shape[2:]
    margin = ref[:, 1:2] - ref[:, 0:1]
    assert np.abs(got - margin).max() <= REL_TOL * np.abs(margin).max()
    np.testing.assert_array_equal(got[:, 0] > 0, ref.argmax(1) == 1)
    assert {t.name for t in model.graph.initializer} == {"out_margin_weight", "out_margin_bias"}


def test_binary_margin_output_leaves_other_outputs_alone():
    from export.rewrites import binary_margin_output

    three = _output_layer_graph(3)
    assert binary_margin_output(three) == 0 and three.graph.output[0].type.tensor_type.shape.dim[1].dim_value == 3
    cropped, _, _ = deconv_graph(4, 2, 4, 4)  # the output is a Relu after the crop, not the layer
    assert binary_margin_output(cropped) == 0


def test_compare_logits_reads_a_binary_margin_against_two_logits():
    from export.parity import compare_logits

    a = np.zeros((1, 2, 2, 2), np.float32)
    a[0, 1] = [[1.0, -1.0], [0.5, 0.0]]  # class 1 at two pixels; the tie at (1, 1) is class 0
    d = a[:, 1:2] - a[:, 0:1]
    assert compare_logits([a], [d])["argmax_agreement_pct"] == 100.0
    flipped = d.copy()
    flipped[0, 0, 1, 1] = 0.25  # the tie becomes class 1
    r = compare_logits([a], [flipped])
    assert r["argmax_agreement_pct"] == 75.0 and r["max_abs_logit_diff"] == 0.25
