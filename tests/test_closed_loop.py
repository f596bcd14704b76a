"""The whole system on the simulator: the real-time threaded demo over UDP against the
simulated autopilot process, and the lockstep runner used by campaigns."""

import json

import pytest

from companion import sim_cli
from sitl.lockstep import LockstepOptions, run_encounter
from sitl.scenario import get_scenario


def _last_json(out: str) -> dict:
    return json.loads(out.strip().splitlines()[-1])


def test_sim_head_on_avoids_in_closed_loop(tmp_path, capsys):
    plot = tmp_path / "head-on.png"
    rc = sim_cli.main(["--scenario", "head-on", "--seed", "1", "--json", "--plot", str(plot)])
    assert rc == 0
    s = _last_json(capsys.readouterr().out)
    assert s["ended"] == "duration reached"
    assert not s["collided"]
    assert s["min_separation_m"] > s["safety_radius_m"]
    assert s["frames"] > 100 and s["detections"] > 0
    lat = s["latency_ms"]  # capture to MAVLink send, and each stage's own work
    assert 0 < lat["p50"] <= lat["p99"]
    assert {"camera", "perception", "tracker", "avoidance", "mavlink_out"} <= set(lat["stages"])
    # the companion took over and gave control back to the mission
    assert any("OFFBOARD" in e for e in s["events"])
    assert s["autopilot_truth"]["mission_finished"]
    assert abs(s["autopilot_truth"]["min_separation_m"] - s["min_separation_m"]) < 0.3
    assert plot.stat().st_size > 10_000


def test_lockstep_without_avoidance_really_collides():
    r = run_encounter(get_scenario("head-on", 1), seed=1,
                      opts=LockstepOptions(output="none", perception=False))
    assert r["collided"] and r["min_separation_m"] < 1.0
    assert r["mission_finished"] and not r["took_over"]


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_lockstep_velocity_mode_avoids_and_hands_back(flavour):
    r = run_encounter(get_scenario("head-on", 1), seed=1,
                      opts=LockstepOptions(output="velocity", flavour=flavour, camera_hz=10.0))
    assert not r["collided"]
    assert r["min_separation_m"] > 2.0
    assert r["took_over"] and r["handed_back"]
    assert r["mission_finished"]
    assert r["final_mode"] == ("AUTO.LOITER" if flavour == "px4" else "AUTO")
    # the intruder flew through the image and the noise model's depth showed it in most frames
    assert r["intruder_frames_in_view"][0] > 20 and r["intruder_depth_visible"][0] > 0.5
