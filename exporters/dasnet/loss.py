"""Dasnet training loss: focal loss on confidence over every cell (optionally IoU-aware: quality focal), GIoU on the boxes, BCE on classes and
BCE + Dice on the SPRNet masks of the positives (true masks weight 1, inscribed-ellipse targets of box-only
photos weight ``w_mask_real_ellipse``)."""

from __future__ import annotations

import torch
from torch.nn import functional as F  # noqa: N812  (the torch idiom)

from exporters.dasnet.config import LossConfig
from exporters.dasnet.data import Assignment
from exporters.dasnet.model import STRIDES, proto_grid_logits


def focal_loss(logits, target, alpha: float, gamma: float):
    p = torch.sigmoid(logits)
    ce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    # |target - p|^gamma: the focal modulation for hard targets, the quality focal loss for soft ones
    a_t = alpha * target + (1 - alpha) * (1 - target)
    return (a_t * (target - p).abs() ** gamma * ce).sum()


def iou_xyxy(a, b):
    """a, b (N, 4) xyxy -> (N,) IoU."""
    ix0, iy0 = torch.max(a[:, 0], b[:, 0]), torch.max(a[:, 1], b[:, 1])
    ix1, iy1 = torch.min(a[:, 2], b[:, 2]), torch.min(a[:, 3], b[:, 3])
    inter = (ix1 - ix0).clamp(min=0) * (iy1 - iy0).clamp(min=0)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    return inter / (area_a + area_b - inter + 1e-7)


def giou(a, b):
    """a, b (N, 4) xyxy -> (N,) generalised IoU."""
    ix0, iy0 = torch.max(a[:, 0], b[:, 0]), torch.max(a[:, 1], b[:, 1])
    ix1, iy1 = torch.min(a[:, 2], b[:, 2]), torch.min(a[:, 3], b[:, 3])
    inter = (ix1 - ix0).clamp(min=0) * (iy1 - iy0).clamp(min=0)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    union = area_a + area_b - inter + 1e-7
    iou = inter / union
    cx0, cy0 = torch.min(a[:, 0], b[:, 0]), torch.min(a[:, 1], b[:, 1])
    cx1, cy1 = torch.max(a[:, 2], b[:, 2]), torch.max(a[:, 3], b[:, 3])
    hull = (cx1 - cx0) * (cy1 - cy0) + 1e-7
    return iou - (hull - union) / hull


def dasnet_loss(
    outs, anchors, assigns: list[Assignment], gt_boxes, gt_masks, gt_mask_w, cfg: LossConfig, protos=None
):
    """outs: model output per level; gt_boxes (G, 4), gt_masks (G, M*M), gt_mask_w (G,) over the batch;
    ``protos`` (B, K, Hp, Wp) when the mask maps hold prototype coefficients (net.mask_head = "protos"): a
    positive's mask logits are then its coefficients' prototypes sampled on the M x M grid of its GT box.

    Returns (total, parts dict of floats).
    """
    n_pos = max(sum(len(a.b) for a in assigns), 1)
    l_obj = l_box = l_cls = l_mask = torch.zeros(())
    for lvl, ((box, cls, mask), a) in enumerate(zip(outs, assigns)):
        obj_t = torch.zeros_like(box[:, 0])
        if len(a.b):
            b, gy, gx, gt = (torch.from_numpy(v) for v in (a.b, a.gy, a.gx, a.gt))
            obj_t[b, gy, gx] = 1.0
            raw = box[b, :, gy, gx]  # (P, 5)
            sig = torch.sigmoid(raw)
            stride, anchor = STRIDES[lvl], anchors[lvl]
            cx = (gx.to(raw.dtype) + 2 * sig[:, 1] - 0.5) * stride
            cy = (gy.to(raw.dtype) + 2 * sig[:, 2] - 0.5) * stride
            w = anchor * (2 * sig[:, 3]) ** 2
            h = anchor * (2 * sig[:, 4]) ** 2
            pred = torch.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], 1)
            g = giou(pred, gt_boxes[gt])
            l_box = l_box + (1 - g).sum()
            if cfg.obj_iou_target > 0:
                q = cfg.obj_iou_target
                iou = iou_xyxy(pred.detach(), gt_boxes[gt]).clamp(0.0, 1.0)
                obj_t[b, gy, gx] = (1 - q) + q * iou
            cls_logit = cls[b, :, gy, gx]
            cls_t = torch.zeros_like(cls_logit)
            cls_t[:, 0] = 1.0  # one class (apple); class ids of multi-class data would go here
            l_cls = l_cls + F.binary_cross_entropy_with_logits(cls_logit, cls_t, reduction="sum")
            m_logit = mask[b, :, gy, gx]
            m_t = gt_masks[gt]
            if protos is not None:
                grid = round(m_t.shape[1] ** 0.5)
                m_logit = proto_grid_logits(protos, b, gt_boxes[gt], m_logit, grid)
            bce = F.binary_cross_entropy_with_logits(m_logit, m_t, reduction="none").mean(1)
            p = torch.sigmoid(m_logit)
            dice = 1 - (2 * (p * m_t).sum(1) + 1) / (p.sum(1) + m_t.sum(1) + 1)
            l_mask = l_mask + (gt_mask_w[gt] * (bce + dice)).sum()
        l_obj = l_obj + focal_loss(box[:, 0], obj_t, cfg.focal_alpha, cfg.focal_gamma)
    l_obj, l_box, l_cls, l_mask = (v / n_pos for v in (l_obj, l_box, l_cls, l_mask))
    total = cfg.w_obj * l_obj + cfg.w_box * l_box + cfg.w_cls * l_cls + cfg.w_mask * l_mask
    parts = {
        k: float(v.detach()) for k, v in (("obj", l_obj), ("box", l_box), ("cls", l_cls), ("mask", l_mask))
    }
    return total, parts
