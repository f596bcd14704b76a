from dataclasses import fields

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from companion.types import Pose, camera_preset
from sitl.render import DepthRenderer
from sitl.scene import Box, Ground
from sitl.stereo import StereoNoiseModel

CAM = camera_preset("zed-vga")
SHAPE = (CAM.height, CAM.width)


def _flat(z: float) -> np.ndarray:
    return np.full(SHAPE, z, dtype=np.float32)


@pytest.mark.parametrize("cam_name", ["zed-vga", "d435"])
def test_depth_sigma_grows_as_z_squared(cam_name):
    cam = camera_preset(cam_name)
    model = StereoNoiseModel(speckle_prob=0.0)
    rng = np.random.default_rng(1)
    fb = cam.fx * cam.baseline_m
    for z in (1.0, 3.0, 6.0, 10.0):
        if z > cam.max_depth_m:
            continue
        out = model.apply(np.full((cam.height, cam.width), z, np.float32), cam, rng)
        good = out[out > 0]
        assert good.size == out.size
        expected = z * z * model.effective_sigma_px / fb
        assert good.std() == pytest.approx(expected, rel=0.1), z
        # unbiased in disparity, where the matcher works (rounding averages out)
        assert abs(np.mean(fb / good.astype(np.float64)) - fb / z) < 0.01


def test_effective_sigma_combines_white_correlated_and_rounding():
    m = StereoNoiseModel(disparity_sigma_px=0.3, correlated_sigma_px=0.4, quantisation_px=0.0)
    assert m.effective_sigma_px == pytest.approx(0.5)
    fb = CAM.fx * CAM.baseline_m
    out = m.apply(_flat(5.0), CAM, np.random.default_rng(2))
    disp = fb / out[out > 0]
    assert disp.std() == pytest.approx(0.5, rel=0.1)


def test_quantisation_puts_disparity_on_the_grid():
    m = StereoNoiseModel(quantisation_px=0.25, speckle_prob=0.0)
    out = m.apply(_flat(4.0), CAM, np.random.default_rng(0))
    disp = CAM.fx * CAM.baseline_m / out.astype(np.float64)
    np.testing.assert_allclose(disp / 0.25, np.round(disp / 0.25), atol=1e-3)


def test_sky_and_invalid_input_give_no_depth():
    depth = _flat(5.0)
    depth[:100] = np.inf
    depth[100:110] = np.nan
    depth[110:120] = -1.0
    depth[120:130] = 0.0
    out = StereoNoiseModel().apply(depth, CAM, np.random.default_rng(0))
    # the one-pixel band above the surface may take its depth (fattening), nothing else
    assert np.all(out[:129] == 0)
    assert np.mean(out[140:] > 0) > 0.99


def test_range_limits_from_the_camera_and_from_the_model():
    depth = _flat(5.0)
    depth[:, :100] = 0.2    # nearer than the ZED's 0.3 m
    depth[:, 100:200] = 40  # well beyond its 25 m, even with noise
    model = StereoNoiseModel(edge_band_px=0)  # no flying pixels across the range borders
    out = model.apply(depth, CAM, np.random.default_rng(0))
    assert np.all(out[:, :200] == 0) and np.mean(out[:, 210:] > 0) > 0.99
    tight = StereoNoiseModel(edge_band_px=0, min_depth_m=6.0, max_depth_m=8.0).apply(
        depth, CAM, np.random.default_rng(0))
    assert np.all(tight == 0)
    valid = out[out > 0]
    assert valid.min() >= CAM.min_depth_m and valid.max() <= CAM.max_depth_m


def test_deterministic_per_rng_state():
    frame = DepthRenderer(CAM).render([Ground(0.0), Box((8.0, 0.0, -3.0), (1, 2, 6))],
                                      Pose(0, np.array([0.0, 0.0, -2.0]), np.eye(3)))
    for model in (StereoNoiseModel(), StereoNoiseModel.randomised(np.random.default_rng(4))):
        a = model.apply(frame, CAM, np.random.default_rng(7))
        b = model.apply(frame, CAM, np.random.default_rng(7))
        c = model.apply(frame, CAM, np.random.default_rng(8))
        assert np.array_equal(a, b) and not np.array_equal(a, c)
        assert a.dtype == np.float32


