"""MiniNet v1 faithfulness (params, MACs, shapes, TF-'SAME' alignment) and the baselines."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from mininet.macs import count_macs  # noqa: E402
from mininet.models import ENet, ERFNet, MiniNet, MiniNetReLU, MiniNetReLULowRank, get_model, list_models  # noqa: E402
from mininet.models.layers import SameConvTranspose2d, SeparableConv2d  # noqa: E402
from mininet.models.mininet import LowRankUpsample, MiniNetModule  # noqa: E402


def n_params(m: torch.nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())


@pytest.mark.parametrize("classes", [1, 2, 11, 19, 20])
def test_mininet_parameter_count_is_exact(classes):
    assert n_params(MiniNet(classes)) == 3_057_929 + 253 * classes


@pytest.mark.parametrize("classes", [2, 19])
def test_mininet_macs_at_512x256(classes):
    macs = count_macs(MiniNet(classes), (1, 3, 256, 512)).total
    expected = 509.2e6 + 8.26e6 * classes
    assert abs(macs - expected) / expected < 0.005


def test_mac_counter_counts_known_layers():
    conv = torch.nn.Conv2d(4, 8, 3, padding=1)
    assert count_macs(conv, (1, 4, 10, 10)).total == 10 * 10 * 8 * 4 * 9
    dw = torch.nn.Conv2d(4, 4, 3, padding=1, groups=4)
    assert count_macs(dw, (1, 4, 10, 10)).total == 10 * 10 * 4 * 9
    de = torch.nn.ConvTranspose2d(4, 6, 3, stride=2)
    assert count_macs(de, (1, 4, 5, 5)).total == 5 * 5 * 4 * 6 * 9


@pytest.mark.parametrize("hw", [(256, 512), (64, 64), (128, 320), (512, 1024)])
def test_mininet_output_is_full_resolution(hw):
    m = MiniNet(3).eval()
    with torch.no_grad():
        out = m(torch.zeros(1, 3, *hw))
    assert out.shape == (1, 3, *hw)


@pytest.mark.parametrize("hw", [(250, 512), (256, 500), (32, 64)])
def test_mininet_rejects_sizes_not_divisible_by_64(hw):
    with pytest.raises(ValueError, match="divisible by 64"):
        MiniNet(2)(torch.zeros(1, 3, *hw))


def test_mininet_architecture_details():
    m = MiniNet(2)
    assert m.d6.conv.pointwise.out_channels == 386
    # No batch norm anywhere; alpha dropout with the default rate.
    assert not any(isinstance(x, torch.nn.modules.batchnorm._BatchNorm) for x in m.modules())
    drops = [x for x in m.modules() if isinstance(x, torch.nn.AlphaDropout)]
    assert drops and all(d.p == 0.25 for d in drops)
    assert all(d.p == 0.1 for d in MiniNet(2, dropout=0.1).modules() if isinstance(d, torch.nn.AlphaDropout))
    # Dilation only on the last 1x3 conv of a module, horizontally.
    for module, d in zip(m.branch1, (1, 2, 4, 8)):
        assert module.conv4.depthwise.kernel_size == (1, 3) and module.conv4.depthwise.dilation == (1, d)
        for conv in (module.conv1, module.conv2, module.conv3):
            assert conv.depthwise.dilation == (1, 1)
        assert module.conv2.depthwise.kernel_size == (3, 1) and module.conv3.depthwise.kernel_size == (3, 1)


def test_module_sliced_residual_and_internal_skip():
    torch.manual_seed(0)
    mod = MiniNetModule(96, 48).eval()
    x = torch.randn(1, 96, 8, 16)
    with torch.no_grad():
        for conv in (mod.conv1, mod.conv2, mod.conv3, mod.conv4):
            conv.pointwise.weight.zero_()
            conv.pointwise.bias.zero_()
        y = mod(x)
        # Every conv outputs 0, so the module reduces to selu(x[:, :48]).
        torch.testing.assert_close(y, torch.nn.functional.selu(x[:, :48]))
        # The internal skip: conv4 + x2 where x2 is conv2's output before SELU.
        mod.conv2.pointwise.bias.fill_(0.3)
        y = mod(x)
        torch.testing.assert_close(y, torch.nn.functional.selu(x[:, :48] + 0.3))


def _tf_same_conv_stride2_reference(x: np.ndarray, k: np.ndarray) -> np.ndarray:
    """1-channel 3x3 stride-2 conv, TF 'SAME' on even sizes: pad 0 before, 1 after."""
    h, w = x.shape
    xp = np.zeros((h + 1, w + 1), x.dtype)
    xp[:h, :w] = x
    out = np.zeros((h // 2, w // 2), x.dtype)
    for i in range(h // 2):
        for j in range(w // 2):
            out[i, j] = (xp[2 * i:2 * i + 3, 2 * j:2 * j + 3] * k).sum()
    return out


def _tf_same_deconv_reference(x: np.ndarray, k: np.ndarray) -> np.ndarray:
    """1-channel conv2d_transpose k3 s2 'SAME': scatter to 2i+a, keep [0, 2H)."""
    h, w = x.shape
    full = np.zeros((2 * h + 1, 2 * w + 1), x.dtype)
    for i in range(h):
        for j in range(w):
            full[2 * i:2 * i + 3, 2 * j:2 * j + 3] += x[i, j] * k
    return full[: 2 * h, : 2 * w]


def test_stride2_separable_conv_matches_tf_same_alignment():
    torch.manual_seed(1)
    conv = SeparableConv2d(1, 1, (3, 3), stride=2)
    with torch.no_grad():
        conv.pointwise.weight.fill_(1.0)
        conv.pointwise.bias.zero_()
    x = torch.randn(1, 1, 8, 12)
    ref = _tf_same_conv_stride2_reference(x[0, 0].numpy(), conv.depthwise.weight[0, 0].detach().numpy())
    np.testing.assert_allclose(conv(x)[0, 0].detach().numpy(), ref, rtol=1e-5, atol=1e-5)


def test_deconv_matches_tf_same_alignment():
    torch.manual_seed(2)
    de = SameConvTranspose2d(1, 1)
    with torch.no_grad():
        de.deconv.bias.zero_()
    x = torch.randn(1, 1, 4, 6)
    out = de(x)[0, 0].detach().numpy()
    assert out.shape == (8, 12)
    ref = _tf_same_deconv_reference(x[0, 0].numpy(), de.deconv.weight[0, 0].detach().numpy())
    np.testing.assert_allclose(out, ref, rtol=1e-5, atol=1e-5)


def test_erfnet_parameters_and_shape():
    m = ERFNet(19).eval()
    assert abs(n_params(m) - 2.07e6) / 2.07e6 < 0.02
    with torch.no_grad():
        assert m(torch.zeros(1, 3, 256, 512)).shape == (1, 19, 256, 512)
    assert abs(count_macs(m).total - 6.65e9) / 6.65e9 < 0.01


def test_enet_parameters_and_shape():
    m = ENet(19).eval()
    assert 0.35e6 <= n_params(m) <= 0.37e6
    with torch.no_grad():
        assert m(torch.zeros(1, 3, 256, 512)).shape == (1, 19, 256, 512)
    assert abs(count_macs(m).total - 1.01e9) / 1.01e9 < 0.02


@pytest.mark.parametrize("cls", [ERFNet, ENet])
def test_baselines_reject_sizes_not_divisible_by_8(cls):
    with pytest.raises(ValueError, match="divisible by 8"):
        cls(2)(torch.zeros(1, 3, 60, 64))


def test_registry():
    assert list_models() == ["enet", "erfnet", "mininet", "mininet-relu", "mininet-relu-lr"]
    assert isinstance(get_model("MiniNet", 2), MiniNet)
    with pytest.raises(ValueError, match="unknown architecture 'segformer'"):
        get_model("segformer", 2)


def test_mininet_trains_one_step():
    torch.manual_seed(0)
    m = MiniNet(2)
    opt = torch.optim.Adam(m.parameters(), 1e-3)
    x = torch.randn(2, 3, 64, 128)
    y = torch.randint(0, 2, (2, 64, 128))
    losses = []
    for _ in range(3):
        loss = torch.nn.functional.cross_entropy(m(x), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert all(np.isfinite(losses)) and losses[-1] < losses[0]


def test_relu_variant_has_mininets_layers_and_other_activations():
    v1, relu = MiniNet(2), get_model("mininet-relu", 2)
    assert isinstance(relu, MiniNetReLU)
    assert n_params(relu) == n_params(v1) == 3_057_929 + 253 * 2
    assert count_macs(relu, (1, 3, 256, 512)).total == count_macs(v1, (1, 3, 256, 512)).total
    assert not any(isinstance(m, torch.nn.AlphaDropout) for m in relu.modules())
    assert {m.p for m in relu.modules() if isinstance(m, torch.nn.Dropout)} == {0.25}
    relu.load_state_dict(v1.state_dict())            # a v1 checkpoint initialises the variant
    v1.eval(), relu.eval()
    x = torch.randn(1, 3, 64, 128)
    with torch.no_grad():
        assert not torch.allclose(v1(x), relu(x))     # the activation really changed
        # ReLU feature maps are never negative: the first downsampling's output
        assert float(relu.d1(x).min()) >= 0.0 and float(v1.d1(x).min()) < 0.0
    with pytest.raises(ValueError, match="unknown activation"):
        MiniNetModule(8, 8, activation="gelu")


def test_lowrank_variant_counts_and_shapes():
    lr = get_model("mininet-relu-lr", 2)
    assert isinstance(lr, MiniNetReLULowRank) and isinstance(lr, MiniNetReLU)
    assert n_params(lr) == 1_986_531
    assert count_macs(lr, (1, 3, 256, 512)).total == 267_645_440   # against 525,701,632 for mininet-relu
    for name, rank in MiniNetReLULowRank.RANKS.items():
        layer = getattr(lr, name)
        assert isinstance(layer, LowRankUpsample) and layer.reduce.out_channels == rank
    with torch.no_grad():
        assert lr.eval()(torch.randn(1, 3, 64, 128)).shape == (1, 2, 64, 128)


def test_lowrank_factors_are_the_truncated_svd():
    torch.manual_seed(0)
    w = torch.randn(40, 6, 3, 3)
    s = torch.linalg.svd(w.reshape(40, -1), full_matrices=False).S
    for rank in (5, 20, 54):
        reduce, up = LowRankUpsample.from_dense(w, rank)
        assert reduce.shape == (rank, 40, 1, 1) and up.shape == (rank, 6, 3, 3)
        approx = reduce.reshape(rank, 40).T @ up.reshape(rank, -1)
        err = float(((approx - w.reshape(40, -1)) ** 2).sum())
        assert err == pytest.approx(float((s[rank:] ** 2).sum()), rel=1e-4, abs=1e-6)  # Eckart-Young


def test_lowrank_layer_at_full_rank_is_the_dense_layer():
    torch.manual_seed(1)
    from mininet.models.mininet import Upsample

    dense = Upsample(12, 5, activation="relu").eval()
    torch.nn.init.normal_(dense.deconv.deconv.bias)
    low = LowRankUpsample(12, 5, rank=12, activation="relu").eval()
    r, u = LowRankUpsample.from_dense(dense.deconv.deconv.weight.detach(), 12)
    low.load_state_dict({"reduce.weight": r, "up.deconv.deconv.weight": u, "up.deconv.deconv.bias": dense.deconv.deconv.bias})
    x = torch.randn(2, 12, 7, 9)
    with torch.no_grad():
        assert torch.allclose(low(x), dense(x), atol=1e-5)


def test_a_relu_checkpoint_initialises_the_lowrank_variant():
    torch.manual_seed(2)
    relu = MiniNetReLU(2).eval()
    lr = MiniNetReLULowRank(2).eval()
    state = lr.adapt_state_dict(relu.state_dict(), "mininet-relu")
    lr.load_state_dict(state)                                      # every key fits, none left over
    dense = relu.state_dict()
    factored = {f"{n}." for n in MiniNetReLULowRank.RANKS}
    kept = [k for k in dense if not any(k.startswith(p) for p in factored)]
    assert kept and all(torch.equal(state[k], dense[k]) for k in kept)   # every other weight as it is
    assert torch.equal(state["up_join.up.deconv.deconv.bias"], relu.state_dict()["up_join.deconv.deconv.bias"])
    # a state dict of another architecture passes through untouched (load_state_dict then fails)
    other = {"x": torch.zeros(1)}
    assert lr.adapt_state_dict(other, "enet") is other
    with pytest.raises(RuntimeError):
        lr.load_state_dict(lr.adapt_state_dict(relu.state_dict(), "enet"))
