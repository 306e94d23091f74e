"""CAMERA_IMAGE_CAPTURED.file_url: how the drone names a keyframe for a ground station, and how
the ground reads that name back (docs/daemon.md, "file_url").

The drone builds it (:func:`template_for`, then :func:`render` per capture):

1. ``[mavlink] file_url``, a template with ``{vehicle}``, ``{id}`` (the outbox item id), ``{index}``;
2. with an HTTP uplink, the item under the receiver URL it is POSTed to: ``<url>/<vehicle>/<id>.jpg``,
   which edge-ground serves once the item is delivered;
3. otherwise ``mininet-edge://<vehicle>/<id>``, a name the ground viewer resolves.

The ground reads any of them (and the old ``outbox:<id>``) with :func:`parse`. A fragment, such as
the ``#position=unknown`` the camera appends when it knows no position, is not part of the name.
"""

from __future__ import annotations

import re
from urllib.parse import urlsplit

from edge.outbox.envelope import NAME_PATTERN

__all__ = ["SCHEME", "MAX_LEN", "template_for", "check_template", "render", "parse"]

SCHEME = "mininet-edge"
MAX_LEN = 205  # CAMERA_IMAGE_CAPTURED.file_url is char[205]
_NAME = re.compile(NAME_PATTERN)  # ids and vehicle names (path-safe on the ground)


def check_template(template: str) -> str | None:
    """None if ``template`` renders, else what is wrong with it."""
    try:
        template.format(vehicle="v", id="i", index=0)
    except (KeyError, IndexError, ValueError) as e:
        return f"{type(e).__name__}: {e}"
    if len(template) > MAX_LEN:
        return f"longer than {MAX_LEN} characters"
    return None


def template_for(configured: str, transport: str = "", http_url: str = "") -> str:
    """The template in force: ``configured`` (``[mavlink] file_url``) if set; else, for an HTTP
    uplink posting to ``http_url``, its item URL; else the ``mininet-edge://`` name."""
    if configured:
        return configured
    if transport == "http" and http_url:
        return http_url.rstrip("/").replace("{", "{{").replace("}", "}}") + "/{vehicle}/{id}.jpg"
    return SCHEME + "://{vehicle}/{id}"


def render(template: str, vehicle: str, item_id: str, index: int) -> str:
    return template.format(vehicle=vehicle, id=item_id, index=index)


def parse(file_url: str) -> tuple[str | None, str] | None:
    """(vehicle or None, item id) that a file_url names, or None when it names no keyframe:
    ``mininet-edge://<vehicle>/<id>``, ``http(s)://…/<vehicle>/<id>.jpg``, ``outbox:<id>``."""
    u = urlsplit(file_url.strip())
    vehicle, item_id = None, ""
    if u.scheme == SCHEME:
        vehicle, item_id = u.netloc, u.path.strip("/")
    elif u.scheme == "outbox":
        item_id = u.path
    elif u.scheme in ("http", "https") and u.path.endswith(".jpg"):
        parts = u.path[: -len(".jpg")].split("/")
        if len(parts) >= 2:
            vehicle, item_id = parts[-2], parts[-1]
    if not _NAME.match(item_id) or (vehicle is not None and not _NAME.match(vehicle)):
        return None
    return vehicle, item_id
