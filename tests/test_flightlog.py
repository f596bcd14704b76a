"""Flight log: round trips, rotation, damaged files, the .tlog layout, Foxglove-readable MCAP."""

from __future__ import annotations

import json
import os
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from mcap.reader import make_reader

from companion.flightlog import (
    ActRecord,
    DecisionRecord,
    DetectionsRecord,
    FlightLogReader,
    FlightLogWriter,
    MavlinkFramer,
    TargetsRecord,
    TracksRecord,
    VehicleRecord,
    decode_depth_png,
    encode_depth_png,
)
from companion.frames import R_from_euler
from companion.handover import SendVelocity, SetMode, StatusText
from companion.types import (
    DepthFrame,
    Detection,
    Pose,
    Target,
    Track,
    VehicleState,
    VelocityCommand,
    camera_preset,
)

MS = 1_000_000
CAM = camera_preset("zed-vga").scaled(168, 94)


def _frame(rng: np.random.Generator, t_ns: int, seq: int) -> DepthFrame:
    depth = rng.uniform(0.5, 24.0, (CAM.height, CAM.width)).astype(np.float32)
    depth[:10] = np.inf  # sky
    depth[10:12] = np.nan
    depth[12, :5] = 0.0
    pose = Pose(t_ns, rng.normal(size=3), R_from_euler(0.1, -0.2, 1.3))
    return DepthFrame(t_ns, depth, CAM.with_mount(R_from_euler(0.0, 0.1, 0.0) @ CAM.R_body_cam,
                                                  np.array([0.1, 0.0, -0.05])), pose, seq)


def _vehicle(t_ns: int) -> VehicleState:
    return VehicleState(t_ns, np.array([1.0, 2.0, -6.0]), np.array([2.0, 0.1, 0.0]),
                        R_from_euler(0.0, 0.0, 0.3), armed=True, landed=False, mode="AUTO.MISSION",
                        autopilot="px4")


def _track(t_ns: int, rng: np.random.Generator) -> Track:
    A = rng.normal(size=(6, 6))
    return Track(7, t_ns, rng.normal(size=6), A @ A.T, confirmed=True, hits=5, misses=1)


def _write_all(path, rng, n=5, **kw) -> dict:
    """One of everything per step; returns what was written, by topic."""
    written: dict[str, list] = {k: [] for k in ("frames", "dets", "targets", "tracks", "decisions",
                                                 "acts", "vehicles")}
    with FlightLogWriter(path, session={"detector": "classical", "mission_ned_m": [[60.0, 0.0, -6.0]]},
                         **kw) as w:
        for i in range(n):
            t = 1_000 * MS + i * 67 * MS
            f = _frame(rng, t, i)
            det = Detection((3, 4, 20, 15), 0.875, "drone")
            tgt = Target(t, rng.normal(size=3), np.eye(3) * 0.1, det, rng.normal(size=3), np.eye(3) * 0.2)
            tr = _track(t, rng)
            v = _vehicle(t + 5 * MS)
            cmd = VelocityCommand(t + 5 * MS, np.array([1.0, -1.5, 0.0]) if i % 2 else None, bool(i % 2),
                                  "avoid: right" if i % 2 else "clear",
                                  2.5 if i % 2 else float("inf"), float("inf"))
            actions = [SendVelocity(np.array([1.0, -1.5, 0.0])), SetMode("OFFBOARD"),
                       StatusText("avoidance: taking over", 4)][: i % 4]
            w.write_frame(f)
            w.write_detections(t, i, [det])
            w.write_targets(t, i, [tgt])
            w.write_tracks(t, [tr])
            w.write_decision(t + 5 * MS, cmd, t_capture_ns=t, vehicle=v)
            w.write_act(t + 6 * MS, v, actions, command=cmd)
            written["frames"].append(f)
            written["dets"].append(det)
            written["targets"].append(tgt)
            written["tracks"].append(tr)
            written["decisions"].append(cmd)
            written["acts"].append(actions)
            written["vehicles"].append(v)
    return written


