"""Vehicle pose at an arbitrary time, interpolated from timestamped telemetry samples.

Telemetry arrives as separate streams at their own rates (ATTITUDE ≈ 10–50 Hz, GLOBAL_POSITION_INT
and LOCAL_POSITION_NED ≈ 3–30 Hz), never at a camera frame's time. :class:`PoseBuffer` keeps a
bounded ring of each stream and answers "where was the vehicle at t?" with linear interpolation of
position and spherical linear interpolation (slerp) of attitude. Nearest-sample lookup would be off
by up to 0.5 m at 10 Hz and 10 m/s, or 3° at 60°/s yaw; interpolation brings that to millimetres.

All times are seconds on one clock chosen by the caller (``edge.tlog`` uses seconds since the log
starts; the daemon uses its monotonic clock after mapping the autopilot's boot time onto it).
The buffer is thread-safe: one telemetry thread adds samples while the pipeline queries.
"""

from __future__ import annotations

import bisect
import math
import threading
from dataclasses import dataclass, field

import numpy as np
from pymavlink.quaternion import QuaternionBase  # numpy only: does not load a MAVLink dialect

__all__ = [
    "Pose",
    "PoseBuffer",
    "quat_from_euler",
    "euler_from_quat",
    "quat_slerp",
    "quat_angle",
    "geo_to_ned",
]

_EARTH_RADIUS_M = 6_378_137.0


