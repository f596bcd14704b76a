"""Flight-mode numbering of PX4 and ArduPilot (Copter): the one home of these tables.

Both report the mode in HEARTBEAT.custom_mode with MAV_MODE_FLAG_CUSTOM_MODE_ENABLED set in
base_mode, and both accept MAV_CMD_DO_SET_MODE (176) with param1 = that flag.
- PX4: custom_mode = main_mode << 16 | sub_mode << 24; DO_SET_MODE param2 = main, param3 = sub.
- ArduCopter: custom_mode = the mode number; DO_SET_MODE param2 = that number.
"""

from __future__ import annotations

from dataclasses import dataclass

MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12

PX4_MAIN = {"MANUAL": 1, "ALTCTL": 2, "POSCTL": 3, "AUTO": 4, "ACRO": 5, "OFFBOARD": 6,
            "STABILIZED": 7, "RATTITUDE": 8}
PX4_AUTO_SUB = {"READY": 1, "TAKEOFF": 2, "LOITER": 3, "MISSION": 4, "RTL": 5, "LAND": 6,
                "FOLLOW_TARGET": 8, "PRECLAND": 9}

ARDUCOPTER = {"STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5,
              "RTL": 6, "CIRCLE": 7, "LAND": 9, "DRIFT": 11, "SPORT": 13, "POSHOLD": 16,
              "BRAKE": 17, "SMART_RTL": 21}
_ARDUCOPTER_BY_NUM = {v: k for k, v in ARDUCOPTER.items()}


@dataclass(frozen=True)
class ModeSet:
    """The modes the companion needs on one autopilot, by role."""

    mission: str
    offboard: str
    hold: str
    position: str
    takeoff: str
    land: str


PX4_MODES = ModeSet(mission="AUTO.MISSION", offboard="OFFBOARD", hold="AUTO.LOITER",
                    position="POSCTL", takeoff="AUTO.TAKEOFF", land="AUTO.LAND")
ARDUPILOT_MODES = ModeSet(mission="AUTO", offboard="GUIDED", hold="LOITER", position="LOITER",
                          takeoff="GUIDED", land="LAND")


def modes_for(autopilot: str) -> ModeSet:
    if autopilot == "px4":
        return PX4_MODES
    if autopilot == "ardupilot":
        return ARDUPILOT_MODES
    raise ValueError(f"unknown autopilot {autopilot!r} (px4 | ardupilot)")


def autopilot_name(mav_autopilot: int) -> str:
    return {MAV_AUTOPILOT_PX4: "px4", MAV_AUTOPILOT_ARDUPILOTMEGA: "ardupilot"}.get(
        int(mav_autopilot), "unknown")


def px4_custom_mode(name: str) -> int:
    """'AUTO.MISSION' -> custom_mode integer."""
    main, _, sub = name.partition(".")
    if main not in PX4_MAIN:
        raise ValueError(f"unknown PX4 mode {name!r}")
    sub_id = PX4_AUTO_SUB[sub] if sub else 0
    return PX4_MAIN[main] << 16 | sub_id << 24


def px4_mode_name(custom_mode: int) -> str:
    main = (int(custom_mode) >> 16) & 0xFF
    sub = (int(custom_mode) >> 24) & 0xFF
    main_name = next((k for k, v in PX4_MAIN.items() if v == main), f"MAIN{main}")
    if main_name != "AUTO":
        return main_name
    sub_name = next((k for k, v in PX4_AUTO_SUB.items() if v == sub), f"SUB{sub}")
    return f"AUTO.{sub_name}"


def mode_name(autopilot: str, custom_mode: int) -> str:
    if autopilot == "px4":
        return px4_mode_name(custom_mode)
    if autopilot == "ardupilot":
        return _ARDUCOPTER_BY_NUM.get(int(custom_mode), f"MODE{int(custom_mode)}")
    return f"CUSTOM{int(custom_mode)}"


def custom_mode(autopilot: str, name: str) -> int:
    if autopilot == "px4":
        return px4_custom_mode(name)
    if autopilot == "ardupilot":
        if name not in ARDUCOPTER:
            raise ValueError(f"unknown ArduCopter mode {name!r}")
        return ARDUCOPTER[name]
    raise ValueError(f"unknown autopilot {autopilot!r}")


def do_set_mode_params(autopilot: str, name: str) -> tuple[float, float, float]:
    """(param1, param2, param3) of MAV_CMD_DO_SET_MODE for mode `name`."""
    if autopilot == "px4":
        main, _, sub = name.partition(".")
        return (float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(PX4_MAIN[main]),
                float(PX4_AUTO_SUB[sub]) if sub else 0.0)
    return (float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(custom_mode(autopilot, name)), 0.0)


def mode_from_set_mode_params(autopilot: str, p2: float, p3: float) -> str:
    """Inverse of do_set_mode_params (for the simulated autopilot)."""
    if autopilot == "px4":
        return px4_mode_name(int(p2) << 16 | int(p3) << 24)
    return mode_name(autopilot, int(p2))
