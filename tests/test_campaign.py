"""Campaign: jobs, the envelope check, aggregation, and a tiny end-to-end run (perception off)."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from sitl import campaign
from sitl.encounters import EncounterSpec


def _record(mode: str, seed: int, sep: float, *, inside: bool = True, finished_t: float | None = 20.0,
            geometry: str = "head-on") -> dict:
    return {"mode": mode, "seed": seed, "geometry": geometry, "min_separation_m": sep,
            "collided": sep < 1.0, "in_envelope": inside, "mission_finished": finished_t is not None,
            "mission_finished_t_s": finished_t, "handed_back": True, "took_over": mode == "velocity",
            "closing_speed_m_s": 2.0, "path_deviation_m": 1.0, "wall_s": 3.0}


def test_parse_modes():
    assert campaign.parse_modes("all") == campaign.MODES
    assert campaign.parse_modes("none,velocity") == ("none", "velocity")
    with pytest.raises(argparse.ArgumentTypeError):
        campaign.parse_modes("velocity,warp")


def test_unknown_mode_is_a_clear_error(capsys):
    assert campaign.main(["--runs", "1", "--mode", "warp"]) == 2
    assert "unknown mode" in capsys.readouterr().err


def test_jobs_fly_every_encounter_in_every_mode():
    args = campaign.parse_args(["--runs", "3", "--seed", "4", "--mode", "none,velocity"])
    jobs = campaign.make_jobs(args)
    assert len(jobs) == 6
    assert {(j["seed"], j["mode"]) for j in jobs} == {(400_000 + i, m) for i in range(3)
                                                      for m in ("none", "velocity")}


def test_start_picks_a_later_part_of_the_same_campaign():
    whole = campaign.make_jobs(campaign.parse_args(["--runs", "4", "--seed", "2", "--mode", "none"]))
    part = campaign.make_jobs(campaign.parse_args(["--runs", "2", "--start", "2", "--seed", "2",
                                                   "--mode", "none"]))
    assert part == whole[2:]


def test_read_results_merges_parts_and_skips_bad_lines(tmp_path):
    a, b = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    a.write_text(json.dumps(_record("none", 1, 0.2)) + "\n" + "{not json\n")
    b.write_text(json.dumps(_record("none", 2, 0.3)) + "\n" + json.dumps(_record("none", 1, 0.4)) + "\n")
    rs = campaign.read_results([str(a), str(b)])
    assert sorted((r["seed"], r["min_separation_m"]) for r in rs) == [(1, 0.4), (2, 0.3)]


def test_aggregate_counts_in_and_out_of_envelope_and_delay():
    rs = [_record("none", 1, 0.2, finished_t=20.0), _record("none", 2, 0.3, finished_t=18.0),
          _record("velocity", 1, 2.5, finished_t=23.0),
          _record("velocity", 2, 0.5, inside=False, finished_t=19.0)]
    s = campaign.aggregate(rs)
    v = s["per_mode"]["velocity"]
    assert s["mode"] == "velocity" and s["runs"] == 2
    assert v["collisions"] == 1 and v["collisions_in_envelope"] == 0
    assert v["runs_outside_envelope"] == 1 and v["near_misses_in_envelope"] == 0
    assert v["mission_delay_s"]["median"] == pytest.approx(2.0)  # (3 + 1) / 2
    assert s["per_mode"]["none"]["collisions_in_envelope"] == 2


def test_collisions_are_split_by_whether_the_sensor_showed_the_intruder():
    seen, blind, half = (_record("velocity", k, 0.3) for k in (1, 2, 3))
    seen["intruder_depth_visible"] = [0.8]
    blind["intruder_depth_visible"] = [0.05]
    half["intruder_depth_visible"] = [0.9, 0.2]  # one of two intruders mostly unseen
    unknown = _record("velocity", 4, 0.3)  # an external SITL run: no visibility record
    never = _record("velocity", 5, 0.3)
    never["intruder_depth_visible"] = [None]  # never in view
    v = campaign.aggregate([seen, blind, half, unknown, never])["per_mode"]["velocity"]
    assert v["collisions_in_envelope"] == 5
    assert v["collisions_in_envelope_seen_by_sensor"] == 1
    assert v["collisions_in_envelope_not_seen_by_sensor"] == 2
    assert campaign.sensor_saw_intruders(unknown) is None and campaign.sensor_saw_intruders(never) is None


def test_false_tracks_and_track_holding_are_summarised():
    a, b, c = (_record("velocity", k, 3.0) for k in (1, 2, 3))
    a.update(max_false_tracks=1, intruder_track_held=[0.5, None])
    b.update(max_false_tracks=0, intruder_track_held=[1.0])
    v = campaign.aggregate([a, b, c])["per_mode"]["velocity"]  # c: a record without them
    assert v["runs_with_a_false_track"] == 1
    assert v["intruder_track_held"]["median"] == pytest.approx(0.75)


def test_track_holding_tells_a_false_track_from_a_held_intruder():
    from companion.types import Track
    from sitl.lockstep import TrackHolding

    def tr(p, confirmed=True):
        return Track(1, 0, np.array([*p, 0.0, 0.0, 0.0]), np.eye(6), confirmed=confirmed)

    h = TrackHolding(2)  # held within 3 m, or 20 % of the intruder's range
    host = np.array([0.0, 0.0, -5.0])
    intruders = np.array([[10.0, 0.0, -5.0], [0.0, 19.0, -5.0]])
    h.add([tr((10.5, 0.0, -5.0))], intruders, host, None)  # before the mission: not counted
    empty = {"0-5": [0, 0], "5-10": [0, 0], "10-15": [0, 0], "15-20": [0, 0]}
    assert h.summary() == {"intruder_track_held": [None, None], "track_held_by_range_m": empty,
                           "max_false_tracks": 0, "false_track_share": None,
                           "confirmed_track_updates": 0, "false_confirmed_track_updates": 0,
                           "confirmed_tracks_by_range_m": {**empty, ">=20": [0, 0]}}
    h.add([tr((10.5, 0.0, -5.0)), tr((10.0, 1.0, -5.0))], intruders, host, [True, True])  # twice on one
    h.add([tr((30.0, 0.0, -5.0)), tr((0.0, 22.5, -5.0)), tr((0.0, 19.0, -5.0), confirmed=False)],
          intruders, host, [True, True])  # 3.5 m off at 19 m: held; 20 m off: false
    assert h.summary() == {"intruder_track_held": [0.5, 0.5],
                           "track_held_by_range_m": {**empty, "10-15": [1, 2], "15-20": [1, 2]},
                           "max_false_tracks": 1, "false_track_share": 0.5,
                           "confirmed_track_updates": 4, "false_confirmed_track_updates": 1,
                           # by the track's own distance: 10.5, 10.05; 30.0 (the false one), 22.5
                           "confirmed_tracks_by_range_m": {**empty, "10-15": [0, 2], ">=20": [1, 2]}}


def test_tracked_recall_and_precision_pool_the_runs_frames():
    a, b, c = (_record("velocity", k, 3.0) for k in (1, 2, 3))
    a.update(track_held_by_range_m={"0-5": [3, 4], "5-10": [0, 0]}, confirmed_track_updates=10,
             false_confirmed_track_updates=1, confirmed_tracks_by_range_m={"0-5": [0, 8], ">=20": [1, 2]})
    b.update(track_held_by_range_m={"0-5": [1, 4], "5-10": [0, 0]}, confirmed_track_updates=10,
             false_confirmed_track_updates=3, confirmed_tracks_by_range_m={"0-5": [0, 4], ">=20": [3, 6]})
    v = campaign.aggregate([a, b, c])["per_mode"]["velocity"]  # c: a record without them
    assert v["tracked_recall_by_range_m"] == {"0-5": 0.5, "5-10": None}
    assert v["tracked_frames_by_range_m"] == {"0-5": 8, "5-10": 0}
    assert v["tracked_precision"] == pytest.approx(0.8)
    assert v["tracked_precision_by_range_m"] == {"0-5": 1.0, ">=20": 0.5}
    assert campaign.aggregate([c])["tracked_precision"] is None


def test_slow_head_on_is_inside_and_fast_crossing_is_outside():
    slow = campaign.envelope_check(EncounterSpec("head-on", 3, 1.0, (1.0,)))
    assert slow["in_envelope"]
    fast = campaign.envelope_check(EncounterSpec("crossing", 3, 0.3, (3.0,)))
    assert not fast["in_envelope"]
    assert fast["envelope_reason"]


def test_envelope_needs_the_intruder_inside_the_image_not_on_its_edge():
    """Seen only at the very edge of the field of view (where the detector cannot box it whole)
    does not count as seen."""
    spec = EncounterSpec("head-on", 3, 1.0, (1.0,))
    full = campaign.envelope_check(spec, fov_margin_deg=0.0)
    assert full["in_envelope"]
    blind = campaign.envelope_check(spec, fov_margin_deg=44.0)
    assert not blind["in_envelope"] and blind["envelope_reason"] == "not seen"


def test_two_run_campaign_without_perception(tmp_path, capsys):
    out = tmp_path / "runs.jsonl"
    rc = campaign.main(["--runs", "2", "--seed", "1", "--mode", "none", "--json",
                        "--results", str(out)])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in ("runs", "collisions", "collisions_in_envelope", "near_misses_in_envelope",
                "runs_outside_envelope", "min_separation_m", "per_geometry"):
        assert key in summary
    assert summary["runs"] == 2
    records = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(records) == 2 and all(r["mission_finished"] for r in records)
    # without avoidance the generated encounters are real threats
    assert all(r["min_separation_m"] < 1.0 for r in records)
    assert all(r["first_confirmed"] == [None] for r in records)  # perception was off
    assert all(r["intruder_depth_visible"] == [None] and r["intruder_frames_in_view"] == [0]
               for r in records)  # no frames captured, so none judged
    # the same summary again from the records alone
    assert campaign.main(["--summarize", str(out), "--json"]) == 0
    again = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert again == summary
