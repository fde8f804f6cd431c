"""Dasnet in torch: ResNet backbone, 3-level FPN (C3-C5), ASPP (dilations 1, 2, 4) and per level an
instance branch (box + confidence, class, SPRNet-style single-pixel mask).

Tensors: images are float32 (B, 3, S, S), RGB, already normalised (see ``DasnetExport`` for the uint8
graph). Per level l (stride 8, 16, 32) the raw head gives
  box (B, 5, H_l, W_l): objectness logit, tx, ty, tw, th
  cls (B, C, H_l, W_l): class logits
  mask (B, M*M, H_l, W_l): mask logits of an M x M grid spanning the box, from that pixel's vector alone.
Decoding (YOLOv5 style, bounded): cx = (gx + 2 sigmoid(tx) - 0.5) * stride, w = anchor * (2 sigmoid(tw))^2.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F  # noqa: N812  (the torch idiom)

from exporters.dasnet.config import NetConfig

# ImageNet statistics on 0..255 RGB for the ResNet (trained from scratch: normalising keeps activations sane);
# a pretrained backbone takes the normalisation its weights were trained with (``pixel_stats``).
PIXEL_MEAN = (123.675, 116.28, 103.53)
PIXEL_STD = (58.395, 57.12, 57.375)
STRIDES = (8, 16, 32)


def conv_bn(c_in: int, c_out: int, k: int = 3, stride: int = 1, dilation: int = 1, act: bool = True):
    pad = dilation * (k - 1) // 2
    layers: list[nn.Module] = [
        nn.Conv2d(c_in, c_out, k, stride, pad, dilation=dilation, bias=False),
        nn.BatchNorm2d(c_out),
    ]
    if act:
        layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, c_in: int, c_mid: int, stride: int):
        super().__init__()
        c_out = c_mid * self.expansion
        self.body = nn.Sequential(conv_bn(c_in, c_mid, 3, stride), conv_bn(c_mid, c_out, 3, act=False))
        self.short = (
            conv_bn(c_in, c_out, 1, stride, act=False) if (stride != 1 or c_in != c_out) else nn.Identity()
        )

    def forward(self, x):
        return F.relu(self.body(x) + self.short(x))


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, c_in: int, c_mid: int, stride: int):
        super().__init__()
        c_out = c_mid * self.expansion
        self.body = nn.Sequential(
            conv_bn(c_in, c_mid, 1),
            conv_bn(c_mid, c_mid, 3, stride),
            conv_bn(c_mid, c_out, 1, act=False),
        )
        self.short = (
            conv_bn(c_in, c_out, 1, stride, act=False) if (stride != 1 or c_in != c_out) else nn.Identity()
        )

    def forward(self, x):
        return F.relu(self.body(x) + self.short(x))


RESNET_LAYOUTS = {
    18: (BasicBlock, (2, 2, 2, 2)),
    34: (BasicBlock, (3, 4, 6, 3)),
    50: (Bottleneck, (3, 4, 6, 3)),
}


class ResNet(nn.Module):
    """ResNet-{18,34,50} with first-stage width ``width``; returns C3, C4, C5 (strides 8, 16, 32)."""

    def __init__(self, depth: int, width: int):
        super().__init__()
        if depth not in RESNET_LAYOUTS:
            raise ValueError(f"net.depth={depth}: supported depths are {sorted(RESNET_LAYOUTS)}")
        block, counts = RESNET_LAYOUTS[depth]
        self.stem = nn.Sequential(conv_bn(3, width, 7, 2), nn.MaxPool2d(3, 2, 1))
        stages = []
        c_in = width
        for i, n in enumerate(counts):
            c_mid = width * 2**i
            blocks = []
            for j in range(n):
                blocks.append(block(c_in, c_mid, 2 if (j == 0 and i > 0) else 1))
                c_in = c_mid * block.expansion
            stages.append(nn.Sequential(*blocks))
        self.stages = nn.ModuleList(stages)
        self.out_channels = [width * 2**i * block.expansion for i in (1, 2, 3)]
        self.c2_channels = width * block.expansion

    def forward(self, x):
        """-> [C2, C3, C4, C5] (strides 4, 8, 16, 32)."""
        x = self.stem(x)
        feats = []
        for stage in self.stages:
            x = stage(x)
            feats.append(x)
        return feats


class FPN(nn.Module):
    """Top-down FPN: higher levels upsampled (nearest, x2) and added into lower ones, then a 3x3 smooth."""

    def __init__(self, in_channels: list[int], c: int):
        super().__init__()
        self.lateral = nn.ModuleList(conv_bn(ci, c, 1) for ci in in_channels)
        self.smooth = nn.ModuleList(conv_bn(c, c, 3) for _ in in_channels)

    def forward(self, feats):
        lat = [m(f) for m, f in zip(self.lateral, feats)]
        outs = [lat[-1]]
        for i in range(len(lat) - 2, -1, -1):
            outs.insert(0, lat[i] + F.interpolate(outs[0], scale_factor=2.0, mode="nearest"))
        return [m(o) for m, o in zip(self.smooth, outs)]


class ASPP(nn.Module):
    """Parallel 3x3 convolutions with dilations (1, 2, 4), concatenated and fused by a 1x1."""

    def __init__(self, c: int, dilations: tuple[int, ...]):
        super().__init__()
        cb = max(c // 2, 16)
        self.branches = nn.ModuleList(conv_bn(c, cb, 3, dilation=d) for d in dilations)
        self.fuse = conv_bn(cb * len(dilations), c, 1)

    def forward(self, x):
        return self.fuse(torch.cat([b(x) for b in self.branches], 1)) + x


MASK_HEADS = ("sprnet", "protos")
PROTO_STRIDE = 4


class ProtoNet(nn.Module):
    """Mask prototypes at stride 4: the backbone's first stage (C2: edges and colour at the finest grid)
    beside the finest level's ASPP output, upsampled. (B, K, H/4, W/4) logit maps, no activation."""

    def __init__(self, c_c2: int, c_p3: int, c: int, k: int):
        super().__init__()
        self.reduce = conv_bn(c_c2 + c_p3, c, 1)
        self.conv = conv_bn(c, c, 3)
        self.out = nn.Conv2d(c, k, 1)

    def forward(self, c2, p3):
        up = F.interpolate(p3, scale_factor=2.0, mode="nearest")
        return self.out(self.conv(self.reduce(torch.cat([c2, up], 1))))