def _eq_arrays(a, b) -> None:
    if a is None:
        assert b is None
    else:
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_round_trip_every_record(tmp_path):
    written = _write_all(tmp_path / "log", np.random.default_rng(0))
    reader = FlightLogReader(tmp_path / "log")
    by_topic: dict[str, list] = {}
    for m in reader:
        by_topic.setdefault(m.topic, []).append(m.value)
    assert reader.skipped == []
    assert reader.session == {"detector": "classical", "mission_ned_m": [[60.0, 0.0, -6.0]]}

    frames = by_topic["/camera/depth"]
    assert len(frames) == 5
    for got, want in zip(frames, written["frames"], strict=True):
        assert got.t_ns == want.t_ns and got.seq == want.seq
        assert got.depth_m.dtype == np.float32 and got.depth_m.shape == want.depth_m.shape
        valid = np.isfinite(want.depth_m) & (want.depth_m > 0)
        err_m = np.abs(got.depth_m[valid].astype(float) - want.depth_m[valid])
        assert np.all(err_m <= 0.0005 + 1e-5)  # rounding to mm, plus float32's own
        assert np.all(got.depth_m[~valid] == 0.0)
        assert got.camera.to_json_dict() == want.camera.to_json_dict()
        _eq_arrays(got.camera.R_body_cam, want.camera.R_body_cam)
        _eq_arrays(got.camera.t_body_cam_m, want.camera.t_body_cam_m)
        assert got.pose.t_ns == want.pose.t_ns
        _eq_arrays(got.pose.p_ned_m, want.pose.p_ned_m)
        _eq_arrays(got.pose.R_ned_body, want.pose.R_ned_body)

    for rec, det in zip(by_topic["/detections"], written["dets"], strict=True):
        assert isinstance(rec, DetectionsRecord) and rec.detections == (det,)
    for rec, tgt in zip(by_topic["/targets"], written["targets"], strict=True):
        assert isinstance(rec, TargetsRecord)
        (got,) = rec.targets
        assert got.detection == tgt.detection and got.t_ns == tgt.t_ns
        for name in ("p_cam_m", "cov_cam_m2", "p_ned_m", "cov_ned_m2"):
            _eq_arrays(getattr(got, name), getattr(tgt, name))
    for rec, tr in zip(by_topic["/tracks"], written["tracks"], strict=True):
        assert isinstance(rec, TracksRecord)
        (got,) = rec.tracks
        assert (got.track_id, got.t_ns, got.confirmed, got.hits, got.misses) == \
            (tr.track_id, tr.t_ns, tr.confirmed, tr.hits, tr.misses)
        _eq_arrays(got.x_ned, tr.x_ned)
        _eq_arrays(got.P_ned, tr.P_ned)
    vehicles = {r.vehicle_id: r.vehicle for r in by_topic["/vehicle"]}
    assert all(isinstance(r, VehicleRecord) for r in by_topic["/vehicle"])
    assert len(vehicles) == 5  # decision and output step share one recorded state
    for rec, cmd, v in zip(by_topic["/decision"], written["decisions"], written["vehicles"], strict=True):
        assert isinstance(rec, DecisionRecord)
        got = rec.command
        assert (got.t_ns, got.threat, got.reason, got.min_separation_m, got.time_to_cpa_s) == \
            (cmd.t_ns, cmd.threat, cmd.reason, cmd.min_separation_m, cmd.time_to_cpa_s)
        _eq_arrays(got.v_ned_m_s, cmd.v_ned_m_s)
        gv = vehicles[rec.vehicle_id]
        assert (gv.t_ns, gv.armed, gv.landed, gv.mode, gv.autopilot) == \
            (v.t_ns, v.armed, v.landed, v.mode, v.autopilot)
        for name in ("p_ned_m", "v_ned_m_s", "R_ned_body"):
            _eq_arrays(getattr(gv, name), getattr(v, name))
    for rec, actions, cmd in zip(by_topic["/act"], written["acts"], written["decisions"], strict=True):
        assert isinstance(rec, ActRecord) and rec.command_t_ns == cmd.t_ns
        assert [type(a) for a in rec.actions] == [type(a) for a in actions]
        for got, want in zip(rec.actions, actions, strict=True):
            if isinstance(want, SendVelocity):
                _eq_arrays(got.v_ned_m_s, want.v_ned_m_s)
            else:
                assert got == want


