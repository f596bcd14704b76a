"""Torch-free parts of models.train_verifier: jittered boxes, candidate mining and the
combination fit. (Training the verifier needs torch and is not run in CI.)"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.detector import iou
from companion.detector_onnx import OnnxDetector
from companion.verifier import PATCH_CHANNELS, PATCH_PX, box_from_window, box_to_window, crop_window
from models import train_verifier as tv


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 600), st.integers(0, 330), st.integers(3, 120), st.integers(3, 60),
       st.integers(0, 10_000))
def test_jittered_boxes_overlap_their_drone_and_stay_in_the_image(x0, y0, w, h, seed):
    b = (x0, y0, min(672, x0 + w), min(376, y0 + h))
    j = tv._jitter_box(b, np.random.default_rng(seed), 0.15, 672, 376)
    if j is not None:
        assert iou(j, b) >= 0.5
        assert 0 <= j[0] < j[2] <= 672 and 0 <= j[1] < j[3] <= 376


def test_mining_labels_every_crop_and_targets_the_drone(tmp_path):
    from sitl.dataset import make_frameset

    make_frameset(tmp_path / "fs", frames=6, seed=5, progress=False)
    det = OnnxDetector(intra_op_threads=1, verifier=None)
    cfg = tv.VerifierConfig(passes=1)
    data = tv.mine([tmp_path / "fs"], det, cfg)
    n = len(data["iou"])
    assert n > 0 and data["patch"].shape == (n, PATCH_CHANNELS, PATCH_PX, PATCH_PX)
    assert data["box"].shape == (n, 4)
    assert np.all((data["iou"] >= 0) & (data["iou"] <= 1)) and np.all(np.isfinite(data["scalars"]))
    # the jittered boxes alone make positives in frames with drones; a positive's target is a
    # box inside (or near) its window
    pos = data["iou"] >= cfg.positive_iou
    assert pos.any()
    assert np.all(data["box"][pos] > -1.0) and np.all(data["box"][pos] < 2.0)
    assert np.all(data["box"][pos][:, 2] > data["box"][pos][:, 0])


def test_a_window_target_maps_back_to_the_drone_box():
    drone = (100, 50, 130, 62)
    cand = (104, 52, 128, 60)
    win = crop_window(cand)
    assert box_from_window(box_to_window(drone, win), win, 672, 376) == drone


def test_a_channel_count_the_crops_lack_is_refused(capsys):
    for bad in ("1", str(PATCH_CHANNELS + 1)):
        with pytest.raises(SystemExit):
            tv.main(["--channels", bad])
        assert "--channels must be" in capsys.readouterr().err


def test_a_member_count_below_one_is_refused(capsys):
    with pytest.raises(SystemExit):
        tv.main(["--members", "0"])
    assert "--members must be" in capsys.readouterr().err


def test_an_averaged_verifier_exports_the_mean_of_its_members(tmp_path):
    """Needs torch (the `train` extra): skipped in CI."""
    torch = pytest.importorskip("torch")
    from companion.verifier import N_SCALARS, Verifier

    rng = np.random.default_rng(0)
    n = 64
    data = {"patch": rng.normal(size=(n, PATCH_CHANNELS, PATCH_PX, PATCH_PX)).astype(np.float16),
            "scalars": rng.normal(size=(n, N_SCALARS)).astype(np.float32),
            "iou": rng.uniform(0, 1, n).astype(np.float32),
            "box": rng.uniform(0, 1, (n, 4)).astype(np.float32)}
    cfg = tv.VerifierConfig(epochs=2, batch=16, width=4, members=2)
    avg = tv.train_members(data, cfg)
    one = tv.train_members(data, tv.VerifierConfig(epochs=2, batch=16, width=4, seed=1))
    assert len(avg.members) == 2 and not hasattr(one, "members")  # one member: the plain net
    path = tmp_path / "v.onnx"
    tv.export(avg, path, {"combine": {"w_det": 1.0, "w_ver": 1.0, "b": 0.0}}, PATCH_PX)
    x, s = torch.from_numpy(data["patch"][:5].astype(np.float32)), torch.from_numpy(data["scalars"][:5])
    with torch.no_grad():
        want = torch.stack([m(x, s)[0] for m in avg.members]).mean(0).numpy()
        assert np.allclose(one(x, s)[0].numpy(), avg.members[1](x, s)[0].numpy(), atol=1e-6)  # seed + 1
    got = Verifier(path)._sess.run(["logit"], {"patch": x.numpy(), "scalars": s.numpy()})[0]
    assert np.allclose(got, want, atol=1e-5)


def test_the_combination_is_fitted_on_scored_verifier_boxes(tmp_path):
    """fit_combine scores the verifier's boxes of each validation frame (after NMS) and fits the
    map: the shipped verifier's own logit must come out informative (w_ver > 0)."""
    from companion.verifier import DEFAULT_VERIFIER
    from sitl.dataset import make_frameset

    make_frameset(tmp_path / "val", frames=40, seed=11, progress=False)
    det = OnnxDetector(intra_op_threads=1, verifier=None)
    comb = tv.fit_combine(det, DEFAULT_VERIFIER, [tmp_path / "val"], det.candidate_floor)
    assert comb["boxes"] > comb["true_positives"] > 0
    assert comb["w_ver"] > 0 and comb["w_det"] >= 0 and np.isfinite(comb["b"])
    assert comb["fitted_on"] == [str(tmp_path / "val")]


