"""Input encodings and the target/decoding round trip of models.encoding (numpy only)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from models import encoding as enc


def _scene(h: int = 376, w: int = 672) -> np.ndarray:
    d = np.full((h, w), 30.0, np.float32)
    d[:, :50] = 0.0  # a band without depth
    d[100:104, 300:312] = 18.0  # a level quad at 18 m: 12 x 4 px
    return d


def test_channels_and_unknown_encoding():
    assert [enc.channels(e) for e in enc.ENCODINGS] == [1, 1, 3]
    with pytest.raises(ValueError, match="unknown encoding"):
        enc.channels("rgb")
    with pytest.raises(ValueError, match="unknown encoding"):
        enc.encode(_scene(), "rgb", 2, 16)


def test_pool_follows_focal_length():
    assert enc.pool_for(350.4) == 2  # ZED VGA
    assert enc.pool_for(700.8) == 4  # ZED HD720
    assert enc.pool_for(100.0) == 1
    with pytest.raises(ValueError):
        enc.pool_for(0.0)


@pytest.mark.parametrize("encoding", enc.ENCODINGS)
def test_encode_shape_is_padded_to_the_multiple(encoding):
    x = enc.encode(_scene(), encoding, 2, 16)
    assert x.dtype == np.float32
    f = enc.fold(encoding)
    assert x.shape == (enc.channels(encoding), 192 * f, 336 * f)
    assert np.all(np.isfinite(x))


def test_inverse_depth_marks_invalid_below_every_valid_value():
    d = np.array([[0.0, np.nan, np.inf, -1.0, 0.1, 2.0, 200.0]], np.float32)
    inv = enc.inverse_depth(d)
    assert np.all(inv[0, :4] == enc.INVALID_VALUE)
    assert inv[0, 4] == pytest.approx(enc.INV_CLIP)  # clipped near
    assert inv[0, 5] == pytest.approx(enc.INV_SCALE_M / 2.0)
    assert 0.0 < inv[0, 6] < inv[0, 5]
    assert enc.INVALID_VALUE < inv[0, 6]


def test_inv1_max_pool_keeps_a_small_near_object():
    x = enc.encode(_scene(), "inv1", 2, 16)[0]
    assert x[50:52, 150:156].max() == pytest.approx(enc.INV_SCALE_M / 18.0, rel=1e-5)
    assert np.all(x[:, :25] == enc.INVALID_VALUE)


def test_invs2d_keeps_full_resolution_for_the_network_fold():
    d = _scene()
    assert enc.fold("invs2d") == 2 and enc.fold("inv1") == 1
    x = enc.encode(d, "invs2d", 2, 32)
    assert x.shape == (1, 384, 672)
    np.testing.assert_array_equal(x[0, :376], enc.inverse_depth(d))
    assert np.all(x[0, 376:] == enc.INVALID_VALUE)


def test_invs2d_pools_first_on_finer_cameras():
    d = np.full((720, 1280), 10.0, np.float32)
    assert enc.input_pool("invs2d", 4) == 2
    assert enc.input_pool("invs2d", 1) == 1
    assert enc.input_pool("inv1", 4) == 4
    assert enc.encode(d, "invs2d", 4, 32).shape == (1, 384, 640)


def test_u8x3_encodes_linear_depth_with_zero_for_no_depth():
    x = enc.encode(_scene(), "u8x3", 1, 16)
    assert np.all(x[0] == x[1]) and np.all(x[1] == x[2])
    assert x[0, 0, 0] == 0.0
    assert x[0, 102, 305] == pytest.approx(np.rint(18.0 * 255 / enc.U8_RANGE_M) / 255.0)
    assert x[0, 0, 400] == 1.0  # 30 m saturates at the 20 m range


@settings(max_examples=30, deadline=None)
@given(st.integers(20, 90), st.integers(20, 90), st.sampled_from([1, 2, 4]),
       st.sampled_from(["inv1", "invs2d"]),
       st.integers(0, 2**31 - 1))
def test_a_shared_inverse_depth_encodes_alike(h, w, pool, encoding, seed):
    """One inverse depth reused over scales gives exactly what encoding from depth gives."""
    rng = np.random.default_rng(seed)
    d = rng.uniform(0.2, 30.0, (h, w)).astype(np.float32)
    d[rng.random((h, w)) < 0.2] = np.nan
    inv = enc.inverse_depth(d)
    np.testing.assert_array_equal(enc.encode(d, encoding, pool, 16, inv), enc.encode(d, encoding, pool, 16))


def test_encode_rejects_bad_arrays():
    with pytest.raises(ValueError):
        enc.encode(np.zeros((3, 4, 5), np.float32), "inv1", 2, 16)
    with pytest.raises(ValueError):
        enc.encode(np.zeros((0, 4), np.float32), "inv1", 2, 16)


def test_targets_mark_centre_cell_and_ignore_regions():
    grid = enc.GridSpec(pool=2, stride=4)
    heat, reg, mask, weight = enc.encode_targets([(300, 100, 312, 104)], grid, (48, 84),
                                                 ignore=[(10, 10, 20, 20)])
    iy, ix = np.unravel_index(np.argmax(heat), heat.shape)
    assert heat[iy, ix] == 1.0 and mask.sum() == 1 and mask[iy, ix] == 1
    assert (ix, iy) == (int(306 / 8), int(102 / 8))
    assert reg[2, iy, ix] == pytest.approx(np.log(6.0))
    assert weight[1, 1] == 0.0 and weight[iy, ix] == 1.0
    assert heat.min() >= 0.0


@settings(max_examples=60, deadline=None)
@given(x0=st.integers(0, 600), y0=st.integers(0, 330), w=st.integers(4, 70), h=st.integers(2, 40),
       pool=st.sampled_from([1, 2]), stride=st.sampled_from([4, 8]))
def test_decode_inverts_encode(x0, y0, w, h, pool, stride):
    """A perfect network output decodes back to the labelled box (to rounding)."""
    width, height = 672, 376
    box = (x0, y0, min(width, x0 + w), min(height, y0 + h))
    grid = enc.GridSpec(pool=pool, stride=stride)
    hg = -(-height // (pool * stride))
    wg = -(-width // (pool * stride))
    heat, reg, _, _ = enc.encode_targets([box], grid, (hg, wg))
    out = enc.decode_heatmap(heat, reg, grid, 0.5, (width, height))
    assert len(out) == 1
    (bx, conf) = out[0]
    assert conf == 1.0
    assert all(abs(a - b) <= 1 for a, b in zip(bx, box, strict=True))


def test_decode_keeps_only_peaks_above_floor_and_orders_by_confidence():
    heat = np.zeros((10, 10), np.float32)
    heat[2, 2], heat[2, 3], heat[7, 7], heat[5, 0] = 0.9, 0.8, 0.95, 0.04
    reg = np.zeros((4, 10, 10), np.float32)
    reg[2:] = np.log(8.0)
    out = enc.decode_heatmap(heat, reg, enc.GridSpec(pool=1, stride=8), 0.05, (80, 80))
    assert [c for _, c in out] == [pytest.approx(0.95), pytest.approx(0.9)]
    assert out[0][0] == (52, 52, 60, 60)


_F32 = np.finfo(np.float32)
_SPECIAL = np.array([0.0, -0.0, -1.0, np.nan, np.inf, -np.inf, _F32.smallest_subnormal, 1e-40, 1e-38,
                     0.1, 0.3, 0.5, 20.0, 25.0, _F32.max], np.float32)


def _depth_with_specials(rng: np.random.Generator, h: int, w: int, dtype) -> np.ndarray:
    d = rng.uniform(0.05, 40.0, (h, w)).astype(np.float32)
    pick = rng.random((h, w)) < 0.3
    d[pick] = rng.choice(_SPECIAL, int(pick.sum()))
    return d.astype(dtype)


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 80), st.integers(1, 80), st.sampled_from([np.float32, np.float64]),
       st.integers(0, 2**31 - 1))
def test_inverse_depth_is_its_numpy_reference_bit_for_bit(h, w, dtype, seed):
    d = _depth_with_specials(np.random.default_rng(seed), h, w, dtype)
    np.testing.assert_array_equal(enc.inverse_depth(d), enc.inverse_depth_reference(d))
    assert enc.inverse_depth(d).dtype == np.float32


def test_inverse_depth_of_other_shapes_takes_the_reference():
    d = np.array([0.0, 2.0, np.nan], np.float32)
    np.testing.assert_array_equal(enc.inverse_depth(d), [enc.INVALID_VALUE, 1.0, enc.INVALID_VALUE])
    assert enc.inverse_depth(np.zeros((0, 5), np.float32)).shape == (0, 5)


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 70), st.integers(1, 70), st.sampled_from([2, 3, 4]), st.integers(0, 2**31 - 1))
def test_max_pool_is_its_numpy_reference(h, w, pool, seed):
    inv = enc.inverse_depth(_depth_with_specials(np.random.default_rng(seed), h, w, np.float32))
    fast = enc.max_pool(inv, pool, enc.INVALID_VALUE)
    np.testing.assert_array_equal(fast, enc.max_pool_reference(inv, pool, enc.INVALID_VALUE))
    assert fast.flags.c_contiguous


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 30), st.integers(1, 30), st.integers(0, 9), st.integers(0, 9), st.integers(0, 2))
def test_pad_to_is_np_pad(h, w, ph, pw, lead):
    a = np.random.default_rng(h * 31 + w).random((2,) * lead + (h, w)).astype(np.float32)
    want = np.pad(a, [(0, 0)] * lead + [(0, ph), (0, pw)], constant_values=-0.5)
    np.testing.assert_array_equal(enc._pad_to(a, h + ph, w + pw, -0.5), want)


def test_fast_paths_take_strided_transposed_and_big_endian_views():
    from companion.types import camera_preset

    cam = camera_preset("zed-vga")
    d = _depth_with_specials(np.random.default_rng(3), 50, 80, np.float32)
    for v in (d[:, ::2], d[::3, ::-3], d.T, np.asfortranarray(d), d.astype(">f4")):
        inv = enc.inverse_depth(v)
        np.testing.assert_array_equal(inv, enc.inverse_depth_reference(v))
        np.testing.assert_array_equal(enc.max_pool(inv, 2, -0.5), enc.max_pool_reference(inv, 2, -0.5))
        np.testing.assert_array_equal(cam.valid_depth(v), cam.valid_depth_reference(v))
        assert cam.has_valid_depth(v) == bool(cam.valid_depth_reference(v).any())
