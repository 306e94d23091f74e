"""Keyframe selection of the paper (§III-A): base trigger → candidate window → quality → semantic score.

Entry point: :class:`KeyframeSelector` (streaming, one frame at a time), used by both
``edge-replay`` and the daemon so recorded and live flights run the same code path.
"""

from edge.keyframes.quality import (
    BRIGHTNESS_SCORES,
    DEFAULT_BRIGHTNESS,
    DEFAULT_SHARPNESS,
    SHARPNESS_SCORES,
    normalise_in_window,
    quality_raw,
)
from edge.keyframes.selector import BASE_TRIGGER_STAGES, MODES, STAGES, Keyframe, KeyframeSelector, SelectorConfig
from edge.keyframes.semantic import semantic_scores
from edge.keyframes.triggers import (
    TRIGGERS,
    VISUAL_RULES,
    BaseTrigger,
    PoseTrigger,
    PoseTriggerConfig,
    VisualTrigger,
    VisualTriggerConfig,
)
from edge.keyframes.window import Window, candidate_window

__all__ = [
    "BASE_TRIGGER_STAGES",
    "BRIGHTNESS_SCORES",
    "DEFAULT_BRIGHTNESS",
    "DEFAULT_SHARPNESS",
    "MODES",
    "SHARPNESS_SCORES",
    "STAGES",
    "TRIGGERS",
    "VISUAL_RULES",
    "Keyframe",
    "KeyframeSelector",
    "SelectorConfig",
    "BaseTrigger",
    "PoseTrigger",
    "PoseTriggerConfig",
    "VisualTrigger",
    "VisualTriggerConfig",
    "Window",
    "candidate_window",
    "normalise_in_window",
    "quality_raw",
    "semantic_scores",
]
