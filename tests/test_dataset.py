"""Frame-set generation (sitl.dataset) and `companion dataset make|import|export`."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from companion import dataset_cli
from companion.frameset import frame_names, iter_frames, read_camera, write_camera, write_frame
from companion.types import camera_preset
from sitl import dataset as ds
from sitl.render import DepthRenderer


@pytest.fixture(scope="module")
def renderer():
    return DepthRenderer(camera_preset("zed-vga"))


def test_same_seed_same_frame_other_seed_other_frame(renderer):
    a = ds.sample_frame(np.random.default_rng([7, 3]), renderer, ("quad",))
    b = ds.sample_frame(np.random.default_rng([7, 3]), renderer, ("quad",))
    c = ds.sample_frame(np.random.default_rng([8, 3]), renderer, ("quad",))
    np.testing.assert_array_equal(a.depth_m, b.depth_m)
    assert a.drones == b.drones and a.extra == b.extra
    assert not np.array_equal(a.depth_m, c.depth_m)


def test_labels_agree_with_segmentation_and_policy(renderer):
    seen_drones = seen_neg = 0
    for i in range(12):
        f = ds.sample_frame(np.random.default_rng([11, i]), renderer, ("quad", "hex"))
        assert f.depth_m.dtype == np.float32 and f.depth_m.shape == (376, 672)
        assert np.count_nonzero(f.depth_m) >= ds.MIN_VALID_FRACTION * f.depth_m.size
        assert f.extra["scene"] in ds.SCENE_KINDS
        for k, lab in enumerate(f.drones, start=1):
            ys, xs = np.nonzero(f.seg == k)
            assert (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1) == lab.bbox
            assert len(xs) >= ds.MIN_VISIBLE_PX
            assert 0 < lab.center_m[2] <= 25.0 and lab.model in ("quad", "hex")
        seen_drones += len(f.drones)
        seen_neg += not f.drones
    assert seen_drones > 0 and seen_neg > 0


def test_make_frameset_is_resumable_and_readable(tmp_path):
    out = tmp_path / "set"
    ds.make_frameset(out, frames=3, seed=5, progress=False)
    first = (out / "frames" / "000001.depth.png").read_bytes()
    (out / "frames" / "000002.json").unlink()  # an interrupted frame
    ds.make_frameset(out, frames=4, seed=5, progress=False)
    assert frame_names(out) == ["000000", "000001", "000002", "000003"]
    assert (out / "frames" / "000001.depth.png").read_bytes() == first
    cam, unit = read_camera(out)
    assert (cam.width, cam.height, unit) == (672, 376, 0.001)
    assert len(list(iter_frames(out))) == 4


def test_workers_write_the_same_files_as_one_process(tmp_path):
    ds.make_frameset(tmp_path / "one", frames=6, seed=9, progress=False)
    ds.make_frameset(tmp_path / "two", frames=6, seed=9, progress=False, workers=2)
    a, b = tmp_path / "one" / "frames", tmp_path / "two" / "frames"
    names = sorted(p.name for p in a.iterdir())
    assert names == sorted(p.name for p in b.iterdir())
    assert all((a / n).read_bytes() == (b / n).read_bytes() for n in names)
    with pytest.raises(ValueError, match="workers"):
        ds.make_frameset(tmp_path / "bad", frames=1, seed=1, progress=False, workers=0)


def test_unknown_model_fails_early(tmp_path):
    with pytest.raises(ValueError, match="unknown drone model"):
        ds.make_frameset(tmp_path, frames=1, seed=1, models=["blimp"], progress=False)


def test_cli_make(tmp_path, capsys):
    rc = dataset_cli.main(["make", str(tmp_path / "m"), "--frames", "2", "--seed", "3",
                           "--models", "hex", "--camera", "d435", "--no-progress"])
    assert rc == 0
    assert json.loads(capsys.readouterr().out)["frames"] == 2
    assert read_camera(tmp_path / "m")[0].width == 848


def _airsim_like(src, cam, n=2):
    (src / "depth").mkdir(parents=True)
    (src / "seg").mkdir()
    for i in range(n):
        depth = np.full((cam.height, cam.width), 40.0, np.float32)
        seg = np.zeros((cam.height, cam.width, 3), np.uint8)
        depth[50:60, 100:130] = 8.0
        seg[50:60, 100:130] = (0, 0, 255)  # BGR of RGB (255, 0, 0)
        depth[200:203, 400:410] = 16.0
        seg[200:203, 400:410] = (0, 0, 255)
        seg[300, 300] = (0, 0, 255)  # a 1-pixel speck: below --min-px
        np.save(src / "depth" / f"img_{i}.npy", depth)
        cv2.imwrite(str(src / "seg" / f"img_{i}.png"), seg)
    (src / "depth" / "broken.npy").write_bytes(b"not numpy")


def test_cli_import_boxes_from_segmentation(tmp_path, caplog):
    cam = camera_preset("zed-vga")
    _airsim_like(tmp_path / "src", cam)
    rc = dataset_cli.main(["import", str(tmp_path / "src"), str(tmp_path / "out"), "--camera", "zed-vga",
                           "--drone-colors", "255,0,0", "--model", "airsim-quad"])
    assert rc == 0
    frames = list(iter_frames(tmp_path / "out"))
    assert len(frames) == 2  # the broken file is skipped with a logged reason
    boxes = sorted(d.bbox for d in frames[0].drones)
    assert boxes == [(100, 50, 130, 60), (400, 200, 410, 203)]
    near = next(d for d in frames[0].drones if d.bbox == (100, 50, 130, 60))
    assert near.center_m[2] == pytest.approx(8.0, abs=0.01) and near.model == "airsim-quad"
    x_expected = (114.5 - cam.cx) / cam.fx * 8.0
    assert near.center_m[0] == pytest.approx(x_expected, abs=0.02)


def test_cli_import_needs_both_folders(tmp_path, capsys):
    assert dataset_cli.main(["import", str(tmp_path), str(tmp_path / "o"), "--camera", "zed-vga"]) == 2
    assert "depth/ and seg/" in capsys.readouterr().err


def test_pfm_reader_roundtrip(tmp_path):
    a = np.arange(12, dtype=np.float32).reshape(3, 4)
    p = tmp_path / "d.pfm"
    p.write_bytes(b"Pf\n4 3\n-1.0\n" + np.flipud(a).astype("<f4").tobytes())
    np.testing.assert_array_equal(dataset_cli.read_pfm(p), a)
    p.write_bytes(b"PF\n4 3\n-1.0\n")
    with pytest.raises(ValueError):
        dataset_cli.read_pfm(p)


def test_cli_export_yolo(tmp_path):
    from companion.frameset import DroneLabel

    cam = camera_preset("zed-vga")
    write_camera(tmp_path / "s", cam)
    write_frame(tmp_path / "s", "000000", np.full((376, 672), 5.0, np.float32),
                [DroneLabel((100, 50, 130, 60), (0, 0, 8), "quad")])
    write_frame(tmp_path / "s", "000001", np.full((376, 672), 5.0, np.float32), [])
    assert dataset_cli.main(["export", str(tmp_path / "s"), str(tmp_path / "y"), "--yolo"]) == 0
    rows = (tmp_path / "y" / "labels" / "000000.txt").read_text().split()
    assert rows[0] == "0" and float(rows[1]) == pytest.approx(115 / 672, abs=1e-6)
    assert float(rows[4]) == pytest.approx(10 / 376, abs=1e-6)
    assert (tmp_path / "y" / "labels" / "000001.txt").read_text() == ""
    img = cv2.imread(str(tmp_path / "y" / "images" / "000000.png"))
    assert img.shape == (376, 672, 3) and int(img[0, 0, 0]) == round(5.0 * 255 / 20.0)


def test_frames_hold_only_the_distractor_kinds_asked_for(tmp_path, capsys):
    rc = dataset_cli.main(["make", str(tmp_path / "d"), "--frames", "12", "--seed", "4", "--no-progress",
                           "--distractors", "lamp", "disc"])
    assert rc == 0
    kinds = {k for f in iter_frames(tmp_path / "d") for k in f.extra.get("distractors", [])}
    assert kinds and kinds <= {"lamp", "disc"}
    capsys.readouterr()
    assert dataset_cli.main(["make", str(tmp_path / "e"), "--frames", "1", "--seed", "4",
                             "--distractors", "ufo"]) == 2
    assert "unknown distractor kinds ['ufo']" in capsys.readouterr().err


def test_quad_varied_draws_variants_labelled_quad(tmp_path, capsys):
    rc = dataset_cli.main(["make", str(tmp_path / "v"), "--frames", "12", "--seed", "5", "--no-progress",
                           "--models", "quad-varied"])
    assert rc == 0
    frames = list(iter_frames(tmp_path / "v"))
    drawn = [m for f in frames for m in f.extra["models"]]
    assert drawn and all(m.startswith("quad~") for m in drawn) and len(set(drawn)) > 1
    assert {d.model for f in frames for d in f.drones} == {"quad"}


def test_wide_airframes_draw_variants_labelled_by_family(tmp_path):
    from sitl.airframe_families import WIDE_FAMILIES, wide_airframe

    rc = dataset_cli.main(["make", str(tmp_path / "w"), "--frames", "12", "--seed", "5", "--no-progress",
                           "--models", "wide-airframes", "quad"])
    assert rc == 0
    frames = list(iter_frames(tmp_path / "w"))
    drawn = [m for f in frames for m in f.extra["models"]]
    assert any(m.startswith("wide~") for m in drawn) and "quad" in drawn
    labels = {d.model for f in frames for d in f.drones}
    assert labels <= set(WIDE_FAMILIES) | {"quad"} and labels & set(WIDE_FAMILIES)
    families = {wide_airframe(int(m[5:]))[0] for m in drawn if m.startswith("wide~")}
    assert labels - {"quad"} <= families


def test_the_two_wide_ranges_draw_disjoint_variants(tmp_path):
    from sitl.airframe_families import WIDE_RANGES

    for name, (lo, hi) in WIDE_RANGES.items():
        rc = dataset_cli.main(["make", str(tmp_path / name), "--frames", "10", "--seed", "7", "--no-progress",
                               "--models", name])
        assert rc == 0
        drawn = [int(m[5:]) for f in iter_frames(tmp_path / name) for m in f.extra["models"]]
        assert drawn and all(lo <= k < hi for k in drawn)