def test_the_mining_augmentation_follows_the_config(tmp_path, monkeypatch):
    """--appendage-p / --aniso-max reach the augmentation each mined frame gets (the defaults,
    0.5 and 1.5, are v8's)."""
    import models.train
    from sitl.dataset import make_frameset

    assert (tv.VerifierConfig.appendage_p, tv.VerifierConfig.aniso_max) == (0.5, 1.5)
    make_frameset(tmp_path / "fs", frames=2, seed=5, progress=False)
    seen = []
    real = models.train.augment

    def spy(sample, aug, rng):
        seen.append((aug.appendage_p, aug.aniso_max, aug.zoom_max))
        return real(sample, aug, rng)

    monkeypatch.setattr(models.train, "augment", spy)
    det = OnnxDetector(intra_op_threads=1, verifier=None)
    tv.mine([tmp_path / "fs"], det, tv.VerifierConfig(passes=1, appendage_p=1.0, aniso_max=2.0))
    assert seen == [(1.0, 2.0, 2.5)] * 2


def test_frames_left_without_depth_are_counted_not_sent_to_the_detector(tmp_path, monkeypatch, caplog):
    """An augmented frame with no usable depth (a zoomed crop of open sky) yields no candidates and
    one summary line, not a detector warning per frame; the other frames are mined as before."""
    import logging

    import models.train
    from sitl.dataset import make_frameset

    make_frameset(tmp_path / "fs", frames=2, seed=5, progress=False)
    real_augment, augmented = models.train.augment, []

    def second_frame_empty(sample, aug, rng):
        d, boxes, ignore = real_augment(sample, aug, rng)
        augmented.append(d)
        return (np.zeros_like(d) if len(augmented) == 2 else d), boxes, ignore

    monkeypatch.setattr(models.train, "augment", second_frame_empty)
    det = OnnxDetector(intra_op_threads=1, verifier=None)
    real_candidates, asked = det.candidates, []

    def candidates(frame, floor):
        asked.append(frame.seq)
        return real_candidates(frame, floor)

    monkeypatch.setattr(det, "candidates", candidates)
    with caplog.at_level(logging.INFO):
        tv.mine([tmp_path / "fs"], det, tv.VerifierConfig(passes=1))
    assert asked == [0]
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert any("1 of 2 augmented frames had no usable depth" in r.getMessage() for r in caplog.records)


def test_mining_in_worker_processes_gives_the_same_crops(tmp_path):
    """--workers N runs the detector in N processes; every random draw stays in the parent, in
    the same order, so the crops (and their order) are those of one process, to the bit."""
    from sitl.dataset import make_frameset

    make_frameset(tmp_path / "fs", frames=4, seed=5, progress=False)
    det = OnnxDetector(intra_op_threads=2, verifier=None)  # as make-model's: 2 threads, workers 1 each
    cfg = tv.VerifierConfig(passes=2)
    one = tv.mine([tmp_path / "fs"], det, cfg)
    two = tv.mine([tmp_path / "fs"], det, cfg, workers=2)
    assert set(one) == set(two) and len(one["iou"]) > 0
    for k in one:
        assert np.array_equal(one[k], two[k]), k


def test_a_worker_count_below_one_is_refused(capsys):
    with pytest.raises(SystemExit):
        tv.main(["--workers", "0"])
    assert "--workers must be" in capsys.readouterr().err


def _crops(n: int, channels: int = PATCH_CHANNELS, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {"patch": rng.random((n, channels, PATCH_PX, PATCH_PX)).astype(np.float16),
            "scalars": rng.random((n, 3)).astype(np.float32), "iou": rng.random(n).astype(np.float32),
            "box": rng.random((n, 4)).astype(np.float32)}


def test_added_crops_are_appended_in_order(tmp_path):
    a, b = _crops(5, seed=1), _crops(3, seed=2)
    np.savez(tmp_path / "b.npz", **b)
    out = tv._with_added(a, [tmp_path / "b.npz"], tv.VerifierConfig())
    for k in a:
        np.testing.assert_array_equal(out[k], np.concatenate([a[k], b[k]]))
    assert tv._with_added(a, [], tv.VerifierConfig()) is a


def test_added_crops_that_do_not_fit_are_refused_by_name(tmp_path):
    a = _crops(4)
    np.savez(tmp_path / "few.npz", **_crops(2, channels=1))
    np.savez(tmp_path / "keys.npz", patch=a["patch"])
    for name, match in (("missing.npz", "no such crops file"), ("few.npz", "crops of shape"),
                        ("keys.npz", "keys")):
        with pytest.raises(ValueError, match=f"{name}.*{match}|{match}"):
            tv._with_added(a, [tmp_path / name], tv.VerifierConfig(channels=2))


def test_mining_processes_build_their_detector_like_the_parents():
    """A worker's detector gets the parent's candidates settings and its execution providers
    (CUDA or TensorRT on a Jetson), not the CPU whatever the parent ran on."""
    det = OnnxDetector(intra_op_threads=1, verifier=None, scales=(1,), refine_boxes=False,
                       providers=("CUDAExecutionProvider", "CPUExecutionProvider"))
    args = tv.detector_args(det)
    assert args["providers"] == ("CUDAExecutionProvider", "CPUExecutionProvider")
    twin = OnnxDetector(**args, intra_op_threads=1, verifier=None)
    assert (twin.scales, twin.refine_boxes, twin.calibrated) == ((1,), False, True)
    assert twin.providers == det.providers
