"""The trained depth-map drone detector: an onnxruntime session around the shipped model.

Assumes a model exported by models.train: one input (1 x C x H x W float32, H and W free),
outputs ``heat`` (1 x 1 x H/s x W/s, already a probability) and ``reg`` (1 x 4 x H/s x W/s),
and metadata naming the input encoding and the output stride (see models.encoding), plus
optionally a confidence calibration fitted on validation frames (models.train.calibrate). The
depth map is reduced by an integer factor chosen from the camera's focal length, so the model
sees drones at the scale it was trained at on any camera; boxes come back in the frame's own
pixels. No state between frames, no clock, no I/O after construction.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from companion.box_refine import refine_box, refined_box_bound
from companion.detector import logit, validate_frame
from companion.types import DepthFrame, Detection
from companion.verifier import DEFAULT_VERIFIER, Verifier
from models import encoding as enc

log = logging.getLogger(__name__)

# the trained network, float32: the source of the int8 file, and the one for GPU providers
FLOAT_MODEL = Path(__file__).resolve().parent.parent / "models" / "depthnet.onnx"
# the same network quantized to int8 (`companion quantize`, models/quantize.py): faster on CPUs
INT8_MODEL = FLOAT_MODEL.with_name("depthnet-int8.onnx")
SHIPPED_MODELS = (FLOAT_MODEL, INT8_MODEL)
CPU_PROVIDER = "CPUExecutionProvider"
# onnxruntime's CPU provider; e.g. "TensorrtExecutionProvider,CUDAExecutionProvider,CPUExecutionProvider"
# on a Jetson (`--providers`)
DEFAULT_PROVIDERS: tuple[str, ...] = (CPU_PROVIDER,)


def parse_providers(text: str) -> tuple[str, ...]:
    """`--providers` "A,B,C" -> ("A", "B", "C"); an empty list is an error."""
    names = tuple(p.strip() for p in text.split(",") if p.strip())
    if not names:
        raise argparse.ArgumentTypeError("--providers needs at least one execution provider name")
    return names


def default_model(providers: Sequence[str] = DEFAULT_PROVIDERS) -> Path:
    """The shipped network for these execution providers: the int8 one (faster on CPUs) when
    only the CPU provider is asked for and the file is there, else the float one (GPU providers
    run float; TensorRT would need symmetric int8 activations, which the int8 file does not have)."""
    cpu_only = all(p == CPU_PROVIDER for p in providers)
    return INT8_MODEL if cpu_only and INT8_MODEL.is_file() else FLOAT_MODEL


DEFAULT_MODEL = default_model()  # on CPU


def nms_keep(boxes: Sequence[tuple[int, int, int, int]], scores: Sequence[float], iou_threshold: float
             ) -> list[int]:
    """Indices NMS keeps, most confident first, with the semantics of
    `companion.detector.non_max_suppression` (keep the most confident, drop boxes overlapping a
    kept one by IoU >= threshold), vectorised: at the low floor an evaluation asks for (tens of
    boxes a frame) the pure-Python pairwise loop costs more than the network."""
    if len(boxes) <= 1:
        return list(range(len(boxes)))
    order = sorted(range(len(boxes)), key=lambda i: -scores[i])
    b = np.array([boxes[i] for i in order], dtype=np.float64)
    area = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    iw = np.maximum(np.minimum(b[:, None, 2], b[None, :, 2]) - np.maximum(b[:, None, 0], b[None, :, 0]), 0)
    ih = np.maximum(np.minimum(b[:, None, 3], b[None, :, 3]) - np.maximum(b[:, None, 1], b[None, :, 1]), 0)
    inter = iw * ih
    union = area[:, None] + area[None, :] - inter
    iou = np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)
    alive = np.ones(len(order), bool)
    kept = []
    for i in range(len(order)):
        if alive[i]:
            kept.append(order[i])
            alive &= iou[i] < iou_threshold
    return kept


def nms_boxes(boxes: list[tuple[tuple[int, int, int, int], float]], iou_threshold: float
              ) -> list[tuple[tuple[int, int, int, int], float]]:
    """`nms_keep` on (box, confidence) pairs: the kept pairs, most confident first."""
    return [boxes[i] for i in nms_keep([b for b, _ in boxes], [c for _, c in boxes], iou_threshold)]


# Lowest calibrated network confidence a box needs to be shown to the verifier at run time.
# 0.05 (session 7): faster than 0.02 at selection AP50 mean 0.441 against 0.450 with v6; 0.1
# lost more (0.427). models/HISTORY.md, "Session 7".
CANDIDATE_FLOOR = 0.05
# Lowest calibrated network confidence of a candidate inside a cue (a region where a tracked drone
# is predicted, companion.cues): a drone a streaky real-stereo sky hides from the network can still
# have a peak of ~0.004 there, which the verifier then passes (models/HISTORY.md, "Session 22").
# Chosen from that trace, not swept; alone it adds about 1 point of recall at 0.2 (session 24).
CUE_FLOOR = 0.002
# A cue that holds no reported box gets its best box from this share of the detector's confidence
# threshold up (0.1 at the loop's 0.2). On held-out-airframe SGBM frames with a cue at every drone
# (`bench/cued_recall.py`, sigma 0.5 m), recall at the loop's 0.2 went 32.2 -> 39.3 % (eval-sgbm)
# and 27.8 -> 35.5 % (sel23-sgbm) for 0.050 / 0.087 false positives per cue placed where no drone
# is (README, "Cued detection"); an earlier probe at 0.75 (0.15) gained about a third as much.
CUE_CONFIDENCE_RATIO = 0.5
# Lowest network confidence of the candidates a verifier is trained and its combination
# fitted on: below the run-time floor, so the verifier also learns from weak candidates.
MINING_FLOOR = 0.02
# Boxes of different scales overlapping this much are one candidate (the more confident).
DEDUPE_IOU = 0.7

# Box size (sqrt of area, px) at which a size-aware calibration's size term is zero.
SIZE_REF_PX = 30.0


def box_size_px(boxes: Sequence[tuple[int, int, int, int]]) -> np.ndarray:
    """Size of each (x0, y0, x1, y1) box as the calibration sees it: sqrt of its area, at least 1 px."""
    return np.sqrt([max(1, (b[2] - b[0]) * (b[3] - b[1])) for b in boxes])


def calibration_features(p: np.ndarray, size_px: np.ndarray, size_ref_px: float = SIZE_REF_PX
                         ) -> tuple[np.ndarray, np.ndarray]:
    """The calibration's inputs: logit of the heat peak (clipped to (1e-6, 1 - 1e-6)) and
    log(size / size_ref); one home for both, so the fit (models.train.calibrate) and its use
    here read a box the same way."""
    return logit(p), np.log(np.maximum(np.asarray(size_px, dtype=np.float64), 1.0) / size_ref_px)


def model_sha256(path: Path) -> str:
    """Identity of a network file: what a verifier records of the network it was mined on."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