def test_messages_come_in_time_order_and_topics_filter(tmp_path):
    _write_all(tmp_path / "log", np.random.default_rng(1), n=4)
    reader = FlightLogReader(tmp_path / "log")
    times = [m.t_ns for m in reader.messages()]
    assert times == sorted(times)
    only = list(reader.messages(["/tracks", "/decision"]))
    assert {m.topic for m in only} == {"/tracks", "/decision"} and len(only) == 8


def test_late_messages_are_reordered_within_the_window(tmp_path):
    # the tracker writes a frame's tracks after decisions made later on the clock
    with FlightLogWriter(tmp_path / "log") as w:
        w.write_decision(300 * MS, VelocityCommand(300 * MS, None, False))
        w.write_tracks(100 * MS, [])
        w.write_decision(350 * MS, VelocityCommand(350 * MS, None, False))
    got = [(m.topic, m.t_ns) for m in FlightLogReader(tmp_path / "log").messages(["/tracks", "/decision"])]
    assert got == [("/tracks", 100 * MS), ("/decision", 300 * MS), ("/decision", 350 * MS)]


def test_rotation_gives_several_files_read_in_order(tmp_path):
    rng = np.random.default_rng(2)
    with FlightLogWriter(tmp_path / "log", rotate_s=0.5) as w:
        for i in range(40):  # 2 s at 20 Hz
            t = i * 50 * MS
            w.write_tracks(t, [_track(t, rng)])
            w.write_decision(t, VelocityCommand(t, None, False))
    reader = FlightLogReader(tmp_path / "log")
    assert len(reader.files) == 4
    assert [p.name for p in reader.files] == [f"flight-{i:04d}.mcap" for i in range(4)]
    msgs = list(reader.messages(["/tracks"]))
    assert [m.t_ns for m in msgs] == [i * 50 * MS for i in range(40)]
    assert reader.session == {}  # no session given: empty, in every file


def test_each_rotated_file_is_a_complete_mcap_foxglove_can_index(tmp_path):
    _write_all(tmp_path / "log", np.random.default_rng(3), n=3, rotate_s=0.1)
    files = sorted((tmp_path / "log").glob("*.mcap"))
    assert len(files) >= 2
    for path in files:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
        assert summary is not None and summary.statistics.message_count > 0
        names = {summary.schemas[c.schema_id].name: c.message_encoding for c in summary.channels.values()}
        assert set(names.values()) == {"json"}
        assert {"foxglove.CompressedImage", "foxglove.FrameTransform", "foxglove.SceneUpdate"} <= set(names)
    with open(files[0], "rb") as f:
        for schema, _channel, message in make_reader(f).iter_messages(topics=["/camera/depth"]):
            d = json.loads(message.data)
            assert d["format"] == "png" and d["frame_id"] == "camera"
            assert set(d["timestamp"]) == {"sec", "nsec"}
            assert json.loads(schema.data)["properties"]["data"]["contentEncoding"] == "base64"
            break
        else:
            pytest.fail("no depth message")


def _damage_log(tmp_path, chunk_bytes=2048):
    rng = np.random.default_rng(4)
    with FlightLogWriter(tmp_path / "log", chunk_bytes=chunk_bytes) as w:
        for i in range(60):
            t = i * 50 * MS
            w.write_tracks(t, [_track(t, rng)])
    full = [m.t_ns for m in FlightLogReader(tmp_path / "log").messages(["/tracks"])]
    (path,) = (tmp_path / "log").glob("*.mcap")
    return path, full


