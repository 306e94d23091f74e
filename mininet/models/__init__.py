"""Segmentation models: MiniNet v1 and the paper's baselines, looked up by name."""

from __future__ import annotations

from typing import Callable

from torch import nn

from mininet.models.enet import ENet
from mininet.models.erfnet import ERFNet
from mininet.models.mininet import MiniNet, MiniNetReLU, MiniNetReLULowRank

__all__ = ["MiniNet", "MiniNetReLU", "MiniNetReLULowRank", "ERFNet", "ENet", "get_model", "list_models", "MODELS"]

MODELS: dict[str, Callable[..., nn.Module]] = {"mininet": MiniNet, "mininet-relu": MiniNetReLU, "mininet-relu-lr": MiniNetReLULowRank, "erfnet": ERFNet, "enet": ENet}


def list_models() -> list[str]:
    return sorted(MODELS)


def get_model(name: str, num_classes: int, **kwargs) -> nn.Module:
    try:
        builder = MODELS[name.lower()]
    except KeyError:
        raise ValueError(f"unknown architecture {name!r}; known: {', '.join(list_models())}") from None
    return builder(num_classes, **kwargs)
