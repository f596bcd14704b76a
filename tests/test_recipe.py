"""models.recipe (`companion make-model`): its commands parse as the real trainers', its stages
run in order, write the pair together and are skipped on a rerun. The trainers themselves
need torch; here they are stand-ins that write the shipped files."""

from __future__ import annotations

import json
import shutil
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from companion.frameset import write_camera, write_frame
from companion.types import CameraModel
from models import quantize, recipe, train, train_verifier

SHIPPED = Path(__file__).resolve().parents[1] / "models"


def _frames(dir_: Path, n: int) -> None:
    """A frame-set of `n` empty 64 x 48 frames."""
    write_camera(dir_, CameraModel("tiny", 64, 48, 30.0, 30.0, 32.0, 24.0, 0.12))
    for k in range(n):
        write_frame(dir_, f"{k:06d}", np.full((48, 64), 5.0, np.float32), [])


def test_network_and_verifier_commands_parse_as_the_trainers_do(tmp_path):
    net = train._parser().parse_args(recipe.network_args(tmp_path, tmp_path / "n.onnx", tmp_path / "n.ckpt",
                                                         1234, 1))
    assert net.steps == 1234 and net.ignore_invisible and net.extra_share == 0.5
    sgbm = [tmp_path / n for n in ("train-sgbm", "train-sgbm-5", "train-sgbm-6")]
    assert net.data == tmp_path / "train" and net.extra_data == sgbm
    assert net.val == tmp_path / "val" and net.checkpoint == tmp_path / "n.ckpt"
    ver = train_verifier._parser().parse_args(
        recipe.verifier_args(tmp_path, tmp_path / "n.onnx", tmp_path / "v.onnx", tmp_path / "c.npz", 1, 2))
    assert ver.detector == tmp_path / "n.onnx" and ver.cache == tmp_path / "c.npz"
    wide = [tmp_path / n for n in ("train-wide", "train-wide-sgbm", "train-wide-2", "train-wide-2-sgbm")]
    assert ver.data == [tmp_path / "train", *sgbm, *wide, tmp_path / "train-quad-3"]
    assert ver.val == [tmp_path / "val", tmp_path / "val-sgbm"] and ver.ignore_invisible
    assert ver.members == 1 and ver.seed == 0 and ver.box_weight == 5.0 and ver.flip_average
    assert ver.workers == 2
    q_argv = recipe.quantize_args(tmp_path, tmp_path / "n.onnx", tmp_path / "q.onnx")
    q = quantize._parser().parse_args(q_argv)
    assert q.model == tmp_path / "n.onnx" and q.out == tmp_path / "q.onnx" and q.frames == 60
    assert q.data == [tmp_path / "train", tmp_path / "train-sgbm"] and q.method == "entropy"


def test_done_checks_read_the_last_step_of_each_stage(tmp_path):
    assert recipe._network_done(SHIPPED / "depthnet.onnx")  # calibrated
    assert recipe._int8_done(SHIPPED / "depthnet-int8.onnx", SHIPPED / "depthnet.onnx")  # made from it
    assert not recipe._int8_done(SHIPPED / "depthnet-int8.onnx", SHIPPED / "verifier.onnx")
    assert not recipe._int8_done(tmp_path / "missing.onnx", SHIPPED / "depthnet.onnx")
    assert recipe._verifier_done(SHIPPED / "verifier.onnx")  # combination fitted, flip_average
    assert not recipe._verifier_done(SHIPPED / "depthnet.onnx")
    assert not recipe._network_done(tmp_path / "missing.onnx")
    _frames(tmp_path / "fs", 3)
    assert recipe._frameset_done(tmp_path / "fs", 3) and not recipe._frameset_done(tmp_path / "fs", 4)