@pytest.mark.parametrize("keep", [0.5, 0.9, 20])
def test_truncated_file_is_read_up_to_the_damage(tmp_path, keep):
    path, full = _damage_log(tmp_path)
    size = path.stat().st_size
    cut = int(size * keep) if keep < 1 else keep
    with open(path, "r+b") as f:
        f.truncate(cut)
    reader = FlightLogReader(tmp_path / "log")
    got = [m.t_ns for m in reader.messages(["/tracks"])]
    assert got == full[: len(got)]  # a prefix: nothing invented, nothing out of order
    if keep == 0.9:
        assert len(got) > len(full) // 2
    assert len(reader.skipped) == 1 and "truncated" in reader.skipped[0]


def test_corrupted_chunk_stops_that_file_only(tmp_path):
    path, full = _damage_log(tmp_path)
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    data[mid:mid + 64] = bytes(64)  # zeros in a chunk: CRC or framing fails
    path.write_bytes(bytes(data))
    reader = FlightLogReader(tmp_path / "log")
    got = [m.t_ns for m in reader.messages(["/tracks"])]
    assert got == full[: len(got)] and len(got) < len(full)
    assert reader.skipped


def test_a_crashed_writer_leaves_a_readable_file(tmp_path):
    """No close(): the data flushed at chunk boundaries is on disk without the summary."""
    w = FlightLogWriter(tmp_path / "log", chunk_bytes=1024, flush_s=0.2)
    rng = np.random.default_rng(5)
    for i in range(30):
        w.write_tracks(i * 50 * MS, [_track(i * 50 * MS, rng)])
    assert w.flush()
    got = [m.t_ns for m in FlightLogReader(tmp_path / "log").messages(["/tracks"])]
    assert got == [i * 50 * MS for i in range(30)]
    w.close()


def test_bad_values_are_logged_not_raised(tmp_path, caplog):
    w = FlightLogWriter(tmp_path / "log")
    w.write_frame(DepthFrame(0, np.zeros((2, 3, 4), np.float32), CAM))  # not HxW
    w.write_tracks(MS, [_track(MS, np.random.default_rng(6))])
    w.close()
    assert w.stats()["errors"] == 1 and "could not write" in caplog.text
    w.write_tracks(2 * MS, [])  # after close: ignored
    msgs = list(FlightLogReader(tmp_path / "log"))
    assert [m.topic for m in msgs] == ["/tracks", "/tracks/scene"]


def test_refuses_a_directory_that_holds_a_log(tmp_path):
    FlightLogWriter(tmp_path / "log").close()
    with FlightLogWriter(tmp_path / "log2") as w:
        w.write_tracks(0, [])
    with pytest.raises(ValueError, match="already holds"):
        FlightLogWriter(tmp_path / "log2")
    with pytest.raises(FileNotFoundError):
        FlightLogReader(tmp_path / "nothing")


@settings(max_examples=40, deadline=None)
@given(arrays(np.float32, st.tuples(st.integers(1, 12), st.integers(1, 12)),
              elements=st.one_of(st.floats(-5, 80, width=32), st.just(np.inf), st.just(np.nan))))
def test_depth_png_within_half_a_millimetre(depth):
    got = decode_depth_png(encode_depth_png(depth))
    d = depth.astype(np.float64)
    with np.errstate(invalid="ignore"):
        kept = np.isfinite(d) & (d > 0) & (np.rint(d * 1000) <= 65535)
    assert np.all(np.abs(got[kept] - d[kept]) <= 0.0005 + 1e-5)  # + float32 rounding
    assert np.all(got[~kept] == 0.0)
    # already at millimetres: a second round trip changes nothing
    np.testing.assert_array_equal(decode_depth_png(encode_depth_png(got)), got)


