import numpy as np

from companion.gcs_notify import Collision, Notice, ThreatNotifier
from companion.types import VelocityCommand

S = 1_000_000_000


def _cmd(t, threat, sep=1.5, ttc=3.0):
    return VelocityCommand(t, np.zeros(3) if threat else None, threat, "", sep, ttc)


def test_threat_start_collisions_at_1hz_and_end():
    n = ThreatNotifier(safety_radius_m=2.0)
    out = n.step(0, _cmd(0, True))
    assert isinstance(out[0], Notice) and "threat 1" in out[0].text
    assert isinstance(out[1], Collision) and out[1].threat_level == 2
    assert n.step(S // 2, _cmd(S // 2, True)) == []  # no COLLISION before 1 s has passed
    later = n.step(S, _cmd(S, True, sep=3.0))
    assert len(later) == 1 and later[0].threat_level == 1 and later[0].horiz_min_m == 3.0
    end = n.step(2 * S, _cmd(2 * S, False))
    assert len(end) == 1 and "over" in end[0].text
    assert n.step(3 * S, None) == []


def test_second_threat_gets_a_new_id():
    n = ThreatNotifier()
    n.step(0, _cmd(0, True))
    n.step(S, _cmd(S, False))
    out = n.step(2 * S, _cmd(2 * S, True, sep=float("inf"), ttc=float("inf")))
    assert "threat 2" in out[0].text and out[1].id == 2 and out[1].time_to_min_s == 0.0
