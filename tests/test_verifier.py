"""The second-stage box verifier (companion.verifier) and its use in OnnxDetector."""

from __future__ import annotations

import numpy as np
import pytest
from bench_scripts import load_bench
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.detector import iou
from companion.detector_onnx import DEFAULT_MODEL, FLOAT_MODEL, ModelError, OnnxDetector
from companion.types import DepthFrame, camera_preset
from companion.verifier import (
    DEFAULT_VERIFIER,
    N_SCALARS,
    PATCH_CHANNELS,
    PATCH_PX,
    Verifier,
    box_from_window,
    box_to_window,
    combine,
    crop_features,
    crop_window,
    scale_box,
)

CAM = camera_preset("zed-vga")


def _scene(z_obj=8.0, z_bg=20.0, box=(300, 180, 320, 190)):
    d = np.full((CAM.height, CAM.width), z_bg, np.float32)
    x0, y0, x1, y1 = box
    d[y0:y1, x0:x1] = z_obj
    return d


def test_object_at_its_own_depth_reads_one_and_background_reads_its_ratio():
    patch, scalars = crop_features(_scene(), (300, 180, 320, 190), CAM)
    assert patch.shape == (PATCH_CHANNELS, PATCH_PX, PATCH_PX) and scalars.shape == (N_SCALARS,)
    c = PATCH_PX // 2
    assert patch[0, c, c] == pytest.approx(1.0, abs=1e-3)          # the object
    assert patch[0, 1, 1] == pytest.approx(8.0 / 20.0, abs=1e-3)   # the background behind it
    assert np.all(patch[1] == 1.0)                                  # all valid, all inside
    assert scalars[0] == pytest.approx(np.log(0.8), abs=1e-3)
    assert scalars[1] == pytest.approx(1.0) and scalars[2] == 0.0
    assert patch[2, c, c] == pytest.approx(0.0, abs=1e-3)          # relief: at the object's depth
    assert patch[2, 1, 1] == pytest.approx(1.0)                     # 12 m behind a 0.57 m box: clipped


def _dome(z_m: float, box: tuple[int, int, int, int], z_bg: float = 40.0) -> np.ndarray:
    """A sphere filling `box` (its depth rising to the limb) in front of a far wall."""
    d = np.full((CAM.height, CAM.width), z_bg, np.float32)
    x0, y0, x1, y1 = box
    r_px = (x1 - x0) / 2
    r_m = r_px * z_m / CAM.fx
    yy, xx = np.mgrid[y0:y1, x0:x1]
    rho = np.hypot(xx + 0.5 - (x0 + x1) / 2, yy + 0.5 - (y0 + y1) / 2) / r_px
    inside = rho < 1
    d[y0:y1, x0:x1] = np.where(inside, z_m + r_m * (1 - np.sqrt(np.clip(1 - rho**2, 0, 1))), z_bg)
    return d


def test_relief_tells_a_dome_from_a_flat_disc_at_any_range():
    """Channel 0 barely moves across a sphere's face; the relief channel spans it, and reads the
    same for the same sphere twice as far and half as big."""
    near_box, far_box = (276, 148, 356, 228), (296, 168, 336, 208)
    near, _ = crop_features(_dome(5.0, near_box), near_box, CAM)
    far, _ = crop_features(_dome(10.0, far_box), far_box, CAM)
    flat = _dome(5.0, near_box)
    flat[(flat < 39.0)] = 5.0
    disc, _ = crop_features(flat, near_box, CAM)
    c, ring = PATCH_PX // 2, PATCH_PX // 2 + PATCH_PX // 4 - 2   # centre and inside the limb
    assert near[0, c, c] - near[0, c, ring] < 0.15                  # inverse depth: a few hundredths
    assert near[2, c, ring] - near[2, c, c] > 0.15                  # relief: the limb lies behind
    assert abs(disc[2, c, ring] - disc[2, c, c]) < 0.02             # a flat disc has none
    assert np.abs(near[2] - far[2]).mean() < 0.05                   # scale-normalised


