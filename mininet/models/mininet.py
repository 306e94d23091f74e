"""MiniNet v1 (Alonso, Riazuelo, Murillo, ICRA 2019), as in the official TF code.

Faithful to Shathe/MiniNet-v1 ``Mininet.py``: separable convolutions without batch norm, SELU,
alpha dropout, 386 channels at 1/64 (the paper's "386" is what the code uses), dilation on the
last 1x3 convolution of a module only and horizontally only, TF-'SAME' alignment and
full-resolution logits. Reference: ``Mininet.py`` of https://github.com/Shathe/MiniNet-v1 (HEAD
``6a52277``), the code of the paper https://ieeexplore.ieee.org/abstract/document/8793923.

:class:`MiniNetReLU` (``"mininet-relu"``) is a variant: the same layers and weights, with
ReLU for SELU and plain dropout for alpha dropout. ONNX Runtime fuses a ReLU into the Conv before
it (FP32) and drops it into QLinearConv's output range (INT8), while SELU is a separate pass with
no INT8 kernel; the layer shapes match, so a MiniNet checkpoint can initialise it.
:class:`MiniNetReLULowRank` (``"mininet-relu-lr"``) is ``mininet-relu`` with its hidden
upsamplings factored into a 1x1 convolution and a narrower transposed one (half the MACs).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from edge.contract import SIZE_MULTIPLE
from mininet.models.layers import SameConvTranspose2d, SeparableConv2d

__all__ = ["MiniNet", "MiniNetReLU", "MiniNetReLULowRank", "MiniNetModule", "Downsample", "Upsample",
           "LowRankUpsample", "ACTIVATIONS"]

# activation name -> (function, the dropout that keeps its statistics)
ACTIVATIONS = {"selu": (F.selu, nn.AlphaDropout), "relu": (F.relu, nn.Dropout)}


def _activation(name: str):
    try:
        return ACTIVATIONS[name]
    except KeyError:
        raise ValueError(f"unknown activation {name!r}; use one of {', '.join(ACTIVATIONS)}") from None


class Downsample(nn.Module):
    """Separable 3x3 stride-2 convolution + SELU (no max-pool concat, no BN: that is v2)."""

    def __init__(self, in_ch: int, out_ch: int, activation: str = "selu"):
        super().__init__()
        self.conv = SeparableConv2d(in_ch, out_ch, (3, 3), stride=2)
        self.act = _activation(activation)[0]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.conv(x))


class Upsample(nn.Module):
    """Transposed 3x3 stride-2 convolution, SELU except on the output logits."""

    def __init__(self, in_ch: int, out_ch: int, last: bool = False, activation: str = "selu"):
        super().__init__()
        self.deconv = SameConvTranspose2d(in_ch, out_ch)
        self.last = last
        self.act = _activation(activation)[0]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.deconv(x)
        return x if self.last else self.act(x)


class LowRankUpsample(nn.Module):
    """An :class:`Upsample` factored through ``rank`` channels: a 1x1 convolution (no bias, no
    activation) into the transposed 3x3 convolution. Same function class as the full layer when
    ``rank >= in_ch``; fewer MACs when ``rank`` is well below ``in_ch`` (see ``from_dense``)."""

    def __init__(self, in_ch: int, out_ch: int, rank: int, activation: str = "selu"):
        super().__init__()
        self.reduce = nn.Conv2d(in_ch, rank, 1, bias=False)
        self.up = Upsample(rank, out_ch, activation=activation)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.up(self.reduce(x))

    @staticmethod
    def from_dense(weight: torch.Tensor, rank: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(1x1 weight [rank, in, 1, 1], transposed weight [rank, out, 3, 3]) whose product is the
        best rank-``rank`` approximation (truncated SVD, the singular values split evenly) of a
        transposed weight [in, out, 3, 3]."""
        cin = weight.shape[0]
        u, s, vh = torch.linalg.svd(weight.reshape(cin, -1).double(), full_matrices=False)
        k = min(rank, s.numel())  # a rank above the matrix's own is exact; the extra channels are zeros
        root = s[:k].sqrt()
        reduce = torch.zeros(rank, cin, dtype=torch.float64)
        up = torch.zeros(rank, vh.shape[1], dtype=torch.float64)
        reduce[:k] = (u[:, :k] * root).T
        up[:k] = root[:, None] * vh[:k]
        return reduce.reshape(rank, cin, 1, 1).to(weight.dtype), up.reshape(rank, *weight.shape[1:]).to(weight.dtype)