class InstanceBranch(nn.Module):
    def __init__(self, c_in: int, c: int, num_classes: int, mask_size: int, mask_hidden: int, cfg: NetConfig):
        super().__init__()
        if cfg.mask_head not in MASK_HEADS:
            raise ValueError(f"net.mask_head={cfg.mask_head!r}: one of {MASK_HEADS}")
        self.stem = conv_bn(c_in, c, 3)
        self.box = nn.Conv2d(c, 5, 1)
        self.cls = nn.Conv2d(c, num_classes, 1)
        # SPRNet: the mask comes from the single pixel's feature vector (1x1 = a per-pixel fully connected
        # decoder), not from pooled box features. With prototypes the cell gives only their coefficients,
        # from its level's input rather than the box stem (the boxes' weights can then stay frozen).
        self.mask_from_stem = cfg.mask_head == "sprnet"
        if self.mask_from_stem:
            self.mask = nn.Sequential(
                conv_bn(c, mask_hidden, 1), nn.Conv2d(mask_hidden, mask_size * mask_size, 1)
            )
        else:
            self.mask = nn.Sequential(
                conv_bn(c_in, cfg.mask_channels, 1), nn.Conv2d(cfg.mask_channels, cfg.mask_protos, 1)
            )
        prior = -math.log((1 - 0.01) / 0.01)
        nn.init.constant_(self.box.bias, 0.0)
        with torch.no_grad():
            self.box.bias[0] = prior
        nn.init.constant_(self.cls.bias, 0.0)  # one class: no rare-class prior needed

    def forward(self, x):
        h = self.stem(x)
        return self.box(h), self.cls(h), self.mask(h if self.mask_from_stem else x)