def test_textureless_surfaces_mostly_drop_out():
    frame = DepthRenderer(CAM).render(
        [Box((10.0, -3.0, -2.0), (1, 4, 4), textured=False), Box((10.0, 3.0, -2.0), (1, 4, 4))],
        Pose(0, np.array([0.0, 0.0, -2.0]), np.eye(3)))
    model = StereoNoiseModel(textureless_hole_prob=0.9, speckle_prob=0.01)
    out = model.apply(frame, CAM, np.random.default_rng(0))
    plain = frame.textureless
    textured = np.isfinite(frame.depth_m) & ~plain
    assert np.mean(out[plain] == 0) == pytest.approx(0.9, abs=0.02)
    assert np.mean(out[textured] == 0) < 0.05  # speckle plus the flying-pixel band


def test_speckle_rate():
    out = StereoNoiseModel(speckle_prob=0.05).apply(_flat(3.0), CAM, np.random.default_rng(0))
    assert np.mean(out == 0) == pytest.approx(0.05, abs=0.005)


def test_flying_pixels_lie_between_foreground_and_background():
    depth = _flat(20.0)
    depth[:, :336] = 4.0
    model = StereoNoiseModel(disparity_sigma_px=0.0, correlated_sigma_px=0.0, quantisation_px=0.0,
                             speckle_prob=0.0, edge_band_px=2, edge_mix_prob=1.0)
    out = model.apply(depth, CAM, np.random.default_rng(0))
    band = out[:, 334:338]
    assert np.all((band >= 4.0 - 1e-4) & (band <= 20.0 + 1e-3))
    assert np.mean((band > 4.1) & (band < 19.5)) > 0.8  # really blended, not just kept
    np.testing.assert_allclose(out[:, :333], 4.0, rtol=1e-5)
    np.testing.assert_allclose(out[:, 339:], 20.0, rtol=1e-5)
    # no flying pixels when the band is switched off
    off = StereoNoiseModel(disparity_sigma_px=0.0, correlated_sigma_px=0.0, quantisation_px=0.0,
                           speckle_prob=0.0, edge_band_px=0).apply(depth, CAM, np.random.default_rng(0))
    np.testing.assert_allclose(off, depth, rtol=1e-5)


def test_randomised_models_vary_and_stay_valid():
    models = [StereoNoiseModel.randomised(np.random.default_rng(s)) for s in range(20)]
    for f in ("disparity_sigma_px", "edge_band_px", "textureless_hole_prob", "streaks_per_100_rows"):
        assert len({getattr(m, f) for m in models}) > 2, f
    base = StereoNoiseModel()
    assert np.mean([m.disparity_sigma_px > base.disparity_sigma_px for m in models]) > 0.7
    out = models[0].apply(_flat(5.0), CAM, np.random.default_rng(0))
    assert out.shape == SHAPE and np.all((out == 0) | ((out >= 0.3) & (out <= 25)))


def test_streaks_are_row_runs():
    m = StereoNoiseModel(disparity_sigma_px=0.0, correlated_sigma_px=0.0, speckle_prob=0.0,
                         streaks_per_100_rows=20.0)
    depth = np.tile(np.linspace(2.0, 10.0, CAM.width, dtype=np.float32), (CAM.height, 1))
    out = m.apply(depth, CAM, np.random.default_rng(3))
    changed = np.abs(out - depth) > 0.05
    assert changed.any()
    assert changed.sum(axis=1).max() >= 8  # whole runs along a row, not single pixels


def test_bad_parameters_and_shapes():
    with pytest.raises(ValueError):
        StereoNoiseModel(textureless_hole_prob=1.5)
    with pytest.raises(ValueError):
        StereoNoiseModel(disparity_sigma_px=-0.1)
    with pytest.raises(ValueError):
        StereoNoiseModel(correlated_scale_px=0)
    with pytest.raises(ValueError, match="camera"):
        StereoNoiseModel().apply(np.ones((10, 10), np.float32), CAM, np.random.default_rng(0))
    assert {f.name for f in fields(StereoNoiseModel)} >= {"disparity_sigma_px", "quantisation_px"}


@given(arrays(np.float32, (24, 32), elements=st.one_of(
    st.floats(0.0625, 60.0, width=32), st.just(np.inf), st.just(np.nan), st.just(-1.0), st.just(0.0))),
    st.integers(0, 2**32 - 1))
