"""`companion eval-localizer`: scoring arithmetic, and the CLI end to end on a small frame-set
made with the renderer, the stereo noise model and companion.frameset.write_frame."""

from __future__ import annotations

import json

import numpy as np
import pytest

from companion.cli import main as cli_main
from companion.eval_localizer import MethodErrors, evaluate, main, summarize
from companion.frames import R_from_euler, cam_to_ned
from companion.frameset import DroneLabel, read_predictions, write_camera, write_frame
from companion.types import Pose, camera_preset
from sitl.drones import DroneInstance
from sitl.render import DepthRenderer
from sitl.scene import Ground
from sitl.stereo import StereoNoiseModel

CAM = camera_preset("zed-vga")
# (model, centre in the camera frame): against the sky and against the ground.
DRONES = [("quad", (-1.0, -1.2, 4.0)), ("x-quad", (2.0, -0.8, 8.0)), ("hex", (-3.0, 1.5, 12.0)),
          ("fpv", (0.5, 1.0, 3.0)), ("quad", (-2.9, 0.0, 3.0))]  # the last one cut by the border


@pytest.fixture(scope="module")
def frameset(tmp_path_factory):
    out = tmp_path_factory.mktemp("fs")
    rng = np.random.default_rng(42)
    renderer = DepthRenderer(CAM)
    pose = Pose(0, np.array([0.0, 0.0, -6.0]), np.eye(3))
    write_camera(out, CAM)
    for k, (model, p_cam) in enumerate(DRONES):
        drone = DroneInstance(model, cam_to_ned(CAM, pose, np.array(p_cam)), R_from_euler(0, 0, 0.3 * k))
        r = renderer.render((Ground(),), pose, drones=[drone])
        t = r.drones[0]
        depth = StereoNoiseModel().apply(r, CAM, rng)
        write_frame(out, f"{k:06d}", depth, [DroneLabel(t.bbox, tuple(t.center_cam_m), t.model)],
                    seg=r.seg)
    empty = StereoNoiseModel().apply(renderer.render((Ground(),), pose), CAM, rng)
    write_frame(out, f"{len(DRONES):06d}", empty, [])
    return out


def _last_json(capsys) -> dict:
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_summarize_bins_rms_and_max():
    e = MethodErrors()
    e.add(np.array([0.0, 0.0, 2.1]), np.array([0.0, 0.0, 2.0]))   # bin 0: dz 0.1
    e.add(np.array([0.0, 0.0, 3.7]), np.array([0.0, 0.0, 4.0]))   # bin 0: dz -0.3
    e.add(np.array([0.3, 0.4, 12.0]), np.array([0.0, 0.0, 12.0]))  # bin 2: 3D 0.5
    e.add(None, np.array([0.0, 0.0, 7.0]))                        # bin 1: missed
    s = summarize(e)
    b0, b1, b2, b3 = s["bins"]
    assert b0["count"] == 2 and b0["rms_z_m"] == pytest.approx(np.sqrt((0.01 + 0.09) / 2))
    assert b0["max_z_m"] == pytest.approx(0.3) and b0["bias_z_m"] == pytest.approx(-0.1)
    assert b0["rms_z_rel"] == pytest.approx(np.sqrt(((0.1 / 2) ** 2 + (0.3 / 4) ** 2) / 2))
    assert b1["count"] == 0 and b1["missed"] == 1 and b1["rms_z_m"] is None
    assert b2["rms_3d_m"] == pytest.approx(0.5) and b2["rms_z_m"] == pytest.approx(0.0)
    assert b3["count"] == 0 and s["all"]["count"] == 3 and s["all"]["missed"] == 1
    assert b0["nees_mean"] is None  # no covariance given


def test_nees_of_the_covariance():
    e = MethodErrors()
    cov = np.diag([0.01, 0.01, 0.04])
    e.add(np.array([0.1, 0.0, 2.2]), np.array([0.0, 0.0, 2.0]), cov)  # 1 + 1 = 2
    e.add(np.array([0.0, 0.0, 2.0]), np.array([0.0, 0.0, 3.0]), cov)  # 25: beyond chi2 99 %
    b0 = summarize(e)["bins"][0]
    assert b0["nees_mean"] == pytest.approx(13.5)
    assert b0["nees_over_chi2_99"] == pytest.approx(0.5)


def test_cli_all_methods_on_gt_boxes(frameset, capsys):
    assert main([str(frameset), "--method", "all", "--json"]) == 0
    report = _last_json(capsys)
    assert report["frames"] == 6 and report["drones"] == 5 and report["boxes_scored"] == 5
    assert set(report["methods"]) == {"min", "q1-mean", "q1-median", "cluster"}
    for m in report["methods"].values():
        assert [b["count"] for b in m["bins"]] == [3, 1, 1, 0]
    cluster, minimum = report["methods"]["cluster"]["all"], report["methods"]["min"]["all"]
    assert cluster["rms_z_m"] < minimum["rms_z_m"]
    assert cluster["rms_3d_m"] < 0.5  # 3-12 m drones, a few decimetres at most
    assert cluster["nees_mean"] > 0.0


def test_cli_table_and_subcommand_dispatch(frameset, capsys):
    assert cli_main(["eval-localizer", str(frameset), "--method", "q1-median"]) == 0
    out = capsys.readouterr().out
    assert "q1-median" in out and "rmsZ m" in out and "0-5" in out and "cluster" not in out


def test_cli_writes_predictions_with_centres(frameset, tmp_path, capsys):
    path = tmp_path / "pred.json"
    assert main([str(frameset), "--predictions", str(path), "--json"]) == 0
    preds = read_predictions(path)
    assert sorted(preds) == [f"{k:06d}" for k in range(6)]
    assert preds["000005"] == []
    for k, (_, p_cam) in enumerate(DRONES[:4]):
        [box] = preds[f"{k:06d}"]
        assert len(box["bbox"]) == 4 and box["confidence"] == 1.0
        assert np.linalg.norm(np.subtract(box["center_m"], p_cam)) < 0.6


def test_skip_truncated_leaves_out_the_border_drone(frameset, capsys):
    assert main([str(frameset), "--skip-truncated", "--json"]) == 0
    report = _last_json(capsys)
    assert report["truncated_skipped"] == 1 and report["boxes_scored"] == 4
    assert [b["count"] for b in report["methods"]["cluster"]["bins"]] == [2, 1, 1, 0]
    assert main([str(frameset), "--skip-truncated"]) == 0
    assert "1 truncated left out" in capsys.readouterr().out


def test_cli_with_detector_boxes(frameset, capsys):
    assert main([str(frameset), "--boxes", "detector", "--detector", "classical", "--json"]) == 0
    report = _last_json(capsys)
    assert report["boxes"] == "detector"
    assert 1 <= report["boxes_scored"] <= 5
    assert report["methods"]["cluster"]["all"]["count"] == report["boxes_scored"]


def test_bad_input_gives_a_clear_error(tmp_path, capsys):
    assert main([str(tmp_path / "nope")]) == 1
    assert "not a frame-set" in capsys.readouterr().err
    write_camera(tmp_path, CAM)
    assert main([str(tmp_path)]) == 1
    assert "no readable frames" in capsys.readouterr().err
    with pytest.raises(ValueError, match="needs a detector"):
        evaluate(tmp_path, boxes="detector")