class ModelError(RuntimeError):
    """The model file is missing, unreadable or not a detector this module understands."""


def session_options(threads: int, *, allow_spinning: bool = False):
    """The onnxruntime options of the detector's and the verifier's sessions: `threads` intra-op
    threads, one inter-op thread, warnings off. Idle pool threads sleep instead of spinning
    unless `allow_spinning` (onnxruntime's default): with two cores, a spinning thread starves
    the Python post-processing and the verifier that run between the network calls."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = int(threads)
    so.inter_op_num_threads = 1
    so.add_session_config_entry("session.intra_op.allow_spinning", "1" if allow_spinning else "0")
    so.log_severity_level = 3
    return so


def _session(path: Path, threads: int, providers: Sequence[str]):
    import onnxruntime as ort

    if not path.is_file():
        raise ModelError(f"detector model not found: {path}")
    so = session_options(threads)
    available = set(ort.get_available_providers())
    chosen = [p for p in providers if p in available]
    if not chosen:
        raise ModelError(f"none of the execution providers {list(providers)} is available "
                         f"(onnxruntime has {sorted(available)})")
    try:
        return ort.InferenceSession(str(path), so, providers=chosen)
    except Exception as e:  # onnxruntime raises its own exception types for a bad file
        raise ModelError(f"cannot load detector model {path}: {e}") from e


class OnnxDetector:
    """`companion.detector.Detector` backed by an ONNX model.

    `confidence` is the score a box needs to be reported; `nms_iou` the overlap at which the
    less confident of two boxes is dropped. With a `verifier` (companion.verifier; "auto": the
    shipped one for the shipped model, none for another; None: the network alone) every box
    the network scores at or above `candidate_floor` is re-scored and re-boxed from its depth
    crop before the threshold and NMS. `detect_cued` also takes regions where a box is expected
    (`companion.cues`): there candidates down to `cue_floor` reach the verifier and a box is
    reported from `cue_confidence` (default CUE_CONFIDENCE_RATIO of `confidence`). `providers`
    are onnxruntime execution providers in order of preference (e.g.
    ``("TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider")`` on a
    Jetson); unavailable ones are skipped. `model_path` None:
    the shipped network for those providers (`default_model`).
    """

    def __init__(self, model_path: str | Path | None = None, *, confidence: float = 0.7,
                 nms_iou: float = 0.5, intra_op_threads: int = 2,
                 providers: Sequence[str] = DEFAULT_PROVIDERS, max_boxes: int = 50,
                 calibrated: bool = True, scales: Sequence[int] = (1, 2), refine_boxes: bool = True,
                 verifier: str | Path | None = "auto", candidate_floor: float = CANDIDATE_FLOOR,
                 dedupe_iou: float = DEDUPE_IOU, cue_floor: float = CUE_FLOOR,
                 cue_confidence: float | None = None):
        self.model_path = Path(model_path) if model_path is not None else default_model(providers)
        self.confidence = float(confidence)
        self.nms_iou = float(nms_iou)
        self.max_boxes = int(max_boxes)
        if not scales or any(int(k) < 1 for k in scales):
            raise ValueError(f"scales must be positive integers, got {scales!r}")
        self.scales = tuple(int(k) for k in scales)
        self.refine_boxes = bool(refine_boxes)
        self.providers = tuple(providers)  # as asked for; the session skips unavailable ones
        self._sess = _session(self.model_path, intra_op_threads, providers)
        meta = self._sess.get_modelmeta().custom_metadata_map
        try:
            self.encoding = meta["encoding"]
            self.stride = int(meta["stride"])
            self.multiple = int(meta["multiple"])
            self.reference_fx_px = float(meta.get("reference_fx_px", enc.REFERENCE_FX_PX))
            enc.channels(self.encoding)
        except (KeyError, ValueError) as e:
            raise ModelError(f"{self.model_path}: model metadata lacks or has a bad "
                             f"encoding/stride/multiple ({e})") from e
        inputs = self._sess.get_inputs()
        if len(inputs) != 1 or len(self._sess.get_outputs()) != 2:
            raise ModelError(f"{self.model_path}: expected 1 input and 2 outputs (heat, reg)")
        self._input = inputs[0].name
        self.metadata = dict(meta)
        self._cal = self._calibration(meta) if calibrated else None
        self.candidate_floor = float(candidate_floor)
        self.dedupe_iou = float(dedupe_iou)
        self.cue_floor = float(cue_floor)
        # the threshold of a box centred in a cue (`detect_cued`); None: CUE_CONFIDENCE_RATIO of `confidence`
        self.cue_confidence = float(self.confidence * CUE_CONFIDENCE_RATIO if cue_confidence is None
                                    else cue_confidence)
        if verifier == "auto":  # the shipped verifier was trained on the shipped network's boxes
            shipped = self.model_path.resolve() in {m.resolve() for m in SHIPPED_MODELS}
            verifier = DEFAULT_VERIFIER if shipped else None
        # as many threads as the network: it runs after the network, when they are free again, and
        # even a batch of two crops runs faster on two (0.24 -> 0.17 ms; six: 0.66 -> 0.40 ms)
        self.verifier = (Verifier(verifier, threads=intra_op_threads, providers=providers)
                         if verifier is not None else None)
        if self.verifier is not None:
            self._check_pairing()

    def _check_pairing(self) -> None:
        """Warn when the verifier was mined on another network's candidates (its metadata holds
        that network's sha256): it still runs, but its combination was fitted for that network.
        A quantized network pairs with the verifier of the float network it was made from (its
        `quantized_from_sha256`)."""
        want = self.verifier.metadata.get("detector_sha256")
        if want is None:
            return
        if want not in (model_sha256(self.model_path), self.metadata.get("quantized_from_sha256")):
            log.warning("verifier %s was trained on the candidates of another network (%s), not %s; "
                        "its scores may be miscalibrated", self.verifier.path,
                        self.verifier.metadata.get("detector", "?"), self.model_path)

    @property
    def calibrated(self) -> bool:
        """Whether confidences go through the model's calibration (asked for, and present)."""
        return self._cal is not None

    def _calibration(self, meta: dict) -> tuple[float, float, float, float] | None:
        """(a, b, c, size_ref_px) of the model's calibration; c = 0 for a score-only one."""
        if "calibration" not in meta:
            return None
        try:
            cal = json.loads(meta["calibration"])
            a, b = float(cal["a"]), float(cal["b"])
            c, ref = float(cal.get("c_log_size", 0.0)), float(cal.get("size_ref_px", SIZE_REF_PX))
        except (ValueError, KeyError, TypeError, AttributeError) as e:
            raise ModelError(f"{self.model_path}: bad calibration metadata ({e})") from e
        if not (np.isfinite(a) and np.isfinite(b) and np.isfinite(c) and a > 0 and ref > 0):
            raise ModelError(f"{self.model_path}: calibration must be increasing in the score, got a={a}")
        return a, b, c, ref

    def calibrate(self, p: np.ndarray, size_px: np.ndarray | float | None = None) -> np.ndarray:
        """Heat peak -> confidence: sigmoid(a logit(p) + c log(size / size_ref) + b) from the
        model's metadata, `size_px` being the box's sqrt(area) (identity when the model has no
        calibration). Increasing in p for every size. With c != 0 and no size, the size term is left
        out (the reference size)."""
        if self._cal is None:
            return p
        a, b, c, ref = self._cal
        logit, log_size = calibration_features(p, 1.0 if size_px is None else size_px, ref)
        z = a * logit + b
        if c != 0.0 and size_px is not None:
            z = z + c * log_size
        return 1.0 / (1.0 + np.exp(-z))

    def _raw_floor(self, floor: float, image_wh: tuple[int, int]) -> float:
        """The lowest heat peak that can still reach `floor` once calibrated, at any box size."""
        if self._cal is None or floor <= 0.0:
            return floor
        a, b, c, ref = self._cal
        size = float(np.sqrt(image_wh[0] * image_wh[1])) if c > 0 else 1.0
        boost = c * np.log(size / ref)
        return float(1.0 / (1.0 + np.exp(-((logit(floor) - b - boost) / a))))

    def pool_for(self, fx_px: float) -> int:
        return max(1, int(round(fx_px / self.reference_fx_px)))

    def raw(self, frame: DepthFrame, scale: int = 1, inv: np.ndarray | None = None
            ) -> tuple[np.ndarray, np.ndarray, enc.GridSpec]:
        """Network outputs for a frame already validated: heat (Hg x Wg), reg (4 x Hg x Wg).
        `scale` > 1 reduces the input that much more, so a drone too near (too many pixels)
        for the trained scale looks like one at `scale` times the range. `inv`: the frame's
        `models.encoding.inverse_depth`, if already computed (see `models.encoding.encode`)."""
        pool = self.pool_for(frame.camera.fx) * int(scale)
        x = enc.encode(frame.depth_m, self.encoding, pool, self.multiple, inv)[None]
        heat, reg = self._sess.run(None, {self._input: x})
        grid = enc.GridSpec(pool=enc.input_pool(self.encoding, pool), stride=self.stride)
        return heat[0, 0], reg[0], grid

    def candidates(self, frame: DepthFrame, floor: float,
                   cues: Sequence[tuple[int, int, int, int]] = (), cue_floor: float = CUE_FLOOR
                   ) -> list[tuple[tuple[int, int, int, int], float]]:
        """The network's boxes (all scales, refined, calibrated) at or above `floor`, before the
        verifier and NMS; [] (logged) for a bad frame. Inside `cues` (pixel regions where a box
        is expected) the heat is searched again down to `cue_floor`: the best peak there becomes
        a candidate even when it is too weak for `floor` (`cue_cells`)."""
        why = validate_frame(frame)
        if why is not None:
            log.warning("onnx detector skipped frame %d: %s", frame.seq, why)
            return []
        wh = (frame.camera.width, frame.camera.height)
        cue_floor = min(floor, cue_floor)
        raw_floor, raw_cue_floor = self._raw_floor(floor, wh), self._raw_floor(cue_floor, wh)
        boxes: list[tuple[tuple[int, int, int, int], float]] = []
        floors: list[float] = []  # each box's own floor: `cue_floor` for one found inside a cue
        # the inverse-depth encodings share one full-resolution inverse depth over the scales
        inv = enc.inverse_depth(frame.depth_m) if self.encoding in ("inv1", "invs2d") else None
        for scale in self.scales:
            heat, reg, grid = self.raw(frame, scale, inv)
            found = enc.decode_heatmap(heat, reg, grid, raw_floor, wh, self.max_boxes)
            cued = (enc.decode_heatmap(np.where(cue_cells(heat.shape, grid, cues), heat, 0.0), reg,
                                       grid, raw_cue_floor, wh, self.max_boxes) if cues else [])
            in_cue, in_found = set(cued), set(found)
            # a masked peak at or above `floor` that the whole heat did not have sits beside one
            # that it did (the mask's edge cut it off): that one is already a candidate
            weak = [bc for bc in cued if bc not in in_found and bc[1] < raw_floor]
            boxes += found + weak
            floors += [cue_floor if bc in in_cue else floor for bc in found] + [cue_floor] * len(weak)
        if len(self.scales) > 1 and self.dedupe_iou < 1.0:
            # the scales see one drone twice: refine (and verify) one of two near-identical boxes
            keep = nms_keep([b for b, _ in boxes], [c for _, c in boxes], self.dedupe_iou)
            boxes, floors = [boxes[i] for i in keep], [floors[i] for i in keep]
        if self.refine_boxes:
            keep = self._may_reach(boxes, np.asarray(floors), wh)
            boxes, floors = [boxes[i] for i in keep], [floors[i] for i in keep]
            boxes = [(refine_box(frame.depth_m, b, frame.camera), c) for b, c in boxes]
        if self._cal is not None and boxes:
            # calibrated on the final (refined) box: its size is one of the calibration's inputs
            conf = self.calibrate(np.array([c for _, c in boxes]), box_size_px([b for b, _ in boxes]))
            boxes = [(b, float(q)) for (b, _), q, f in zip(boxes, conf, floors, strict=True) if q >= f]
        return boxes

    def _may_reach(self, boxes: list[tuple[tuple[int, int, int, int], float]], floors: np.ndarray,
                   image_wh: tuple[int, int]) -> list[int]:
        """Indices of the boxes that can still reach their floor once refined and calibrated:
        each is scored at the refined size most favourable to it (the largest `refine_box` can
        give when the calibration rewards size, the box itself otherwise), so dropping the others
        before refining them changes no output; it saves most of the refinement's time."""
        if self._cal is None or not boxes:
            return list(range(len(boxes)))
        c_size = self._cal[2]
        best = [refined_box_bound(b, *image_wh) if c_size > 0 else b for b, _ in boxes]
        conf = self.calibrate(np.array([c for _, c in boxes]), box_size_px(best))
        return [int(i) for i in np.flatnonzero(conf >= floors)]

    def detect_all(self, frame: DepthFrame, floor: float,
                   cues: Sequence[tuple[int, int, int, int]] = ()) -> list[Detection]:
        """Every box at or above `floor` after the verifier and NMS (for threshold sweeps).

        With a verifier, only candidates at or above `candidate_floor` are shown to it, whatever
        `floor` is, so a sweep scores at every threshold what `detect` reports at it; inside
        `cues`, candidates down to `cue_floor` are shown to it too (without a verifier, cues
        change nothing here)."""
        if self.verifier is None:
            boxes = self.candidates(frame, floor)
        else:
            boxes = self.candidates(frame, self.candidate_floor, cues, self.cue_floor)
            if boxes:
                conf, fitted = self.verifier.rescore(frame.depth_m, [b for b, _ in boxes],
                                                     np.array([c for _, c in boxes]), frame.camera)
                boxes = [(b, float(q)) for b, q in zip(fitted, conf, strict=True) if q >= floor]
        return [Detection(bbox=b, confidence=c) for b, c in nms_boxes(boxes, self.nms_iou)]

    def detect(self, frame: DepthFrame) -> list[Detection]:
        return self.detect_all(frame, self.confidence)

    def detect_cued(self, frame: DepthFrame, cues: Sequence[tuple[int, int, int, int]]
                    ) -> list[Detection]:
        """`detect`, plus what a cue adds (`companion.detector.CuedDetector`): inside `cues` the
        network's peaks down to `cue_floor` are shown to the verifier, and a cue that holds no
        reported box gets its most confident box from `cue_confidence` up (`cued_report`).
        Outside the cues the output is `detect`'s (the lower floor only adds less confident
        boxes, which suppress no more confident one in NMS)."""
        if not cues:
            return self.detect(frame)
        low = min(self.confidence, self.cue_confidence)
        return cued_report(self.detect_all(frame, low, cues), cues, self.confidence, self.cue_confidence)