def quat_from_euler(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """(w, x, y, z) from MAVLink ATTITUDE angles (aeronautical frame, ZYX intrinsic, radians),
    by pymavlink's own conversion (the one MAVLink tools use)."""
    return np.asarray(QuaternionBase([roll, pitch, yaw]).q, dtype=float)


def euler_from_quat(q: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in radians from (w, x, y, z); inverse of :func:`quat_from_euler`."""
    w, x, y, z = (float(v) for v in q)
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def quat_slerp(q0: np.ndarray, q1: np.ndarray, u: float) -> np.ndarray:
    """Shortest-path slerp between unit quaternions, u in [0, 1]."""
    q0 = np.asarray(q0, dtype=float)
    q1 = np.asarray(q1, dtype=float)
    dot = float(np.dot(q0, q1))
    if dot < 0.0:  # q and -q are the same rotation; take the short way round
        q1 = -q1
        dot = -dot
    if dot > 0.9995:  # nearly parallel: lerp is exact enough and avoids dividing by sin(~0)
        q = q0 + u * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = math.acos(dot)
    s = math.sin(theta)
    return (math.sin((1 - u) * theta) / s) * q0 + (math.sin(u * theta) / s) * q1


def quat_angle(q0: np.ndarray, q1: np.ndarray) -> float:
    """Rotation angle in radians between two attitudes."""
    dot = abs(float(np.dot(q0, q1)))
    return 2.0 * math.acos(min(1.0, dot))


def geo_to_ned(lat: float, lon: float, alt: float, origin: tuple[float, float, float]) -> np.ndarray:
    """Local north-east-down metres of (lat°, lon°, alt m) about ``origin``.

    Equirectangular approximation: error well under 1 % within a few km, which is all a keyframe
    trigger needs (it compares displacements of metres).
    """
    lat0, lon0, alt0 = origin
    north = math.radians(lat - lat0) * _EARTH_RADIUS_M
    east = math.radians(lon - lon0) * _EARTH_RADIUS_M * math.cos(math.radians(lat0))
    return np.array([north, east, -(alt - alt0)])


@dataclass
class Pose:
    """The vehicle's state at time ``t`` (any field may be unknown).

    ``ned`` is local north-east-down metres: from LOCAL_POSITION_NED when that stream exists, else
    derived from GLOBAL_POSITION_INT about the first fix (``ned_source`` says which).
    ``extrapolated`` is True when ``t`` lies outside a stream's samples, or between two samples
    further apart than the buffer's ``max_gap_s``: the value is then the nearest sample, not an
    interpolation, and should not be trusted for geotagging.
    """

    t: float
    q: np.ndarray | None = None  # (w, x, y, z), body to NED
    ned: np.ndarray | None = None
    ned_source: str | None = None  # "local_position_ned" | "global_position_int"
    lat: float | None = None
    lon: float | None = None
    alt: float | None = None  # metres above mean sea level
    relative_alt: float | None = None  # metres above home
    extrapolated: bool = False
    max_age_s: float = 0.0  # distance in time to the nearest sample used, over all streams

    def to_dict(self) -> dict:
        d: dict = {"t": round(self.t, 6), "extrapolated": self.extrapolated, "max_age_s": round(self.max_age_s, 4)}
        if self.q is not None:
            d["q"] = [round(float(v), 6) for v in self.q]
            d["rpy_deg"] = [round(math.degrees(a), 3) for a in euler_from_quat(self.q)]
        if self.ned is not None:
            d["ned"] = [round(float(v), 4) for v in self.ned]
            d["ned_source"] = self.ned_source
        if self.lat is not None:
            d.update(lat=round(self.lat, 8), lon=round(self.lon, 8), alt=round(self.alt, 3))
            if self.relative_alt is not None:
                d["relative_alt"] = round(self.relative_alt, 3)
        return d


@dataclass
class _Stream:
    maxlen: int | None
    times: list = field(default_factory=list)
    values: list = field(default_factory=list)

    def add(self, t: float, value) -> None:
        if self.times and t < self.times[-1]:
            # Out-of-order sample (link reordering): insert in place; a ring of a few seconds is small.
            i = bisect.bisect_right(self.times, t)
            self.times.insert(i, t)
            self.values.insert(i, value)
        else:
            self.times.append(t)
            self.values.append(value)
        if self.maxlen is not None and len(self.times) > self.maxlen:
            drop = len(self.times) - self.maxlen
            del self.times[:drop]
            del self.values[:drop]

    def bracket(self, t: float):
        """(i0, i1, u, age): samples around t and the interpolation weight; None when empty."""
        n = len(self.times)
        if n == 0:
            return None
        i = bisect.bisect_left(self.times, t)
        if i == 0:
            return 0, 0, 0.0, self.times[0] - t
        if i == n:
            return n - 1, n - 1, 0.0, t - self.times[-1]
        t0, t1 = self.times[i - 1], self.times[i]
        u = 0.0 if t1 == t0 else (t - t0) / (t1 - t0)
        return i - 1, i, u, min(t - t0, t1 - t)


class PoseBuffer:
    """Bounded, thread-safe ring of attitude / position samples with interpolation at a query time.

    ``maxlen`` bounds each stream (default 4096 samples: ≈ 80 s of 50 Hz attitude, far more than a
    live daemon needs; pass ``None`` for a whole recorded log). ``max_gap_s`` is the largest gap
    between two samples that is still interpolated.
    """

    def __init__(self, maxlen: int | None = 4096, max_gap_s: float = 1.0):
        self.max_gap_s = float(max_gap_s)
        self._lock = threading.Lock()
        self._att = _Stream(maxlen)
        self._ned = _Stream(maxlen)
        self._geo = _Stream(maxlen)
        self._geo_origin: tuple[float, float, float] | None = None

    # -- adding samples ------------------------------------------------------------------------
    def add_attitude(self, t: float, roll: float, pitch: float, yaw: float) -> None:
        self.add_quaternion(t, quat_from_euler(roll, pitch, yaw))

    def add_quaternion(self, t: float, q) -> None:
        q = np.asarray(q, dtype=float)
        norm = float(np.linalg.norm(q))
        if not math.isfinite(norm) or norm < 1e-6:
            return  # a zero or NaN quaternion is "no attitude", not a rotation
        with self._lock:
            self._att.add(float(t), q / norm)

    def add_local_ned(self, t: float, x: float, y: float, z: float) -> None:
        v = np.array([x, y, z], dtype=float)
        if not np.all(np.isfinite(v)):
            return
        with self._lock:
            self._ned.add(float(t), v)

    def add_global(self, t: float, lat: float, lon: float, alt: float, relative_alt: float | None = None) -> None:
        """lat/lon in degrees, alt (MSL) and relative_alt in metres. (0, 0) is "no fix" and ignored."""
        if not (math.isfinite(lat) and math.isfinite(lon) and math.isfinite(alt)):
            return
        if lat == 0.0 and lon == 0.0:
            return
        rel = float("nan") if relative_alt is None else float(relative_alt)
        with self._lock:
            if self._geo_origin is None:
                # Height for the local frame: relative_alt (above home) where given, since MSL
                # altitude before a good fix can be off by hundreds of metres (seen in real logs).
                self._geo_origin = (lat, lon, alt if math.isnan(rel) else rel)
            self._geo.add(float(t), (float(lat), float(lon), float(alt), rel))

    # -- querying ------------------------------------------------------------------------------
    def __len__(self) -> int:
        with self._lock:
            return len(self._att.times) + len(self._ned.times) + len(self._geo.times)

    def time_range(self) -> tuple[float, float] | None:
        """Earliest and latest sample time over all streams, None when empty."""
        with self._lock:
            starts = [s.times[0] for s in (self._att, self._ned, self._geo) if s.times]
            ends = [s.times[-1] for s in (self._att, self._ned, self._geo) if s.times]
        return (min(starts), max(ends)) if starts else None

    def at(self, t: float) -> Pose | None:
        """The interpolated pose at ``t``; None when no stream has any sample."""
        with self._lock:
            pose = Pose(t=float(t))
            used: list[tuple[bool, float]] = []  # (extrapolated, age) of each stream that answered

            def weigh(stream):
                b = stream.bracket(t)
                if b is None:
                    return None
                i0, i1, u, age = b
                gap = stream.times[i1] - stream.times[i0]
                extrapolated = i0 == i1 or gap > self.max_gap_s
                if i0 != i1 and gap > self.max_gap_s:
                    # A hole in the stream: use the nearer side rather than invent motion across it.
                    i0 = i1 = i0 if u < 0.5 else i1
                    u = 0.0
                return i0, i1, u, extrapolated, age

            att = weigh(self._att)
            if att is not None:
                i0, i1, u, ex, age = att
                pose.q = quat_slerp(self._att.values[i0], self._att.values[i1], u)
                used.append((ex, age))
            local = weigh(self._ned)
            geo = weigh(self._geo)
            if geo is not None:
                i0, i1, u, ex, age = geo
                g0 = np.array(self._geo.values[i0])
                g1 = np.array(self._geo.values[i1])
                g = g0 + u * (g1 - g0)
                pose.lat, pose.lon, pose.alt = float(g[0]), float(g[1]), float(g[2])
                pose.relative_alt = None if math.isnan(g[3]) else float(g[3])
                used.append((ex, age))
            # LOCAL_POSITION_NED is the autopilot's own local frame: prefer it where it covers t.
            # It often starts later than the GPS fix (EKF origin), so fall back to the fix there.
            if local is not None and (not local[3] or geo is None):
                i0, i1, u, ex, age = local
                v0, v1 = self._ned.values[i0], self._ned.values[i1]
                pose.ned = v0 + u * (v1 - v0)
                pose.ned_source = "local_position_ned"
                used.append((ex, age))
            elif geo is not None:
                height = pose.alt if pose.relative_alt is None else pose.relative_alt
                pose.ned = geo_to_ned(pose.lat, pose.lon, height, self._geo_origin)
                pose.ned_source = "global_position_int"
            if not used:
                return None
            pose.extrapolated = any(ex for ex, _ in used)
            pose.max_age_s = max(age for _, age in used)
            return pose