# --- .tlog ------------------------------------------------------------------------------------
def _packets() -> list[bytes]:
    os.environ["MAVLINK20"] = "1"
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    msgs = [mav.heartbeat_encode(2, 12, 0, 0, 4), mav.attitude_encode(1000, 0.1, -0.2, 0.3, 0, 0, 0),
            mav.statustext_encode(4, b"avoidance: taking over"),
            mav.local_position_ned_encode(1200, 1.0, 2.0, -6.0, 0.5, 0.0, 0.0)]
    return [m.pack(mav) for m in msgs]


def test_tlog_is_read_back_by_pymavlink(tmp_path):
    from pymavlink import mavutil

    packets = _packets()
    stream = b"".join(packets)
    t0 = 1_700_000_000 * 1_000_000_000  # Unix time in ns, as the tlog wants
    with FlightLogWriter(tmp_path / "log") as w:
        # received bytes arrive in arbitrary pieces with line noise between them
        w.raw_tap("rx", t0, b"\x00\x13" + stream[:7])
        w.raw_tap("rx", t0 + 10 * MS, stream[7:40])
        w.raw_tap("rx", t0 + 20 * MS, stream[40:])
        w.raw_tap("tx", t0 + 30 * MS, packets[0])
    tlog = tmp_path / "log" / "mavlink.tlog"
    raw = tlog.read_bytes()
    first_us = struct.unpack(">Q", raw[:8])[0]
    assert raw[8:8 + len(packets[0])] == packets[0]  # 8-byte big-endian µs + the raw packet
    assert first_us == (t0 + 10 * MS) // 1000  # the first packet completes with the 2nd piece
    conn = mavutil.mavlink_connection(str(tlog))
    got = []
    while (m := conn.recv_match()) is not None:
        got.append((m.get_type(), round(m._timestamp, 3)))
    t_s = t0 / 1e9
    assert [g[0] for g in got] == ["HEARTBEAT", "ATTITUDE", "STATUSTEXT", "LOCAL_POSITION_NED", "HEARTBEAT"]
    assert got[-1][1] == round(t_s + 0.03, 3) and got[-2][1] == round(t_s + 0.02, 3)


@settings(max_examples=30, deadline=None)
@given(st.lists(st.integers(0, 200), min_size=0, max_size=6), st.binary(max_size=5))
def test_framer_finds_the_same_packets_however_the_bytes_are_split(cuts, noise):
    packets = _packets()
    stream = noise.replace(b"\xfd", b"").replace(b"\xfe", b"") + b"".join(packets)
    framer = MavlinkFramer()
    out = []
    prev = 0
    for c in sorted(set(cuts)) + [len(stream)]:
        c = min(c, len(stream))
        out += framer.feed(stream[prev:c])
        prev = max(prev, c)
    assert out == packets


def test_framer_skips_a_corrupted_packet(tmp_path):
    packets = _packets()
    bad = bytearray(packets[1])
    bad[12] ^= 0xFF  # payload byte: CRC fails
    framer = MavlinkFramer()
    assert framer.feed(packets[0] + bytes(bad) + packets[2]) == [packets[0], packets[2]]
    assert framer.dropped_bytes == len(bad)


def test_detections_keep_the_cues_the_detector_was_given(tmp_path):
    det = Detection((10, 20, 30, 40), 0.5)
    with FlightLogWriter(tmp_path / "log", session={}) as w:
        w.write_detections(1, 1, [det], cues=[(0, 1, 50, 60), (5, 5, 9, 9)])
        w.write_detections(2, 2, [det], cues=[])
        w.write_detections(3, 3, [det])  # a companion that does not cue (and older logs)
    recs = [m.value for m in FlightLogReader(tmp_path / "log").messages(["/detections"])]
    assert [r.cues for r in recs] == [((0, 1, 50, 60), (5, 5, 9, 9)), (), None]
    assert all(r.detections == (det,) for r in recs)
