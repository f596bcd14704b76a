import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from companion.separation import SeparationMonitor, plot_top_down, segment_min_distance


def test_head_on_pass_between_samples_is_found_exactly():
    m = SeparationMonitor()
    # host still at origin, intruder passes from +10 N to -10 N with 0.5 m lateral offset
    m.add(0.0, np.zeros(3), np.array([[10.0, 0.5, 0.0]]))
    m.add(1.0, np.zeros(3), np.array([[-10.0, 0.5, 0.0]]))
    assert abs(m.min_separation_m - 0.5) < 1e-9
    assert abs(m.min_t_s - 0.5) < 1e-9


def test_multiple_intruders_and_closest_points(tmp_path):
    m = SeparationMonitor()
    for t in np.linspace(0, 10, 101):
        host = np.array([t, 0.0, -5.0])
        intr = np.array([[20 - t, 3.0, -5.0], [5.0, 10.0, -5.0]])
        m.add(float(t), host, intr)
    assert m.min_intruder == 0
    assert abs(m.min_separation_m - 3.0) < 1e-9
    h, i = m.closest_points()
    assert np.allclose(h, [10, 0, -5]) and np.allclose(i, [10, 3, -5])
    out = tmp_path / "p.png"
    plot_top_down(m, str(out), title="t")
    assert out.stat().st_size > 1000


@given(st.lists(st.floats(-50, 50), min_size=6, max_size=6))
def test_segment_min_is_no_more_than_endpoints(v):
    d0, d1 = np.array(v[:3]), np.array(v[3:])
    d, a = segment_min_distance(d0, d1)
    assert 0.0 <= a <= 1.0
    assert d <= min(np.linalg.norm(d0), np.linalg.norm(d1)) + 1e-9
    assert abs(d - np.linalg.norm(d0 + a * (d1 - d0))) < 1e-9