class MiniNetModule(nn.Module):
    """The convolutional module (paper Fig. 4): four separable convs, two residual sums.

    conv 1x3 -> SELU -> conv 3x1 (= x2) -> SELU -> conv 3x1 -> SELU -> conv 1x3 (dilated
    horizontally by ``dilation``) -> + x2 -> alpha dropout -> + input[:, :channels] -> SELU.
    The input may have more channels than the output (decoder module 96 -> 48): the residual is
    the first ``channels`` input channels.
    """

    def __init__(self, in_ch: int, channels: int, dilation: int = 1, dropout: float = 0.25,
                 activation: str = "selu"):
        super().__init__()
        if in_ch < channels:
            raise ValueError("MiniNetModule: the sliced residual needs in_ch >= channels")
        self.channels = channels
        self.conv1 = SeparableConv2d(in_ch, channels, (1, 3))
        self.conv2 = SeparableConv2d(channels, channels, (3, 1))
        # The official code passes dilation_rate=(1, d) to the 3x1 conv too, a no-op in TF.
        self.conv3 = SeparableConv2d(channels, channels, (3, 1))
        self.conv4 = SeparableConv2d(channels, channels, (1, 3), dilation=(1, dilation))
        act, drop = _activation(activation)
        self.act = act
        self.dropout = drop(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        act = self.act
        y = act(self.conv1(x))
        x2 = self.conv2(y)
        y = act(self.conv3(act(x2)))
        y = self.conv4(y) + x2
        y = self.dropout(y)
        return act(y + x[:, : self.channels])


class MiniNet(nn.Module):
    """MiniNet v1. ``forward`` takes NCHW input prepared by ``edge.contract.preprocess``
    (BGR, x/255 - 0.5) with H and W divisible by 64, and returns logits at input resolution."""

    activation = "selu"

    def __init__(self, num_classes: int, dropout: float = 0.25):
        super().__init__()
        if num_classes < 1:
            raise ValueError("MiniNet: num_classes must be >= 1")
        self.num_classes = num_classes
        a = self.activation
        self.d1 = Downsample(3, 12, a)
        self.d2 = Downsample(12, 24, a)
        self.d3 = Downsample(24, 48, a)
        self.d4 = Downsample(48, 96, a)
        # Branch 1: 1/16 resolution, growing horizontal dilation.
        self.branch1 = nn.Sequential(*[MiniNetModule(96, 96, d, dropout, a) for d in (1, 2, 4, 8)])
        # Branch 2: down to 1/64 and back to 1/16.
        self.d5 = Downsample(96, 192, a)
        self.m_d5 = MiniNetModule(192, 192, 1, dropout, a)
        self.d6 = Downsample(192, 386, a)
        self.m_d6 = nn.Sequential(MiniNetModule(386, 386, 1, dropout, a), MiniNetModule(386, 386, 1, dropout, a))
        self.up1 = Upsample(386, 192, activation=a)
        self.m_up1 = MiniNetModule(192, 192, 1, dropout, a)
        self.up2 = Upsample(192 + 192, 96, activation=a)
        # Decoder: join at 1/16 and upsample straight away to 1/8.
        self.up_join = Upsample(96 + 96 + 96, 96, activation=a)
        self.m_dec = MiniNetModule(96, 48, 1, dropout, a)
        self.up3 = Upsample(48 + 48, 32, activation=a)
        self.up4 = Upsample(32 + 24, 16, activation=a)
        self.out = Upsample(16 + 12, num_classes, last=True, activation=a)

    @staticmethod
    def check_input_size(height: int, width: int) -> None:
        if height % SIZE_MULTIPLE or width % SIZE_MULTIPLE or height <= 0 or width <= 0:
            raise ValueError(
                f"MiniNet: input size {width}x{height} (WxH) is not divisible by {SIZE_MULTIPLE}; "
                f"use e.g. {max(SIZE_MULTIPLE, round(width / SIZE_MULTIPLE) * SIZE_MULTIPLE)}x"
                f"{max(SIZE_MULTIPLE, round(height / SIZE_MULTIPLE) * SIZE_MULTIPLE)}"
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not torch.jit.is_tracing() and not torch.compiler.is_compiling():
            self.check_input_size(x.shape[-2], x.shape[-1])
        d1 = self.d1(x)
        d2 = self.d2(d1)
        d3 = self.d3(d2)
        d4 = self.d4(d3)
        b1 = self.branch1(d4)
        d5 = self.m_d5(self.d5(d4))
        d6 = self.m_d6(self.d6(d5))
        u1 = self.m_up1(self.up1(d6))
        u2 = self.up2(torch.cat([u1, d5], 1))
        j = self.up_join(torch.cat([b1, u2, d4], 1))
        m = self.m_dec(j)
        u3 = self.up3(torch.cat([m, d3], 1))
        u4 = self.up4(torch.cat([u3, d2], 1))
        return self.out(torch.cat([u4, d1], 1))


class MiniNetReLU(MiniNet):
    """MiniNet v1 with ReLU for SELU and dropout for alpha dropout (``"mininet-relu"``): same
    layers, parameters and MACs, cheaper activations on ONNX Runtime's CPU kernels."""

    activation = "relu"


class MiniNetReLULowRank(MiniNetReLU):
    """``mininet-relu`` with its five hidden upsamplings factored (``"mininet-relu-lr"``): each
    transposed 3x3 convolution C_in -> C_out becomes a 1x1 convolution C_in -> r followed by the
    transposed 3x3 r -> C_out, with the ranks r of ``RANKS``. 1,986,531 parameters and 0.268 GMAC at
    512x256, against 3,058,435 and 0.526 for ``mininet-relu``. A ``mininet-relu`` (or ``mininet``)
    state dict initialises it through each layer's truncated SVD (``adapt_state_dict``; every other
    weight as it is), which is how ``edge-factorize`` makes one from a trained checkpoint."""

    # layer -> rank; chosen on the text model's validation images (models/mininet-text/training/v2-lowrank/)
    RANKS = {"up1": 64, "up2": 32, "up_join": 24, "up3": 16, "up4": 12}

    def __init__(self, num_classes: int, dropout: float = 0.25):
        super().__init__(num_classes, dropout)
        for name, rank in self.RANKS.items():
            dense = getattr(self, name).deconv.deconv
            setattr(self, name, LowRankUpsample(dense.in_channels, dense.out_channels, rank, activation=self.activation))

    @classmethod
    def adapt_state_dict(cls, state: dict, src_arch: str) -> dict:
        """A ``mininet-relu`` or ``mininet`` state dict as this model's, its upsamplings factored;
        any other state dict as it is (``load_state_dict`` then says what does not fit)."""
        if src_arch not in ("mininet", "mininet-relu"):
            return state
        state = dict(state)
        for name, rank in cls.RANKS.items():
            w = state.pop(f"{name}.deconv.deconv.weight")
            reduce, up = LowRankUpsample.from_dense(w, rank)
            state[f"{name}.reduce.weight"] = reduce
            state[f"{name}.up.deconv.deconv.weight"] = up
            state[f"{name}.up.deconv.deconv.bias"] = state.pop(f"{name}.deconv.deconv.bias")
        return state
