"""The head-on envelope table: largest avoidable closing speed by detection range and latency.

Computed from avoidance.envelope (formulas in its docstring) for the default avoidance limits
(safety radius 2 m, 3 m/s^2, 4 m/s lateral). Usage: .venv/bin/python bench/avoidance_envelope.py
Prints one JSON object as the last line.
"""

from __future__ import annotations

import json

from avoidance.envelope import closing_speed_table
from avoidance.planner import AvoidanceConfig


def main() -> None:
    cfg = AvoidanceConfig()
    rows = closing_speed_table([5.0, 10.0, 15.0, 20.0, 25.0], [0.1, 0.25, 0.5],
                               safety_radius_m=cfg.safety_radius_m, max_accel_m_s2=cfg.max_accel_m_s2,
                               max_speed_m_s=cfg.max_speed_m_s)
    print(json.dumps({"safety_radius_m": cfg.safety_radius_m, "max_accel_m_s2": cfg.max_accel_m_s2,
                      "max_speed_m_s": cfg.max_speed_m_s,
                      "rows": [{k: round(v, 2) for k, v in r.items()} for r in rows]}))


if __name__ == "__main__":
    main()
