"""Benchmark of the companion's MAVLink link: parse and send costs, pose look-up cost, clock
mapping error, and recovery of packets from a garbled byte stream (vs plain pymavlink).

Run: .venv/bin/python bench/mavlink_link.py   (prints one JSON object as the last line)
"""

from __future__ import annotations

import json
import statistics
import time

import numpy as np

from companion.mavlink_link import BootClockMapper, MavlinkLink, mavlink2

REPEATS = 5


def _packer():
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)

    def pack(msg) -> bytes:
        buf = msg.pack(mav)
        mav.seq = (mav.seq + 1) % 256
        return buf

    return mav, pack


def telemetry_stream(n_s: int) -> bytes:
    """n_s seconds of PX4-like telemetry: 50 Hz attitude (euler + quaternion), 30 Hz position."""
    mav, pack = _packer()
    out = bytearray(pack(mav.heartbeat_encode(2, 12, 129, 4 << 16 | 4 << 24, 4)))
    for k in range(n_s * 50):
        ms = k * 20
        out += pack(mav.attitude_encode(ms, 0.01, 0.02, 0.3 + k * 1e-4, 0, 0, 0))
        out += pack(mav.attitude_quaternion_encode(ms, 1, 0, 0, 0, 0, 0, 0))
        if k % 5 in (0, 2, 4):
            out += pack(mav.local_position_ned_encode(ms, k * 0.01, 0, -10, 0.5, 0, 0))
    return bytes(out)


def bench_parse() -> dict:
    data = telemetry_stream(20)
    rates = []
    for _ in range(REPEATS):
        link = MavlinkLink.from_transport(lambda b: None, clock_ns=time.monotonic_ns)
        t0 = time.perf_counter()
        for i in range(0, len(data), 512):  # UDP-datagram-sized pieces
            link.feed(data[i:i + 512])
        dt = time.perf_counter() - t0
        rates.append(sum(link.received.values()) / dt)
    return {"parse_msgs_per_s_median": round(statistics.median(rates)),
            "telemetry_msgs_per_s_needed": 50 * 2 + 30}


def bench_send() -> dict:
    link = MavlinkLink.from_transport(lambda b: None, clock_ns=time.monotonic_ns)
    d = np.full(72, 2001, dtype=np.uint16)
    n = 2000
    sp, od = [], []
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        for _ in range(n):
            link.send_velocity_ned((1.0, 0.5, 0.0))
        sp.append((time.perf_counter() - t0) / n * 1e6)
        t0 = time.perf_counter()
        for _ in range(n):
            link.send_obstacle_distance(d, increment_deg=5, angle_offset_deg=-177.5,
                                        min_distance_cm=20, max_distance_cm=2000)
        od.append((time.perf_counter() - t0) / n * 1e6)
    return {"send_velocity_us_median": round(statistics.median(sp), 1),
            "send_obstacle_distance_us_median": round(statistics.median(od), 1)}


def bench_pose_at() -> dict:
    link = MavlinkLink.from_transport(lambda b: None, clock_ns=time.monotonic_ns)
    link.feed(telemetry_stream(10))
    span = link.pose_history.span_ns()
    ts = np.linspace(span[0], span[1], 5000).astype(np.int64)
    us = []
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        for t in ts:
            link.pose_at(int(t))
        us.append((time.perf_counter() - t0) / len(ts) * 1e6)
    return {"pose_at_us_median": round(statistics.median(us), 1)}


def bench_clock_mapping() -> dict:
    """Error of the mapped stamp against the true send time, with 1-20 ms jittered delay."""
    rng = np.random.default_rng(0)
    errs = []
    m = BootClockMapper()
    offset = 123_456_789_000
    for k in range(3000):  # 60 s at 50 Hz
        ap_ns = k * 20_000_000
        delay = 1_000_000 + int(rng.exponential(4e6))
        t = m.update(ap_ns, ap_ns + offset + delay)
        if k > 50:
            errs.append(abs(t - (ap_ns + offset)) / 1e6)
    return {"clock_map_err_ms_median": round(float(np.median(errs)), 3),
            "clock_map_err_ms_max": round(float(np.max(errs)), 3),
            "clock_map_min_delay_ms": 1.0}


def bench_garbled() -> dict:
    """Random 0-80 byte bursts between packets: how many tagged packets survive."""
    rng = np.random.default_rng(6)
    mav, pack = _packer()
    lost_link = lost_plain = total = 0
    for _ in range(200):
        link = MavlinkLink.from_transport(lambda b: None, clock_ns=lambda: 0)
        seqs: list[int] = []
        link.add_listener(
            lambda msg, s=seqs: s.append(msg.seq) if msg.get_type() == "MISSION_CURRENT" else None)
        s = bytearray()
        for k in range(20):
            s += rng.integers(0, 256, int(rng.integers(0, 80)), dtype=np.uint8).tobytes()
            s += pack(mav.heartbeat_encode(2, 12, 129, 0, 4))
            s += pack(mav.mission_current_encode(k))
        for _ in range(20):
            s += pack(mav.mission_current_encode(999))
        link.feed(bytes(s))
        plain = mavlink2.MAVLink(None)
        plain.robust_parsing = True
        got_plain = {m.seq for m in plain.parse_buffer(bytes(s)) or []
                     if m.get_type() == "MISSION_CURRENT" and m.seq < 999}
        total += 20
        lost_link += 20 - len({q for q in seqs if q < 999})
        lost_plain += 20 - len(got_plain)
    return {"garbled_packets": total, "garbled_lost_link": lost_link,
            "garbled_lost_plain_pymavlink": lost_plain}


def main() -> None:
    out = {}
    for fn in (bench_parse, bench_send, bench_pose_at, bench_clock_mapping, bench_garbled):
        out.update(fn())
    print(json.dumps(out))


if __name__ == "__main__":
    main()
