"""Detector networks (torch; training only, the runtime uses the exported ONNX).

Both networks are fully convolutional and end in the same CenterNet-style head: one heat
channel (a logit; sigmoid is applied inside the exported graph) and four regression channels
(sub-cell dx, dy, log w, log h in input pixels), see models.encoding.GridSpec.

- `DepthNet`: small, designed for depth maps: stride 4 output (fine enough for a drone a
  few input pixels wide at 20 m), a cheap stride-16 context path with dilation, merged back
  by upsampling (a two-level feature pyramid).
- `TinyYoloV2`: the layer widths and pooling of the paper's Tiny YOLOv2 (16..1024 channels,
  five stride-2 max-pools, a stride-1 max-pool, two 1024-channel 3x3 convolutions), output
  stride 32, with our head so that only the architecture differs in the comparison.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn
from torch.nn import functional as F

ARCHS = ("depthnet", "tinyyolov2")


def conv_bn(c_in: int, c_out: int, stride: int = 1, dilation: int = 1, act: str = "relu") -> nn.Sequential:
    layers: list[nn.Module] = [
        nn.Conv2d(c_in, c_out, 3, stride=stride, padding=dilation, dilation=dilation, bias=False),
        nn.BatchNorm2d(c_out),
    ]
    layers.append(nn.ReLU(inplace=True) if act == "relu" else nn.LeakyReLU(0.1, inplace=True))
    return nn.Sequential(*layers)


class Head(nn.Module):
    """1 heat logit + 4 regression channels; heat bias starts at a 1 % prior (focal-loss habit)."""

    def __init__(self, c_in: int, c_mid: int):
        super().__init__()
        self.body = conv_bn(c_in, c_mid)
        self.out = nn.Conv2d(c_mid, 5, 1)
        nn.init.constant_(self.out.bias[:1], -4.6)
        nn.init.zeros_(self.out.bias[1:])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(self.body(x))


class DepthNet(nn.Module):
    """`fold` > 1 starts with space-to-depth (see models.encoding.fold): the stride and the
    padding multiple then count pixels of the unfolded input."""

    def __init__(self, c_in: int = 1, width: int = 16, fold: int = 1):
        super().__init__()
        w = width
        self.stride, self.multiple = 4 * fold, 16 * fold
        self.fold = nn.PixelUnshuffle(fold) if fold > 1 else nn.Identity()
        self.s2 = conv_bn(c_in * fold * fold, w, stride=2)
        self.s4 = nn.Sequential(conv_bn(w, w + w // 2, stride=2), conv_bn(w + w // 2, w + w // 2))
        self.s8 = nn.Sequential(conv_bn(w + w // 2, 2 * w, stride=2), conv_bn(2 * w, 2 * w))
        self.s16 = nn.Sequential(conv_bn(2 * w, 4 * w, stride=2), conv_bn(4 * w, 4 * w, dilation=2))
        self.lat8 = nn.Conv2d(2 * w, 2 * w, 1)
        self.top16 = nn.Conv2d(4 * w, 2 * w, 1)
        self.lat4 = nn.Conv2d(w + w // 2, 2 * w, 1)
        self.head = Head(2 * w, w)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        f4 = self.s4(self.s2(self.fold(x)))
        f8 = self.s8(f4)
        f16 = self.s16(f8)
        p8 = self.lat8(f8) + F.interpolate(self.top16(f16), scale_factor=2.0, mode="nearest")
        p4 = self.lat4(f4) + F.interpolate(p8, scale_factor=2.0, mode="nearest")
        return self.head(F.relu(p4))


def _conv_bn_pairs(net: nn.Module) -> list[tuple[nn.Conv2d, nn.BatchNorm2d]]:
    """Each 3x3 convolution of `conv_bn` with its batch norm, in module (= forward) order."""
    pairs = []
    for m in net.modules():
        if isinstance(m, nn.Sequential) and len(m) >= 2 and isinstance(m[0], nn.Conv2d) \
                and isinstance(m[1], nn.BatchNorm2d):
            pairs.append((m[0], m[1]))
    return pairs


def load_folded_onnx(net: nn.Module, path: Path) -> None:
    """Load the weights of an exported DepthNet (`Exported`, batch norms folded into the
    convolutions by the exporter) into `net`: each conv_bn convolution takes the folded weight,
    its batch norm becomes y = x + folded bias (unit scale, zero mean, unit variance), the 1x1
    convolutions their own weights. Exact in eval mode; keep the batch norms in eval mode while
    training (`freeze_batch_norms`), since batch statistics would change the function.
    Assumes the graph runs the folded convolutions in module order (checked by shape)."""
    import onnx
    from onnx import numpy_helper

    graph = onnx.load(str(path)).graph
    inits = {i.name: numpy_helper.to_array(i) for i in graph.initializer}
    for n in graph.node:  # equal tensors may be stored once: a constant, or another's identity
        if n.op_type == "Constant" and n.attribute and n.attribute[0].name == "value":
            inits[n.output[0]] = numpy_helper.to_array(n.attribute[0].t)
        elif n.op_type == "Identity" and n.input[0] in inits:
            inits[n.output[0]] = inits[n.input[0]]
    named = {k[len("net."):]: v for k, v in inits.items() if k.startswith("net.")}
    # the folded 3x3 convolutions, as the graph runs them (the exporter shares equal tensors
    # between nodes, so the initialisers alone do not say which layer holds which)
    folded = [(inits[n.input[1]], inits[n.input[2]]) for n in graph.node
              if n.op_type == "Conv" and not n.input[1].startswith("net.")]
    pairs = _conv_bn_pairs(net)
    if len(folded) != len(pairs):
        raise ValueError(f"{path}: {len(folded)} folded convolutions for {len(pairs)} conv-bn layers")
    state = net.state_dict()
    with torch.no_grad():
        for (conv, bn), (w, b) in zip(pairs, folded, strict=True):
            if tuple(w.shape) != tuple(conv.weight.shape) or tuple(b.shape) != (bn.num_features,):
                raise ValueError(f"{path}: folded weight {w.shape} does not fit {tuple(conv.weight.shape)}")
            conv.weight.copy_(torch.from_numpy(w.copy()))
            bn.weight.fill_(1.0)
            bn.bias.copy_(torch.from_numpy(b.copy()))
            bn.running_mean.zero_()
            bn.running_var.fill_(1.0 - bn.eps)
        for k, v in named.items():
            if k not in state or tuple(state[k].shape) != tuple(v.shape):
                raise ValueError(f"{path}: initialiser net.{k} does not fit the network")
            state[k].copy_(torch.from_numpy(v.copy()))


def freeze_batch_norms(net: nn.Module) -> None:
    """Every batch norm of `net` in eval mode (running statistics used and not updated); its
    scale and shift still learn."""
    for m in net.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.eval()


class TinyYoloV2(nn.Module):
    def __init__(self, c_in: int = 3, fold: int = 1):
        super().__init__()
        self.stride, self.multiple = 32 * fold, 32 * fold
        layers: list[nn.Module] = [nn.PixelUnshuffle(fold)] if fold > 1 else []
        c = c_in * fold * fold
        for i, c_out in enumerate((16, 32, 64, 128, 256, 512)):
            layers.append(conv_bn(c, c_out, act="leaky"))
            if i < 5:
                layers.append(nn.MaxPool2d(2, 2))
            else:
                # Darknet's size-2 stride-1 max-pool keeps the grid size.
                layers += [nn.ZeroPad2d((0, 1, 0, 1)), nn.MaxPool2d(2, 1)]
            c = c_out
        layers += [conv_bn(512, 1024, act="leaky"), conv_bn(1024, 1024, act="leaky")]
        self.body = nn.Sequential(*layers)
        self.head = nn.Conv2d(1024, 5, 1)
        nn.init.constant_(self.head.bias[:1], -4.6)
        nn.init.zeros_(self.head.bias[1:])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.body(x))


def build(arch: str, c_in: int, width: int = 16, fold: int = 1) -> nn.Module:
    if arch == "depthnet":
        return DepthNet(c_in, width, fold)
    if arch == "tinyyolov2":
        return TinyYoloV2(c_in, fold)
    raise ValueError(f"unknown arch {arch!r}; known: {', '.join(ARCHS)}")


class Exported(nn.Module):
    """What goes into the ONNX file: sigmoid on the heat channel, raw regression."""

    def __init__(self, net: nn.Module):
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        y = self.net(x)
        return torch.sigmoid(y[:, :1]), y[:, 1:]


def focal_loss(logits: torch.Tensor, heat: torch.Tensor, weight: torch.Tensor,
               alpha: float = 2.0, beta: float = 4.0) -> torch.Tensor:
    """CenterNet's penalty-reduced focal loss, normalised by the number of positives."""
    p = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    pos = (heat >= 1.0).float()
    neg = (1.0 - pos) * weight
    pos_loss = -torch.log(p) * (1 - p) ** alpha * pos
    neg_loss = -torch.log(1 - p) * p ** alpha * (1 - heat) ** beta * neg
    n_pos = pos.sum().clamp(min=1.0)
    return (pos_loss.sum() + neg_loss.sum()) / n_pos


def detection_loss(out: torch.Tensor, heat: torch.Tensor, reg: torch.Tensor, reg_mask: torch.Tensor,
                   weight: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
    """Focal heat loss + L1 on offsets and log sizes at the positive cells."""
    hm = focal_loss(out[:, 0], heat, weight)
    m = reg_mask.unsqueeze(1)
    n = reg_mask.sum().clamp(min=1.0)
    off = (F.l1_loss(out[:, 1:3] * m, reg[:, 0:2] * m, reduction="sum")) / n
    size = (F.l1_loss(out[:, 3:5] * m, reg[:, 2:4] * m, reduction="sum")) / n
    total = hm + off + 0.5 * size
    return total, {"heat": hm.item(), "off": off.item(), "size": size.item()}
