"""JPEG for the outbox: encoding a frame at enqueue, and shrinking an item to a per-item byte cap.

Shrinking lowers the JPEG quality first, then downscales. The stored item is never changed; the
smaller copy is made each time it is sent, and the same input gives the same bytes, so a retry
sends an identical envelope under the same id.
"""

from __future__ import annotations

from typing import Any

from . import envelope as env_mod

__all__ = ["encode_jpeg", "fit_to_cap", "ReencodeError"]

_QUALITIES = (80, 65, 50, 35)
_SCALE_STEP = 0.75
_MIN_SIDE = 32  # below this a keyframe is useless to the ground


class ReencodeError(ValueError):
    pass


def encode_jpeg(image: Any, quality: int) -> bytes:
    """BGR uint8 HxWx3 (or HxW) array -> JPEG bytes. cv2 is imported here so the outbox loads fast."""
    import cv2
    import numpy as np

    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim not in (2, 3):
        raise ValueError("outbox: image must be JPEG bytes or a uint8 HxW / HxWx3 BGR array")
    if image.ndim == 3 and image.shape[2] not in (1, 3):
        raise ValueError(f"outbox: image array must have 1 or 3 channels, got shape {image.shape}")
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError(f"outbox: OpenCV could not JPEG-encode an array of shape {image.shape}")
    return buf.tobytes()


def fit_to_cap(blob: bytes, cap: int) -> bytes:
    """Return ``blob`` if it fits ``cap`` bytes, else a re-encoded envelope that does."""
    if len(blob) <= cap:
        return blob
    import cv2
    import numpy as np

    env = env_mod.decode(blob)
    img = cv2.imdecode(np.frombuffer(env.payload, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ReencodeError(f"reencode: item {env.id} payload is not a decodable JPEG")
    header_bytes = len(blob) - len(env.payload) + 200  # header grows by the provenance record
    h0, w0 = img.shape[:2]
    scale = 1.0
    while True:
        if scale < 1.0:
            size = (max(1, round(w0 * scale)), max(1, round(h0 * scale)))
            frame = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
        else:
            frame = img
        for q in _QUALITIES:
            ok, buf = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, q])
            if ok and len(buf) + header_bytes <= cap:
                env.extra = {**env.extra, "reencoded": {"quality": q, "scale": round(scale, 4),
                                                        "original_bytes": len(env.payload)}}
                env.payload = buf.tobytes()
                out = env_mod.encode(env)
                if len(out) <= cap:
                    return out
        scale *= _SCALE_STEP
        if min(h0, w0) * scale < _MIN_SIDE:
            raise ReencodeError(
                f"reencode: item {env.id} ({len(blob)} bytes) cannot fit {cap} bytes even at"
                f" {_MIN_SIDE} px and quality {_QUALITIES[-1]}"
            )
