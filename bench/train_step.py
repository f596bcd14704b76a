"""Milliseconds per training step of the two trained nets, NCHW against channels-last (NHWC).

Times, in one process on the same synthetic inputs and thread count, forward + backward +
AdamW step of
- the detector network (`models.net.build`, `models.train.TrainConfig`'s arch, encoding and
  width) on the two batch shapes `models.train.train` uses: a batch of crops and a quarter as
  many whole ZED VGA frames, at the network's 2 x 2 input reduction;
- the verifier (`models.train_verifier.build_net`, `VerifierConfig`'s width) on a batch of its
  training batch size,
in both memory formats, the formats alternated step by step so that a change in the
machine's speed hits both alike. Batch making (augmentation) is not timed: it is the same in
both. Inputs are random: the arithmetic per step does not depend on the values.

Prints one JSON object as the last line: median and p90 ms per step for each net, shape and
format, and the NCHW / NHWC ratio of the medians.
Usage: python bench/train_step.py [--steps 30] [--threads 2]
Needs the `train` extra (torch).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from models import encoding as enc  # noqa: E402
from models.train import TrainConfig  # noqa: E402
from models.train_verifier import VerifierConfig  # noqa: E402

FORMATS = ("nchw", "nhwc")


def _step_fn(net, make_inputs: Callable, loss_fn: Callable, memory_format) -> Callable[[], None]:
    """One training step (forward, backward, AdamW) of `net` in `memory_format`."""
    import torch

    net = net.to(memory_format=memory_format).train()
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3)
    inputs = make_inputs(memory_format)

    def step() -> None:
        loss = loss_fn(net(*inputs))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return step


def _detector_case(batch: int, h_px: int, w_px: int):
    """(net builder, inputs maker, loss) for the detector network on `batch` frames of h x w image px."""
    import torch

    from models.net import build

    pool = 2  # ZED VGA's input reduction (models/MODEL_CARD.md, "Input encoding")
    channels = enc.channels(TRAIN.encoding)

    def make_net():
        torch.manual_seed(0)
        return build(TRAIN.arch, channels, TRAIN.width, enc.fold(TRAIN.encoding))

    # padded to the network's multiple, as models.encoding.encode pads a frame
    shape = (batch, channels, *enc.input_shape(h_px, w_px, pool, make_net().multiple))

    def make_inputs(fmt):
        return (torch.rand(*shape, generator=torch.Generator().manual_seed(1)).contiguous(memory_format=fmt),)

    def loss(out):
        return sum(o.float().square().mean() for o in out)
    return make_net, make_inputs, loss


def _verifier_case(batch: int):
    import torch

    from companion.verifier import N_SCALARS, PATCH_CHANNELS, PATCH_PX
    from models.train_verifier import build_net

    def make_net():
        torch.manual_seed(0)
        return build_net(VerifierConfig.width, PATCH_CHANNELS)

    def make_inputs(fmt):
        g = torch.Generator().manual_seed(1)
        patch = torch.rand(batch, PATCH_CHANNELS, PATCH_PX, PATCH_PX, generator=g)
        return patch.contiguous(memory_format=fmt), torch.rand(batch, N_SCALARS, generator=g)

    def loss(out):
        return out[0].square().mean() + out[1].abs().mean()
    return make_net, make_inputs, loss


TRAIN = TrainConfig()
_FRAMES = max(1, TRAIN.batch // 4)  # models.train.train's whole-frame batches
CASES = {f"detector_crops_{TRAIN.batch}x{TRAIN.crop_h}x{TRAIN.crop_w}":
         lambda: _detector_case(TRAIN.batch, TRAIN.crop_h, TRAIN.crop_w),
         f"detector_frames_{_FRAMES}x376x672": lambda: _detector_case(_FRAMES, 376, 672),
         f"verifier_crops_{VerifierConfig.batch}": lambda: _verifier_case(VerifierConfig.batch)}


def time_case(name: str, steps: int, warmup: int = 3) -> dict:
    """Median / p90 ms a step in each format, alternated, and their ratio."""
    import torch

    make_net, make_inputs, loss = CASES[name]()
    fmts = {"nchw": torch.contiguous_format, "nhwc": torch.channels_last}
    fns = {k: _step_fn(make_net(), make_inputs, loss, f) for k, f in fmts.items()}
    ms: dict[str, list[float]] = {k: [] for k in FORMATS}
    for i in range(warmup + steps):
        for k in FORMATS:
            t0 = time.perf_counter()
            fns[k]()
            if i >= warmup:
                ms[k].append(1e3 * (time.perf_counter() - t0))
    out = {k: {"median": round(float(np.median(v)), 2), "p90": round(float(np.percentile(v, 90)), 2)}
           for k, v in ms.items()}
    out["ratio_nchw_over_nhwc"] = round(out["nchw"]["median"] / out["nhwc"]["median"], 3)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=30, help="timed steps per format and case")
    p.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    p.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    args = p.parse_args(argv)
    if args.steps < 1:
        p.error("--steps must be at least 1")
    import torch

    torch.set_num_threads(args.threads)
    result = {"threads": args.threads, "steps": args.steps, "torch": torch.__version__,
              "cases_ms": {name: time_case(name, args.steps) for name in args.cases}}
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
