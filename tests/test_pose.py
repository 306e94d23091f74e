"""edge.pose (interpolation at a query time) and edge.tlog (poses from recorded MAVLink logs)."""

from __future__ import annotations

import math
import random
import threading

import numpy as np
import pytest

from edge.pose import PoseBuffer, euler_from_quat, quat_angle, quat_from_euler, quat_slerp
from edge.tlog import TlogError, read_tlog
from helpers import need_file, synthetic_flight, write_tlog



def test_euler_quaternion_round_trip_and_angle():
    for rpy in [(0.1, -0.2, 0.3), (0.0, 0.0, math.pi - 0.01), (-1.0, 0.5, -2.0)]:
        q = quat_from_euler(*rpy)
        assert abs(np.linalg.norm(q) - 1) < 1e-12
        np.testing.assert_allclose(euler_from_quat(q), rpy, atol=1e-9)
    assert quat_angle(quat_from_euler(0, 0, 0), quat_from_euler(0, 0, 0.5)) == pytest.approx(0.5)


def test_slerp_takes_the_short_way_across_the_yaw_wrap():
    q0 = quat_from_euler(0, 0, math.radians(170))
    q1 = quat_from_euler(0, 0, math.radians(-170))
    mid = quat_slerp(q0, q1, 0.5)
    assert abs(abs(math.degrees(euler_from_quat(mid)[2])) - 180) < 1e-6  # not 0°


def test_interpolates_position_and_attitude_between_samples():
    buf = PoseBuffer()
    buf.add_attitude(10.0, 0.0, 0.0, 0.0)
    buf.add_attitude(10.2, 0.0, 0.0, math.radians(60))
    buf.add_local_ned(10.0, 0.0, 0.0, -5.0)
    buf.add_local_ned(11.0, 10.0, 2.0, -6.0)
    p = buf.at(10.05)
    assert math.degrees(euler_from_quat(p.q)[2]) == pytest.approx(15.0, abs=1e-6)
    np.testing.assert_allclose(p.ned, [0.5, 0.1, -5.05])
    assert p.ned_source == "local_position_ned"
    assert not p.extrapolated
    assert p.max_age_s == pytest.approx(0.05)


def test_outside_the_samples_and_across_holes_is_flagged_not_invented():
    buf = PoseBuffer(max_gap_s=1.0)
    buf.add_local_ned(0.0, 0.0, 0.0, 0.0)
    buf.add_local_ned(0.5, 1.0, 0.0, 0.0)
    buf.add_local_ned(5.0, 9.0, 0.0, 0.0)  # 4.5 s telemetry hole before this one
    assert buf.at(-1.0).extrapolated and buf.at(-1.0).ned[0] == 0.0
    inside = buf.at(0.25)
    assert not inside.extrapolated and inside.ned[0] == pytest.approx(0.5)
    hole = buf.at(1.0)
    assert hole.extrapolated and hole.ned[0] == 1.0  # nearer side, no made-up motion
    assert buf.at(7.0).extrapolated and buf.at(7.0).max_age_s == pytest.approx(2.0)
    assert PoseBuffer().at(0.0) is None


def test_global_position_gives_local_metres_and_no_fix_is_ignored():
    buf = PoseBuffer()
    buf.add_global(0.0, 0.0, 0.0, 0.0)  # (0, 0) = no fix yet
    buf.add_global(1.0, 47.0, 8.0, 500.0, relative_alt=10.0)
    buf.add_global(2.0, 47.0 + 1e-4, 8.0, 500.0, relative_alt=12.0)
    p = buf.at(2.0)
    assert p.ned_source == "global_position_int"
    assert p.ned[0] == pytest.approx(11.13, abs=0.02)  # 1e-4° latitude ≈ 11.1 m north
    assert p.ned[2] == pytest.approx(-2.0)  # 2 m up (relative altitude)
    assert buf.at(0.0).lat == 47.0  # the no-fix sample never entered


def test_ring_is_bounded_and_thread_safe():
    buf = PoseBuffer(maxlen=100)

    def writer(offset):
        for i in range(500):
            buf.add_attitude(offset + i * 0.01, 0.0, 0.0, 0.001 * i)

    threads = [threading.Thread(target=writer, args=(k * 100.0,)) for k in range(3)]
    for th in threads:
        th.start()
    for _ in range(200):
        buf.at(1.0)
    for th in threads:
        th.join()
    assert len(buf) == 100
    t0, t1 = buf.time_range()
    assert t1 == pytest.approx(204.99) and t0 > 200


def test_tlog_places_poses_on_the_autopilot_clock(tmp_path):
    path = tmp_path / "flight.tlog"
    write_tlog(path, synthetic_flight())
    log = read_tlog(path)
    assert log.counts["ATTITUDE"] == 300 and log.counts["LOCAL_POSITION_NED"] == 300
    assert log.sessions == 2
    # The least-delayed packet sets the offset (0.05 s here, up to the 0.35 s jitter): times are
    # within that of the truth, far better than the 50–400 ms spread of receive times.
    for t_true in (3.33, 12.71, 25.05):
        p = log.at(t_true)
        t_est = p.ned[0] / 2.0
        assert abs(t_est - t_true) < 0.06, (t_true, t_est)
        yaw_err = (euler_from_quat(p.q)[2] - 0.5 * t_est + math.pi) % (2 * math.pi) - math.pi
        assert abs(yaw_err) < 1e-6  # attitude interpolated consistently with position
    # --time-offset: the video started 10 s into the log.
    assert log.at(1.0, time_offset=10.0).ned[0] == pytest.approx(log.at(11.0).ned[0])


def test_tlog_survives_garbage_bytes_and_rejects_garbage_files(tmp_path):
    path = tmp_path / "noisy.tlog"
    write_tlog(path, synthetic_flight(), garbage_every=7)
    log = read_tlog(path)
    assert log.counts["ATTITUDE"] > 250  # a few packets next to garbage may be lost, never the run
    junk = tmp_path / "junk.tlog"
    junk.write_bytes(random.Random(5).randbytes(50_000))  # fixed: a random valid packet is possible
    with pytest.raises(TlogError, match="no ATTITUDE"):
        read_tlog(junk)
    with pytest.raises(TlogError, match="not found"):
        read_tlog(tmp_path / "missing.tlog")


def test_real_flight_log(shared_data):
    log = read_tlog(need_file(shared_data / "mavlink_logs" / "dronekit_flight_replay_flight.tlog"))
    assert log.sessions == 2  # the autopilot rebooted once in this log
    assert log.counts["ATTITUDE"] == 2829 and log.counts["LOCAL_POSITION_NED"] == 1161
    assert 1000 < log.duration_s < 1400
    p = log.at(600.0)
    assert not p.extrapolated and p.ned_source == "local_position_ned"
    assert -35.37 < p.lat < -35.36 and 149.16 < p.lon < 149.17