def test_make_model_runs_every_stage_once_and_ships_the_pair(tmp_path, monkeypatch):
    calls: list[str] = []
    specs = tuple(recipe.FramesetSpec(s.name, 2, s.seed, s.depth, s.models, s.distractors)
                  for s in recipe.FRAMESETS)
    monkeypatch.setattr(recipe, "FRAMESETS", specs)

    def fake_make(dir_, *, frames, seed, depth_source, models=None, distractors=None, **_):
        calls.append(f"data {Path(dir_).name} {seed} {depth_source}" + (f" {models[0]}" if models else ""))
        assert models is None or distractors is not None  # every other airframe set has the boards
        _frames(Path(dir_), frames)

    def fake_trainer(name: str, shipped: str):
        def main(argv):
            calls.append(name)
            out = Path(argv[argv.index("--out") + 1])
            shutil.copy(SHIPPED / shipped, out)
            return 0
        return main

    monkeypatch.setattr("sitl.dataset.make_frameset", fake_make)
    monkeypatch.setattr(train, "main", fake_trainer("network", "depthnet.onnx"))
    monkeypatch.setattr(train_verifier, "main", fake_trainer("verifier", "verifier.onnx"))
    monkeypatch.setattr(quantize, "main", fake_trainer("int8", "depthnet-int8.onnx"))
    if "torch" not in sys.modules:
        monkeypatch.setitem(sys.modules, "torch", types.ModuleType("torch"))
    argv = ["--data-dir", str(tmp_path / "data"), "--out-dir", str(tmp_path / "out"),
            "--work-dir", str(tmp_path / "work"), "--steps", "10"]
    assert recipe.main(argv) == 0
    assert calls == ["data train 1 model", "data val 2 model", "data train-sgbm 3 sgbm",
                     "data val-sgbm 4 sgbm", "data train-sgbm-5 5 sgbm", "data train-sgbm-6 6 sgbm",
                     "data train-wide 62 model wide-airframes",
                     "data train-wide-sgbm 63 sgbm wide-airframes",
                     "data train-wide-2 74 model wide-airframes-more",
                     "data train-wide-2-sgbm 75 sgbm wide-airframes-more",
                     "data train-quad-3 76 model", "network", "verifier", "int8"]
    for name in ("depthnet.onnx", "depthnet-int8.onnx", "verifier.onnx"):
        assert (tmp_path / "out" / name).read_bytes() == (SHIPPED / name).read_bytes()
    rec = json.loads((tmp_path / "out" / "recipe.json").read_text())
    assert [s["status"] for s in rec["stages"]] == ["made"] * 11 + ["trained"] * 3
    assert rec["stages"][13]["command"].startswith("companion quantize --model ")
    assert "--steps 10" in rec["stages"][11]["command"]
    assert rec["stages"][6]["command"].endswith("--models wide-airframes --distractors bird ball pole wire "
                                                "branch balloon kite panel panel panel --workers 2")
    assert " --seed 76 --depth model --distractors bird " in rec["stages"][10]["command"]  # quad + boards
    calls.clear()
    assert recipe.main(argv) == 0  # a rerun finds every stage done
    assert calls == []
    rec = json.loads((tmp_path / "out" / "recipe.json").read_text())
    assert {s["status"] for s in rec["stages"]} == {"reused"}


def test_make_model_without_torch_says_what_to_install(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "torch", None)  # import torch -> ImportError
    assert recipe.main(["--out-dir", str(tmp_path)]) == 2
    assert "pip install -e '.[train]'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        recipe._parser().parse_args(["--steps", "x"])


def test_a_verifier_without_the_flip_mark_is_not_done(tmp_path):
    onnx = pytest.importorskip("onnx")
    model = onnx.load(str(SHIPPED / "verifier.onnx"))
    kept = [p for p in model.metadata_props if p.key != "flip_average"]
    del model.metadata_props[:]
    model.metadata_props.extend(kept)
    onnx.save(model, str(tmp_path / "v.onnx"))
    assert not recipe._verifier_done(tmp_path / "v.onnx")