def pixel_stats(cfg: NetConfig) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """(mean, std) of 0..255 RGB that the backbone's input is normalised with."""
    if cfg.backbone == "resnet":
        return PIXEL_MEAN, PIXEL_STD
    from exporters.dasnet.efficientnet_lite import LITE_MEAN, LITE_STD

    return LITE_MEAN, LITE_STD


def make_backbone(cfg: NetConfig) -> nn.Module:
    if cfg.backbone == "resnet":
        return ResNet(cfg.depth, cfg.width)
    from exporters.dasnet.efficientnet_lite import EfficientNetLite

    return EfficientNetLite(cfg.backbone)


def describe_backbone(cfg: NetConfig) -> str:
    if cfg.backbone == "resnet":
        return f"ResNet-{cfg.depth} width {cfg.width}"
    return f"{cfg.backbone} (ImageNet)"


class Dasnet(nn.Module):
    def __init__(self, cfg: NetConfig):
        super().__init__()
        self.cfg = cfg
        self.backbone = make_backbone(cfg)
        self.fpn = FPN(self.backbone.out_channels, cfg.fpn_channels)
        self.aspp = nn.ModuleList(ASPP(cfg.fpn_channels, cfg.aspp_dilations) for _ in STRIDES)
        self.heads = nn.ModuleList(
            InstanceBranch(
                cfg.fpn_channels, cfg.head_channels, cfg.num_classes, cfg.mask_size, cfg.mask_hidden, cfg
            )
            for _ in STRIDES
        )
        self.protos = (
            ProtoNet(self.backbone.c2_channels, cfg.fpn_channels, cfg.proto_channels, cfg.mask_protos)
            if cfg.mask_head == "protos"
            else None
        )
        self.register_buffer("anchors", torch.tensor(cfg.scaled_anchors_px(), dtype=torch.float32))

    def forward(self, x, with_protos: bool = False):
        """x float32 (B, 3, S, S) normalised -> list over levels of (box, cls, mask) raw maps; with_protos:
        (that list, prototypes (B, K, S/4, S/4) or None). With prototypes, a level's mask map holds K
        coefficients per cell."""
        c2, *c345 = self.backbone(x)
        feats = [aspp(f) for aspp, f in zip(self.aspp, self.fpn(c345))]
        levels = [head(f) for head, f in zip(self.heads, feats)]
        if not with_protos:
            return levels
        return levels, (self.protos(c2, feats[0]) if self.protos is not None else None)


def decode_level(box, cls, mask, stride: int, anchor):
    """Raw maps of one level -> boxes (B, N, 4) xyxy input px, scores (B, N), class (B, N), masks (B, N, M*M).

    N = H_l * W_l, row-major over (y, x).
    """
    B, _, H, W = box.shape
    ys = torch.arange(H, dtype=box.dtype).view(1, H, 1)
    xs = torch.arange(W, dtype=box.dtype).view(1, 1, W)
    sig = torch.sigmoid(box)
    cx = (xs + 2.0 * sig[:, 1] - 0.5) * stride
    cy = (ys + 2.0 * sig[:, 2] - 0.5) * stride
    w = anchor * (2.0 * sig[:, 3]) ** 2
    h = anchor * (2.0 * sig[:, 4]) ** 2
    boxes = torch.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], -1).reshape(B, H * W, 4)
    cls_p = torch.sigmoid(cls).reshape(B, cls.shape[1], H * W)
    cls_max, cls_id = cls_p.max(1)
    scores = sig[:, 0].reshape(B, H * W) * cls_max
    masks = mask.reshape(B, mask.shape[1], H * W).transpose(1, 2)
    return boxes, scores, cls_id, masks


def decode_all(outs, anchors):
    parts = [decode_level(b, c, m, s, anchors[i]) for i, ((b, c, m), s) in enumerate(zip(outs, STRIDES))]
    return tuple(torch.cat([p[k] for p in parts], 1) for k in range(4))


