"""MAVLink for the edge daemon: link (reader thread), telemetry (rates, TIMESYNC, pose samples,
loss), and the camera component (HEARTBEAT as MAV_TYPE_CAMERA, CAMERA_IMAGE_CAPTURED) with its
capture log on disk.

Importing this package selects MAVLink 2 (``MAVLINK20=1``) before pymavlink builds its dialect.
"""

from .link import LinkStats, MavlinkError, MavlinkLink, mavlink, parse_connection  # noqa: F401  (sets MAVLINK20 first)
from .timesync import TimesyncFilter
from .telemetry import DEFAULT_RATES_HZ, Telemetry
from .capture_log import CaptureLog, CaptureLogError
from .camera_component import CameraComponent, Capture

__all__ = ["MavlinkLink", "MavlinkError", "LinkStats", "parse_connection", "mavlink", "TimesyncFilter",
           "Telemetry", "DEFAULT_RATES_HZ", "CameraComponent", "Capture", "CaptureLog", "CaptureLogError"]