@settings(max_examples=40, deadline=None)
def test_any_depth_map_gives_valid_output(depth, seed):
    cam = CAM.scaled(32, 24)
    model = StereoNoiseModel.randomised(np.random.default_rng(seed))
    out = model.apply(depth, cam, np.random.default_rng(seed))
    assert out.dtype == np.float32 and out.shape == depth.shape
    assert np.all(np.isfinite(out))
    assert np.all((out == 0) | ((out >= cam.min_depth_m) & (out <= cam.max_depth_m)))
    surface = (np.isfinite(depth) & (depth > 0)).astype(np.uint8)
    near = cv2.dilate(surface, np.ones((2 * model.edge_band_px + 1,) * 2, np.uint8)) > 0
    assert np.all(out[~near] == 0)  # no depth out of nothing, beyond the fattening band


def test_blob_holes_keep_the_rate_but_cluster():
    frame = DepthRenderer(CAM).render([Box((10.0, 0.0, -2.0), (1, 12, 8), textured=False)],
                                      Pose(0, np.array([0.0, 0.0, -2.0]), np.eye(3)))
    plain = frame.textureless
    rates, same = [], []
    for blob in (0, 8):
        m = StereoNoiseModel(textureless_hole_prob=0.5, speckle_prob=0.0, hole_blob_px=blob, edge_band_px=0)
        out = m.apply(frame, CAM, np.random.default_rng(1))
        hole = (out == 0) & plain
        rates.append(hole[plain].mean())
        both = plain[:, 1:] & plain[:, :-1]
        same.append(np.mean(hole[:, 1:][both] == hole[:, :-1][both]))
    assert rates[0] == pytest.approx(0.5, abs=0.02) and rates[1] == pytest.approx(0.5, abs=0.1)
    assert same[0] == pytest.approx(0.5, abs=0.03)  # independent pixels
    assert same[1] > 0.85                            # neighbours share a blob


def test_gaussian_sources_have_unit_spread():
    from sitl.stereo import _normal_table, _unit_field

    t = _normal_table().astype(np.float64)
    assert abs(t.mean()) < 1e-6 and t.std() == pytest.approx(1.0, abs=2e-3)
    assert 4.0 < t.max() < 4.5 and np.all(np.diff(t) > 0)
    rng = np.random.default_rng(0)
    fields = np.stack([_unit_field((47, 84), 12, rng) for _ in range(300)])
    var = fields.var(axis=0)
    assert var.mean() == pytest.approx(1.0, abs=0.03)
    # the per-pixel gain makes it stationary: grid points and mid-cells alike
    assert var[::12, ::12].mean() == pytest.approx(var[6::12, 6::12].mean(), abs=0.1)


def test_median_filter_erases_thin_structures_and_keeps_wide_ones():
    depth = np.full(SHAPE, np.inf, np.float32)
    depth[100:102, 50:600] = 5.0     # a 2 px thin arm
    depth[200:260, 200:300] = 5.0    # a body
    quiet = dict(disparity_sigma_px=0.0, correlated_sigma_px=0.0, speckle_prob=0.0, edge_band_px=0)
    raw = StereoNoiseModel(**quiet).apply(depth, CAM, np.random.default_rng(0))
    med = StereoNoiseModel(median_px=5, **quiet).apply(depth, CAM, np.random.default_rng(0))
    assert np.all(raw[100:102, 50:600] > 0) and not med[95:107].any()
    np.testing.assert_array_equal(med[203:257, 203:297], raw[203:257, 203:297])
    with pytest.raises(ValueError):
        StereoNoiseModel(median_px=4)


def test_foreground_fattens_into_the_sky_by_the_band_width():
    depth = np.full(SHAPE, np.inf, np.float32)
    depth[150:200, 300:380] = 6.0
    quiet = dict(disparity_sigma_px=0.0, correlated_sigma_px=0.0, speckle_prob=0.0, edge_mix_prob=0.0)
    grown = StereoNoiseModel(edge_band_px=2, edge_fatten_prob=1.0, **quiet).apply(
        depth, CAM, np.random.default_rng(0))
    assert np.array_equal(np.flatnonzero(grown.any(axis=1)), np.arange(148, 202))
    assert np.array_equal(np.flatnonzero(grown.any(axis=0)), np.arange(298, 382))
    np.testing.assert_allclose(grown[grown > 0], grown[175, 340])  # the foreground's depth
    kept = StereoNoiseModel(edge_band_px=2, edge_fatten_prob=0.0, **quiet).apply(
        depth, CAM, np.random.default_rng(0))
    assert np.array_equal(kept > 0, np.isfinite(depth))
