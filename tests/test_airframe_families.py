import numpy as np
import pytest

from sitl.airframe_families import WIDE_FAMILIES, WIDE_VARIANTS, wide_airframe
from sitl.drones import HELDOUT_MODELS, TRAIN_MODELS, DroneInstance, base_model, drone_primitives
from sitl.scene import Disc
from tests.test_drones import _points


@pytest.mark.parametrize("k", range(0, WIDE_VARIANTS, 17))
def test_wide_variants_are_drone_sized_rotorcraft_drawn_by_k_alone(k):
    prims = drone_primitives(f"wide~{k}", np.zeros(3), np.eye(3))
    assert prims == drone_primitives(f"wide~{k}", np.zeros(3), np.eye(3))
    assert any(isinstance(p, Disc) for p in prims)  # every family has a prop
    pts = _points(prims)
    span = max(np.ptp(pts[:, 0]), np.ptp(pts[:, 1]))
    assert 0.2 <= span <= 2.3, span  # helicopters: rotor plus tail boom, up to ~2.25 m long
    assert base_model(f"wide~{k}") == wide_airframe(k)[0] in WIDE_FAMILIES


def test_wide_families_all_drawn_and_none_is_a_training_or_held_out_airframe():
    fams = {wide_airframe(k)[0] for k in range(WIDE_VARIANTS)}
    assert fams == set(WIDE_FAMILIES)
    assert not fams & (set(HELDOUT_MODELS) | set(TRAIN_MODELS))


def test_wide_rotor_counts_follow_their_family():
    discs = {}
    for k in range(WIDE_VARIANTS):
        fam = wide_airframe(k)[0]
        n = sum(isinstance(p, Disc) for p in drone_primitives(f"wide~{k}", np.zeros(3), np.eye(3)))
        discs.setdefault(fam, set()).add(n)
    assert discs["tri"] == {3} and discs["y6"] == {6} and discs["x8"] == {8}
    assert discs["h-frame"] == {4} and discs["heli"] == {2} and discs["coax"] == {2}
    assert discs["wing"] == {1}


def test_wide_bad_names():
    for bad in (f"wide~{WIDE_VARIANTS}", "wide~", "wide~-1", "wide"):
        with pytest.raises(ValueError, match="unknown drone model"):
            DroneInstance(bad, np.zeros(3), np.eye(3))
    with pytest.raises(ValueError):
        wide_airframe(WIDE_VARIANTS)