class DasnetExport(nn.Module):
    """What goes into the ONNX file: uint8 RGB (B, h, w, 3) images in, decoded candidates out.

    Outputs (N = sum over levels of H_l * W_l candidates per image, before threshold/NMS), each with the
    batch axis first:
      boxes (B, N, 4) float32 xyxy in network-input pixels; scores (B, N) float32 in [0, 1];
      class_ids (B, N) int64; mask_logits (B, N, M*M) float32 (M x M grid over the box, row-major), or with
      prototypes (net.mask_head = "protos") (B, N, K) coefficients and a fifth output mask_protos
      (B, K, h/4, w/4).
    ``batched=False`` is the format of the files shipped before the batch axis (models/dasnet.md,
    "Batch axis"): input (1, h, w, 3) and the same outputs without their batch axis; the runtime reads both.
    """

    def __init__(self, net: Dasnet, batched: bool = True):
        super().__init__()
        self.net = net
        self.batched = batched
        mean, std = pixel_stats(net.cfg)
        self.register_buffer("mean", torch.tensor(mean).view(1, 3, 1, 1))
        self.register_buffer("inv_std", 1.0 / torch.tensor(std).view(1, 3, 1, 1))

    def forward(self, image_u8):
        x = image_u8.permute(0, 3, 1, 2).to(torch.float32)
        x = (x - self.mean) * self.inv_std
        levels, protos = self.net(x, with_protos=True)
        outs = decode_all(levels, self.net.anchors)
        if protos is not None:
            outs = (*outs, protos)
        return outs if self.batched else tuple(o[0] for o in outs)


def normalise(images_u8_nhwc: torch.Tensor, cfg: NetConfig | None = None) -> torch.Tensor:
    """uint8 (B, S, S, 3) RGB -> float32 (B, 3, S, S) normalised for ``cfg``'s backbone (default: the ResNet),
    channels-last memory."""
    m, sd = pixel_stats(cfg) if cfg is not None else (PIXEL_MEAN, PIXEL_STD)
    mean = torch.tensor(m).view(1, 3, 1, 1)
    std = torch.tensor(sd).view(1, 3, 1, 1)
    x = images_u8_nhwc.permute(0, 3, 1, 2).float()
    return ((x - mean) / std).contiguous(memory_format=torch.channels_last)


def count_parameters(model: nn.Module, trainable_only: bool = False) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad or not trainable_only)


def proto_grid_logits(protos, batch_idx, boxes_xyxy, coeffs, grid: int, stride: int = PROTO_STRIDE):
    """The M x M mask logits of each box from the prototypes, as the runtime samples them
    (``services.recognition.model.grid_logits_from_protos``): bilinear, border-clamped, at the grid cells'
    centres. protos (B, K, Hp, Wp); batch_idx (P,) int64; boxes_xyxy (P, 4) network px; coeffs (P, K)
    -> (P, M*M)."""
    P = boxes_xyxy.shape[0]
    t = (torch.arange(grid, dtype=boxes_xyxy.dtype) + 0.5) / grid
    u = boxes_xyxy[:, 0:1] + t[None] * (boxes_xyxy[:, 2:3] - boxes_xyxy[:, 0:1])  # (P, M) network px
    v = boxes_xyxy[:, 1:2] + t[None] * (boxes_xyxy[:, 3:4] - boxes_xyxy[:, 1:2])
    Hp, Wp = protos.shape[-2:]
    xn = (
        2 * u / (stride * Wp) - 1
    )  # align_corners=False: proto cell j's centre is network px (j + 0.5) * stride
    yn = 2 * v / (stride * Hp) - 1
    g = torch.stack([xn[:, None, :].expand(P, grid, grid), yn[:, :, None].expand(P, grid, grid)], -1)
    sampled = F.grid_sample(protos[batch_idx], g, mode="bilinear", padding_mode="border", align_corners=False)
    return (coeffs[:, :, None, None] * sampled).sum(1).reshape(P, grid * grid)
