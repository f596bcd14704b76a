"""Torch-free parts of models.train: augmentation keeps labels on their objects, crops,
batches and the calibration fit. (Training itself needs torch and is not run in CI.)"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from models import train as tr


def _sample(box=(300, 100, 330, 110), z=5.0):
    d = np.full((376, 672), 40.0, np.float32)
    x0, y0, x1, y1 = box
    d[y0:y1, x0:x1] = z
    return tr.Sample(np.rint(d / 0.001).astype(np.uint16), 0.001, [tuple(map(float, box))], [])


def _near_pixels_box(d, z_max):
    ys, xs = np.nonzero((d > 0) & (d < z_max))
    return (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1) if len(xs) else None


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), x0=st.integers(40, 560), y0=st.integers(30, 300))
def test_augment_moves_labels_with_the_object(seed, x0, y0):
    """After flip/zoom/stretch/scale the label still frames the near object's pixels (to the
    rounding of nearest-neighbour resampling), and depth is never negative."""
    cfg = tr.TrainConfig(holes_p=0.0)
    s = _sample((x0, y0, x0 + 30, y0 + 12))
    d, boxes, ignore = tr.augment(s, cfg, np.random.default_rng(seed))
    assert d.shape == (376, 672) and d.min() >= 0.0
    seen = _near_pixels_box(d, 20.0)
    if boxes:
        assert seen is not None
        # nearest-neighbour resampling moves an edge by up to one source pixel times the zoom and
        # stretch (<= 1.5 x 1.5 by default), plus half a pixel of rounding
        assert all(abs(a - b) <= 2.75 for a, b in zip(boxes[0], seen, strict=True))
    elif not ignore:  # neither labelled nor ignored: the object must have left the view
        assert seen is None


def test_zoom_divides_depth_by_the_zoom():
    d = np.full((376, 672), 10.0, np.float32)
    out, move = tr._zoom(d, 2.0, np.random.default_rng(0))
    assert np.allclose(out, 5.0)
    b = move((0.0, 0.0, 10.0, 10.0))
    assert b[2] - b[0] == pytest.approx(20.0, rel=0.01)


def test_crop_keeps_a_drone_most_of_the_time_and_clips_boxes():
    cfg = tr.TrainConfig(crop_h=192, crop_w=320, crop_on_drone_p=1.0)
    d = np.zeros((376, 672), np.float32)
    boxes = [(500.0, 300.0, 530.0, 310.0)]
    rng = np.random.default_rng(1)
    for _ in range(20):
        c, kept, ign = tr.crop(d, boxes, [], cfg, rng)
        assert c.shape == (192, 320)
        for b in kept:
            assert 0 <= b[0] < b[2] <= 320 and 0 <= b[1] < b[3] <= 192
        assert kept or ign


def test_make_batch_shapes_and_targets():
    samples = [_sample(), tr.Sample(np.zeros((376, 672), np.uint16), 0.001, [], [])]
    cfg = tr.TrainConfig(encoding="inv1", crop_on_drone_p=1.0)
    b = tr.make_batch(samples, np.array([0, 0, 1]), cfg, 2, 4, 16, np.random.default_rng(0))
    assert b["x"].shape == (3, 1, 96, 160) and b["heat"].shape == (3, 24, 40)
    assert b["reg"].shape == (3, 4, 24, 40)
    full = tr.make_batch(samples, np.array([0]), cfg, 2, 4, 16, np.random.default_rng(0), full=True)
    assert full["x"].shape == (1, 1, 192, 336)


def test_fit_logistic_recovers_known_parameters():
    rng = np.random.default_rng(0)
    x = rng.normal(0, 2, 20_000)
    y = (rng.random(x.size) < 1 / (1 + np.exp(-(1.5 * x - 0.5)))).astype(float)
    a, b = tr.fit_logistic(x, y)  # 1-D x: weights (a, bias)
    assert a == pytest.approx(1.5, abs=0.1) and b == pytest.approx(-0.5, abs=0.1)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), x0=st.integers(60, 540), y0=st.integers(60, 280))
def test_appendages_grow_the_drone_and_its_box_at_its_own_depth(seed, x0, y0):
    """Bars drawn at the drone's near depth; the new box is the union, so it still frames every
    near pixel; nothing nearer than the bar (an occluder) is overwritten."""
    d = np.full((376, 672), 40.0, np.float32)
    box = (float(x0), float(y0), float(x0 + 40), float(y0 + 16))
    d[y0:y0 + 16, x0:x0 + 40] = 5.0
    d[y0 + 16:y0 + 40, x0:x0 + 8] = 2.0  # an occluder just below-left, nearer than the drone
    occluder = d[y0 + 16:y0 + 40, x0:x0 + 8].copy()
    out = tr._appendages(d, [box], np.random.default_rng(seed))
    nb = out[0]
    assert nb[0] <= box[0] and nb[1] <= box[1] and nb[2] >= box[2] and nb[3] >= box[3]
    ys, xs = np.nonzero((d > 4.0) & (d < 6.0))
    assert xs.min() >= nb[0] and xs.max() < nb[2] and ys.min() >= nb[1] and ys.max() < nb[3]
    np.testing.assert_array_equal(d[y0 + 16:y0 + 40, x0:x0 + 8], occluder)


def test_draw_probabilities_give_the_extra_sets_their_share():
    pos = _sample()
    neg = tr.Sample(np.zeros((376, 672), np.uint16), 0.001, [], [])
    samples = [pos] * 90 + [neg] * 10 + [pos] * 5
    groups = np.array([0] * 100 + [1] * 5)
    p = tr.draw_probabilities(samples, 2.0, groups, 0.3)
    assert p.sum() == pytest.approx(1.0)
    assert p[100:].sum() == pytest.approx(0.3)
    assert p[0] == pytest.approx(2.0 * p[95])  # positives still twice as likely within a set
    plain = tr.draw_probabilities(samples, 2.0)
    assert plain[100] == pytest.approx(plain[0])


def test_fit_logistic_recovers_a_size_term():
    rng = np.random.default_rng(1)
    x = np.column_stack([rng.normal(0, 2, 30_000), rng.normal(0, 1, 30_000)])
    z = 1.5 * x[:, 0] + 0.6 * x[:, 1] - 0.5
    y = (rng.random(len(z)) < 1 / (1 + np.exp(-z))).astype(float)
    w = tr.fit_logistic(x, y)
    np.testing.assert_allclose(w, [1.5, 0.6, -0.5], atol=0.08)


def test_load_frameset_can_ignore_drones_the_depth_map_lost(tmp_path):
    from companion.frameset import DroneLabel, write_camera, write_frame
    from companion.types import camera_preset

    cam = camera_preset("zed-vga")
    write_camera(tmp_path, cam)
    d = np.zeros((cam.height, cam.width), np.float32)
    seg = np.zeros(d.shape, np.uint8)
    seen, lost = (100, 100, 130, 115), (300, 200, 330, 215)
    d[100:115, 100:130] = 6.0      # drone 1 has depth; drone 2's pixels have none
    seg[100:115, 100:130] = 1
    seg[200:215, 300:330] = 2
    write_frame(tmp_path, "000000", d, [DroneLabel(seen, (0.0, 0.0, 6.0)), DroneLabel(lost, (0.0, 0.0, 6.0))],
                seg=seg, extra={"ignore": [[0, 0, 5, 5]]})
    kept, _ = tr.load_frameset(tmp_path)
    assert len(kept[0].boxes) == 2 and kept[0].ignore == [(0.0, 0.0, 5.0, 5.0)]
    s, _ = tr.load_frameset(tmp_path, ignore_invisible=True)
    assert s[0].boxes == [tuple(map(float, seen))]
    assert s[0].ignore == [(0.0, 0.0, 5.0, 5.0), tuple(map(float, lost))]


def test_fattening_grows_the_nearer_surface_over_its_edges_and_into_holes():
    d = np.full((60, 80), 30.0, np.float32)
    d[20:30, 30:40] = 5.0  # a drone before a far wall
    d[:, :5] = 0.0  # no depth at the left edge
    d[2, 60] = 0.0  # one hole in the wall
    out = tr._fatten(d, np.random.default_rng(0), max_px=3)
    r = int(np.random.default_rng(0).integers(1, 4))
    assert np.all(out[20 - r:30 + r, 30 - r:40 + r] == 5.0)  # the drone grew r px on every side
    assert out[20 - r - 1, 35] == 30.0 and out[25, 40 + r] == 30.0  # and no further
    assert out[2, 60] == 30.0 and np.all(out[:, 5 + r:] > 0)  # holes next to depth fill
    assert np.all(out[:, :5 - r] == 0.0)  # holes wider than the reach stay holes


def test_fattening_off_draws_nothing():
    """fatten_p = 0 (every shipped recipe) draws no random number: augmentation is unchanged."""
    s = _sample()
    a = tr.augment(s, tr.TrainConfig(), np.random.default_rng(3))
    b = tr.augment(s, tr.TrainConfig(fatten_p=0.0, fatten_max_px=9), np.random.default_rng(3))
    assert np.array_equal(a[0], b[0]) and a[1:] == b[1:]


def test_an_exported_network_loads_back_exactly(tmp_path):
    """`load_folded_onnx` inverts the export (batch norms folded): the same outputs in eval mode,
    and frozen batch norms keep them through a forward pass in training mode."""
    torch = pytest.importorskip("torch")
    from models.net import DepthNet, Exported, freeze_batch_norms, load_folded_onnx

    torch.manual_seed(0)
    src = DepthNet(1, 8)
    with torch.no_grad():  # batch norms that are not the identity, as after training
        for m in src.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.2, 0.2)
    x = torch.rand(1, 1, 64, 96) * 4 - 0.5
    path = tmp_path / "n.onnx"
    # the exporter puts a module back in the mode it found it in: export the wrapper in eval mode
    torch.onnx.export(Exported(src).eval(), x, str(path), input_names=["input"],
                      output_names=["heat", "reg"], opset_version=17, dynamo=False)
    dst = DepthNet(1, 8)
    load_folded_onnx(dst, path)
    dst.train()
    freeze_batch_norms(dst)
    with torch.no_grad():
        want, got = Exported(src).eval()(x), Exported(dst)(x)
    for a, b in zip(want, got, strict=True):
        assert torch.allclose(a, b, atol=1e-5)


def test_a_folded_network_of_another_width_is_refused(tmp_path):
    torch = pytest.importorskip("torch")
    from models.net import DepthNet, Exported, load_folded_onnx

    path = tmp_path / "n.onnx"
    torch.onnx.export(Exported(DepthNet(1, 8)).eval(), torch.zeros(1, 1, 32, 32), str(path),
                      input_names=["input"], output_names=["heat", "reg"], opset_version=17, dynamo=False)
    with pytest.raises(ValueError, match="does not fit"):
        load_folded_onnx(DepthNet(1, 16), path)


def test_a_pasted_sky_fills_only_no_depth_pixels():
    d = np.zeros((40, 60), np.float32)
    d[25:, :] = 8.0  # ground
    d[10:14, 20:30] = 4.0  # a drone
    fields = np.zeros((2, 40, 60), np.float32)
    fields[:, ::3, ::2] = 18.0  # streaks everywhere, over the drone and the ground too
    before = d.copy()
    tr._paste_sky(d, fields, np.random.default_rng(0))
    assert np.array_equal(d[before > 0], before[before > 0])  # depth that was there stays
    assert set(np.unique(d[before == 0])) <= {0.0, 18.0} and (d == 18.0).any()
    with pytest.raises(ValueError, match="does not match"):
        tr._paste_sky(np.zeros((10, 10), np.float32), fields, np.random.default_rng(0))


def test_sky_fields_are_matched_skies_with_depth_and_repeat_per_seed():
    from companion.types import camera_preset

    cam = camera_preset("zed-vga").scaled(224, 126)
    a = tr.make_sky_fields(cam, 2, seed=3)
    assert a.shape == (2, 126, 224)
    assert np.all((a > 0).mean(axis=(1, 2)) >= 0.01)
    assert np.array_equal(a, tr.make_sky_fields(cam, 2, seed=3))


def test_sky_fields_off_draw_nothing():
    s = _sample()
    fields = np.full((1, *s.depth_u16.shape), 20.0, np.float32)
    a = tr.augment(s, tr.TrainConfig(), np.random.default_rng(3))
    b = tr.augment(s, tr.TrainConfig(sky_field_p=0.0), np.random.default_rng(3), fields)
    assert np.array_equal(a[0], b[0]) and a[1:] == b[1:]
