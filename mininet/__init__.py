"""MiniNet model definitions, datasets, training and segmentation evaluation.

The models and training need torch (the ``[train]`` extra); scoring an ONNX model
(``mininet.evaluation``, ``edge-eval-seg``) does not, so nothing here imports torch until a
model class is asked for (PEP 562 module ``__getattr__``).
"""

__version__ = "0.1.0"

_MODELS = ("MiniNet", "ERFNet", "ENet", "get_model", "list_models")
__all__ = list(_MODELS)


def __getattr__(name: str):
    if name in _MODELS:
        from mininet import models

        return getattr(models, name)
    raise AttributeError(f"module 'mininet' has no attribute {name!r}")