def centred_in(bbox: tuple[int, int, int, int], regions: Sequence[tuple[int, int, int, int]]) -> bool:
    """Whether the centre of `bbox` lies inside one of `regions` (x1, y1 exclusive)."""
    cx, cy = (bbox[0] + bbox[2]) / 2.0, (bbox[1] + bbox[3]) / 2.0
    return any(r[0] <= cx < r[2] and r[1] <= cy < r[3] for r in regions)


def cued_report(dets: Sequence[Detection], cues: Sequence[tuple[int, int, int, int]], confidence: float,
                cue_confidence: float) -> list[Detection]:
    """The boxes reported at `confidence`, plus, for each cue none of them is centred in, the
    most confident box centred in it at `cue_confidence` or above: a cue re-finds the drone the
    detector missed, one box a cue, and never adds a second box to a drone already reported
    (two boxes on one drone would start a second track). Most confident first."""
    out = [d for d in dets if d.confidence >= confidence]
    for cue in cues:
        if any(centred_in(d.bbox, [cue]) for d in out):
            continue
        weaker = [d for d in dets
                  if cue_confidence <= d.confidence < confidence and centred_in(d.bbox, [cue])]
        if weaker:
            out.append(max(weaker, key=lambda d: d.confidence))
    return sorted(out, key=lambda d: -d.confidence)


def cue_cells(shape: tuple[int, int], grid: enc.GridSpec, cues: Sequence[tuple[int, int, int, int]]
              ) -> np.ndarray:
    """Boolean grid (`shape` cells) true in every cell whose pixels overlap one of `cues`
    ((x0, y0, x1, y1) full-resolution pixels, x1 and y1 exclusive)."""
    inside = np.zeros(shape, bool)
    s = grid.pool * grid.stride
    for x0, y0, x1, y1 in cues:
        c0, r0 = max(0, int(x0) // s), max(0, int(y0) // s)
        c1, r1 = min(shape[1], -(-int(x1) // s)), min(shape[0], -(-int(y1) // s))
        if c1 > c0 and r1 > r0:
            inside[r0:r1, c0:c1] = True
    return inside