def test_crop_is_scale_normalised():
    """The same object twice as far and half the size gives (nearly) the same patch."""
    near, _ = crop_features(_scene(5.0, 12.0, (280, 160, 320, 180)), (280, 160, 320, 180), CAM)
    far, _ = crop_features(_scene(10.0, 24.0, (290, 165, 310, 175)), (290, 165, 310, 175), CAM)
    assert np.abs(near - far).mean() < 0.02


def test_outside_the_image_and_missing_depth_are_marked():
    d = _scene(box=(0, 100, 10, 110))
    d[100:105, 0:10] = 0.0  # half the object without depth
    patch, scalars = crop_features(d, (0, 100, 10, 110), CAM)
    assert patch[1, PATCH_PX // 2, 0] == -1.0      # left of the image
    assert patch[2, PATCH_PX // 2, 0] == 1.0       # no relief there: "far behind"
    assert scalars[2] == 1.0                       # touches the edge
    assert scalars[1] == pytest.approx(0.5)


@settings(max_examples=60, deadline=None)
@given(st.integers(-30, 700), st.integers(-30, 400), st.integers(1, 200), st.integers(1, 200),
       st.sampled_from([0.0, np.nan, np.inf, 5.0]))
def test_any_box_gives_finite_features(x0, y0, w, h, fill):
    d = _scene()
    d[::7, ::5] = fill
    patch, scalars = crop_features(d, (x0, y0, x0 + w, y0 + h), CAM)
    assert patch.shape == (PATCH_CHANNELS, PATCH_PX, PATCH_PX)
    assert np.all(np.isfinite(patch)) and np.all(np.isfinite(scalars))
    assert np.all(np.abs(patch[2]) <= 1.0 + 1e-5)  # resampling may round past the clip


def test_combination_rises_with_both_scores():
    conf = np.linspace(0.05, 0.95, 10)
    assert np.all(np.diff(combine(conf, np.zeros(10), 1.0, 0.5, -0.2)) > 0)
    assert np.all(np.diff(combine(np.full(10, 0.3), np.linspace(-3, 3, 10), 1.0, 0.5, -0.2)) > 0)


def test_missing_verifier_names_the_path(tmp_path):
    with pytest.raises(ModelError, match="nothere.onnx"):
        Verifier(tmp_path / "nothere.onnx")
    with pytest.raises(ModelError, match="nothere.onnx"):
        OnnxDetector(DEFAULT_MODEL, verifier=tmp_path / "nothere.onnx")


def test_a_detector_model_is_not_a_verifier():
    with pytest.raises(ModelError, match="patch"):
        Verifier(DEFAULT_MODEL)


def test_window_round_trip():
    box = (300, 180, 320, 190)
    win = crop_window(box)
    assert win[2] == 40 and box_from_window(box_to_window(box, win), win, CAM.width, CAM.height) == box
    assert box_from_window(np.array([-1.0, -1.0, -0.5, -0.5]), win, 100, 100) is None
    assert box_from_window(np.array([0.0, 0.0, 9.0, 9.0]), win, 320, 200) == (290, 165, 320, 200)


def test_shipped_verifier_scores_and_reboxes_and_is_used_only_with_the_shipped_model(tmp_path):
    ver = Verifier(DEFAULT_VERIFIER)
    boxes = [(300, 180, 320, 190), (0, 0, 40, 40)]
    q, out = ver.rescore(_scene(), boxes, np.array([0.5, 0.5]), CAM)
    assert q.shape == (2,) and np.all((q > 0) & (q < 1)) and len(out) == 2
    assert all(0 <= b[0] < b[2] <= CAM.width and 0 <= b[1] < b[3] <= CAM.height for b in out)
    # a clean object against a far background: the re-boxed box stays on it
    assert iou(out[0], boxes[0]) > 0.5
    assert OnnxDetector(DEFAULT_MODEL, intra_op_threads=1).verifier is not None
    assert OnnxDetector(DEFAULT_MODEL, intra_op_threads=1, verifier=None).verifier is None
    other = tmp_path / "copy.onnx"
    other.write_bytes(DEFAULT_MODEL.read_bytes())
    assert OnnxDetector(other, intra_op_threads=1).verifier is None


def test_verifier_changes_scores_not_the_interface():
    frame = DepthFrame(t_ns=0, depth_m=_scene(), camera=CAM)
    with_v = OnnxDetector(DEFAULT_MODEL, intra_op_threads=1)
    dets = with_v.detect_all(frame, 0.05)
    assert all(0.05 <= d.confidence <= 1.0 for d in dets)
    assert with_v.detect(frame) == with_v.detect(frame)


def test_the_shipped_pair_matches_and_another_network_is_warned_about(caplog):
    import hashlib

    with caplog.at_level("WARNING", logger="companion.detector_onnx"):
        det = OnnxDetector(intra_op_threads=1)
    float_sha = hashlib.sha256(FLOAT_MODEL.read_bytes()).hexdigest()
    assert det.verifier.metadata["detector_sha256"] == float_sha  # mined on the float network
    if det.model_path != FLOAT_MODEL:  # the int8 default, made from it
        assert det.metadata["quantized_from_sha256"] == float_sha
    assert "another network" not in caplog.text
    det.verifier.metadata["detector_sha256"] = "0" * 64  # as if mined on another network
    with caplog.at_level("WARNING", logger="companion.detector_onnx"):
        det._check_pairing()
    assert "another network" in caplog.text


def test_a_sweep_scores_what_detect_reports_at_each_threshold():
    """detect_all's low floor must not widen the verifier's candidates past the run-time floor,
    or eval-detector would score a detector the companion does not run."""
    det = OnnxDetector(DEFAULT_MODEL, intra_op_threads=1)
    frame = DepthFrame(t_ns=0, depth_m=_scene(), camera=CAM)
    floors: list[float] = []
    network_boxes = det.candidates
    det.candidates = lambda f, floor, *cue: floors.append(floor) or network_boxes(f, floor, *cue)
    swept = det.detect_all(frame, 0.01)
    assert floors == [det.candidate_floor]
    for t in (det.candidate_floor, 0.3, 0.7):
        det.confidence = t
        assert det.detect(frame) == [d for d in swept if d.confidence >= t]


def test_a_two_channel_verifier_is_given_the_first_two_channels():
    """Verifiers of sessions 4-7 take channels 0-1 of crop_features; the slice reaches them."""
    ver = Verifier(DEFAULT_VERIFIER)
    seen = []

    class TwoChannelSession:
        def run(self, _outputs, feeds):
            seen.append(feeds["patch"])
            n = len(feeds["patch"])
            return np.zeros((n, 1), np.float32), np.tile(np.float32([0.25, 0.25, 0.75, 0.75]), (n, 1))

    ver._sess, ver.channels, ver.flip_average, ver.scales = TwoChannelSession(), 2, False, (1.0,)
    box = (300, 180, 320, 190)
    logit, out = ver.run(_scene(), [box], CAM)
    full, _ = crop_features(_scene(), box, CAM)
    assert seen[0].shape == (1, 2, PATCH_PX, PATCH_PX) and seen[0].flags["C_CONTIGUOUS"]
    np.testing.assert_array_equal(seen[0][0], full[:2])
    frac = np.float32([0.25, 0.25, 0.75, 0.75])
    assert out == [box_from_window(frac, crop_window(box), CAM.width, CAM.height)] and logit.tolist() == [0.0]


def test_a_flip_averaged_verifier_scores_a_crop_and_its_mirror_alike():
    """With `flip_average`, the logit and box are the mean over the crop and its mirror: the
    same logit for a scene and its mirror image, and mirrored boxes (crops up to resampling)."""
    ver = Verifier(DEFAULT_VERIFIER)
    assert ver.flip_average is True  # the shipped verifier (v8) asks for it
    rng = np.random.default_rng(3)
    depth = _scene(box=(300, 180, 324, 192))
    depth[182:186, 318:330] = 7.0  # an asymmetric arm
    depth += rng.uniform(0, 0.05, depth.shape).astype(np.float32)
    box = (296, 178, 332, 194)
    mirrored = (CAM.width - box[2], box[1], CAM.width - box[0], box[3])
    l1, b1 = ver.run(depth, [box], CAM)
    l2, b2 = ver.run(np.ascontiguousarray(depth[:, ::-1]), [mirrored], CAM)
    assert l1[0] == pytest.approx(l2[0], abs=1e-3)
    want = (CAM.width - b2[0][2], b2[0][1], CAM.width - b2[0][0], b2[0][3])
    assert max(abs(a - b) for a, b in zip(b1[0], want, strict=True)) <= 1
    plain = Verifier(DEFAULT_VERIFIER)
    plain.flip_average = False
    la, _ = plain.run(depth, [box], CAM)
    lb, _ = plain.run(np.ascontiguousarray(depth[:, ::-1]), [mirrored], CAM)
    assert abs(la[0] - lb[0]) > 0.1  # without it, the net itself is not mirror-symmetric
    assert l1[0] == pytest.approx((la[0] + lb[0]) / 2, abs=1e-3)


def test_a_bad_flip_average_entry_is_refused(tmp_path):
    onnx = pytest.importorskip("onnx")
    for bad in ("yes", "1", "{"):
        model = onnx.load(str(DEFAULT_VERIFIER))
        p = model.metadata_props.add()
        p.key, p.value = "flip_average", bad
        path = tmp_path / "v.onnx"
        onnx.save(model, str(path))
        with pytest.raises(ModelError, match="flip_average"):
            Verifier(path)


@given(x0=st.integers(-20, 600), y0=st.integers(-20, 300), w=st.integers(1, 120), h=st.integers(1, 80),
       k=st.floats(0.25, 4))
def test_a_scaled_box_keeps_its_centre_and_scales_its_sides(x0, y0, w, h, k):
    box = (x0, y0, x0 + w, y0 + h)
    assert scale_box(box, 1.0) == box
    s = scale_box(box, k)
    assert abs((s[0] + s[2]) / 2 - (x0 + w / 2)) <= 0.5 and abs((s[1] + s[3]) / 2 - (y0 + h / 2)) <= 0.5
    tol = 1 + 1e-9  # each side rounds by at most half a pixel; k * w itself rounds in float
    assert abs((s[2] - s[0]) - k * w) <= tol and abs((s[3] - s[1]) - k * h) <= tol


def test_a_scale_averaged_verifier_means_its_views():
    """With `scale_average`, a candidate's logit is the mean of the logits of its box scaled by
    each factor, and its box the mean of their boxes (up to rounding)."""
    rng = np.random.default_rng(4)
    noise = rng.uniform(0, 0.05, (CAM.height, CAM.width)).astype(np.float32)
    depth = _scene(box=(300, 180, 324, 192)) + noise
    boxes = [(296, 178, 330, 194), (100, 100, 120, 112)]
    ver = Verifier(DEFAULT_VERIFIER)
    ver.scales = (0.75, 1.0, 1.3)
    logit, out = ver.run(depth, boxes, CAM)
    one = Verifier(DEFAULT_VERIFIER)
    one.scales = (1.0,)
    per_view = [one.run(depth, [scale_box(b, k) for b in boxes], CAM) for k in ver.scales]
    np.testing.assert_allclose(logit, np.mean([v[0] for v in per_view], axis=0), atol=1e-5)
    for i, b in enumerate(out):
        mean_px = np.mean([v[1][i] for v in per_view], axis=0)
        assert np.all(np.abs(np.asarray(b) - mean_px) <= 1.0)
    assert not np.allclose(logit, one.run(depth, boxes, CAM)[0], atol=1e-3)  # the views differ


def _with_scale_average(tmp_path, value: str | None):
    """The shipped verifier saved with metadata 'scale_average' set to `value` (None: absent)."""
    onnx = pytest.importorskip("onnx")
    model = onnx.load(str(DEFAULT_VERIFIER))
    kept = [q for q in model.metadata_props if q.key != "scale_average"]
    del model.metadata_props[:]
    model.metadata_props.extend(kept)
    if value is not None:
        p = model.metadata_props.add()
        p.key, p.value = "scale_average", value
    path = tmp_path / "v.onnx"
    onnx.save(model, str(path))
    return path


def test_a_verifier_without_scale_average_reads_one_scale_and_a_bad_entry_is_refused(tmp_path):
    assert Verifier(_with_scale_average(tmp_path, None)).scales == (1.0,)
    assert Verifier(_with_scale_average(tmp_path, "[0.75, 1, 1.3]")).scales == (0.75, 1.0, 1.3)
    too_many = "[1, 2, 3, 4, 0.5, 0.6, 0.7, 0.8, 0.9]"
    for bad in ("[]", "[0.1]", "[1, 1]", "1", "{", '["a"]', "[true]", too_many):
        with pytest.raises(ModelError, match="scale_average"):
            Verifier(_with_scale_average(tmp_path, bad))


def test_the_verifier_runs_on_the_detector_threads_and_they_do_not_change_its_output(tmp_path):
    from companion.frameset import iter_frames, read_camera
    from sitl.dataset import make_frameset

    make_frameset(tmp_path / "fs", frames=8, seed=12, progress=False)
    camera, _ = read_camera(tmp_path / "fs")
    one, two = OnnxDetector(intra_op_threads=1), OnnxDetector(intra_op_threads=2)
    assert two.verifier._sess.get_session_options().intra_op_num_threads == 2
    boxes = 0
    for k, f in enumerate(iter_frames(tmp_path / "fs")):
        frame = DepthFrame(t_ns=k, depth_m=f.depth_m, camera=camera, seq=k)
        got = one.detect_all(frame, 0.05)
        assert got == two.detect_all(frame, 0.05)
        boxes += len(got)
    assert boxes > 0  # the frames give the verifier something to score


def _cluttered(seed: int, camera) -> np.ndarray:
    """Depth with blobs at drone ranges over a sloping background, holes and bad values."""
    rng = np.random.default_rng(seed)
    yy = np.arange(camera.height, dtype=np.float32)[:, None]
    d = np.broadcast_to(30.0 - 25.0 * yy / camera.height, (camera.height, camera.width)).copy()
    d += rng.normal(0, 0.05, d.shape).astype(np.float32)
    for _ in range(6):
        cx, cy = int(rng.integers(camera.width)), int(rng.integers(camera.height))
        r = int(rng.integers(2, 120))
        d[max(0, cy - r):cy + r, max(0, cx - r):cx + r] = rng.uniform(0.5, 19)
    d[rng.random(d.shape) < 0.1] = 0.0
    d[rng.random(d.shape) < 0.01] = np.nan
    return d


@settings(max_examples=80, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(-200, 700), st.integers(-200, 400), st.integers(1, 700),
       st.integers(1, 400), st.sampled_from(["zed-vga", "zed-hd720"]))
def test_crops_are_the_plain_forms_numbers(seed, x0, y0, w, h, preset):
    """Windows up to LARGE_WINDOW_PATCHES patch sides: the very numbers the shipped verifier was
    trained on; larger ones (resampled from the image part alone) equal to float32 rounding."""
    from companion.verifier import LARGE_WINDOW_PATCHES

    cam = camera_preset(preset)
    d = _cluttered(seed, cam)
    box = (x0, y0, x0 + w, y0 + h)
    patch, scalars = crop_features(d, box, cam)
    bench = load_bench("box_stages")
    with bench.plain_stages():  # its reference depth by one full sort, too
        want_patch, want_scalars = bench.crop_features_plain(d, box, cam)
    assert np.array_equal(scalars, want_scalars)
    if crop_window(box)[2] <= LARGE_WINDOW_PATCHES * PATCH_PX:
        assert np.array_equal(patch, want_patch)
    else:
        np.testing.assert_allclose(patch, want_patch, rtol=0, atol=1e-4)  # float32 sums of 1e4 px


@pytest.mark.parametrize("patch_px", [16, 24, 32])
def test_one_three_channel_area_resize_is_three_one_channel_ones(patch_px):
    """What crop_features' whole-window path relies on, for every window side it resamples."""
    import cv2

    from companion.verifier import LARGE_WINDOW_PATCHES, _area_resample

    rng = np.random.default_rng(patch_px)
    for n in range(12, LARGE_WINDOW_PATCHES * patch_px + 1):
        window = (rng.random((n, n, 3), dtype=np.float32) * 4 - 1).astype(np.float32)
        each = np.stack([cv2.resize(np.ascontiguousarray(window[..., c]), (patch_px, patch_px),
                                    interpolation=cv2.INTER_AREA) for c in range(3)], axis=-1)
        assert np.array_equal(_area_resample(window, patch_px), each), n
