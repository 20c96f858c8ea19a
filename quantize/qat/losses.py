"""Training batches and the losses: cell cross-entropy on an image and its warp, the descriptor hinge over the
warped pair, and distillation to the float model."""

from typing import Dict, Sequence

import numpy as np

from .config import QatConfig


def cell_targets(keypoints: np.ndarray, scores: np.ndarray, height: int, width: int) -> np.ndarray:
    """65-way class per 8x8 cell [H/8, W/8]: the best label point's position i*8+j in the cell, 64 if none."""
    target = np.full((height // 8, width // 8), 64, np.int64)
    if len(keypoints):
        xy = np.rint(keypoints).astype(np.int64)
        ok = (xy[:, 0] >= 0) & (xy[:, 0] < width) & (xy[:, 1] >= 0) & (xy[:, 1] < height)
        xy, s = xy[ok], scores[ok]
        for k in np.argsort(s, kind="stable"):  # ascending: the best point of a cell is written last
            x, y = xy[k]
            target[y // 8, x // 8] = (y % 8) * 8 + x % 8
    return target


def make_batch(images: np.ndarray, labels, indices: Sequence[int], rng: np.random.Generator, warp_config):
    """Image, warp, their 65-way targets, the warp's valid cells and H for each index (numpy)."""
    import cv2

    from ...core.geometry import warp_points
    from ..labels import random_homography

    height, width = images.shape[1:]
    ones = np.ones((height, width), np.float32)
    out = {"image": [], "warped": [], "target": [], "target_warped": [], "valid": [], "h": []}
    for i in indices:
        h = random_homography(rng, height, width, warp_config)
        label = labels[i]
        warped = cv2.warpPerspective(images[i], h, (width, height), flags=cv2.INTER_LINEAR)
        valid = cv2.erode(
            cv2.warpPerspective(ones, h, (width, height), flags=cv2.INTER_NEAREST), np.ones((7, 7), np.uint8)
        )
        cells = valid.reshape(height // 8, 8, width // 8, 8).mean(axis=(1, 3)) > 0.99
        moved = warp_points(label.keypoints, h) if len(label.keypoints) else np.zeros((0, 2))
        inside = np.all(np.isfinite(moved), axis=1)
        moved, scores = moved[inside], label.scores[inside]
        out["image"].append(images[i])
        out["warped"].append(warped)
        out["target"].append(cell_targets(label.keypoints, label.scores, height, width))
        out["target_warped"].append(np.where(cells, cell_targets(moved, scores, height, width), -100))
        out["valid"].append(cells)
        out["h"].append(h)
    return {k: np.stack(v) for k, v in out.items()}


def descriptor_hinge(desc, desc_warped, h, valid, positive_margin: float, negative_margin: float):
    """SuperPoint's descriptor loss over all cell pairs of an image and its warp, balanced.

    A pair is positive when the warped centre of cell (m, n) lies within 8 px of cell (m', n')'s
    centre; the mean hinge over the positives max(0, mp - d.d') and over the negatives
    max(0, d.d' - mn) are added (balanced instead of SuperPoint's fixed weight 250).
    """
    import torch
    import torch.nn.functional as F

    b, c, hc, wc = desc.shape
    ys, xs = torch.meshgrid(torch.arange(hc, dtype=torch.float64), torch.arange(wc, dtype=torch.float64), indexing="ij")
    centres = torch.stack([xs.flatten() * 8 + 3.5, ys.flatten() * 8 + 3.5, torch.ones(hc * wc, dtype=torch.float64)], 1)
    d1 = F.normalize(desc.flatten(2), dim=1)
    d2 = F.normalize(desc_warped.flatten(2), dim=1)
    total = desc.new_zeros(())
    for k in range(b):
        hk = torch.as_tensor(h[k], dtype=torch.float64)
        moved = centres @ hk.T
        moved = moved[:, :2] / moved[:, 2:3]
        dist = torch.cdist(moved, centres[:, :2])
        positive = (dist <= 8.0).to(desc.device)
        mask = torch.as_tensor(valid[k].reshape(-1), device=desc.device)[None, :].expand(hc * wc, -1)
        dots = d1[k].T @ d2[k]
        pos = positive & mask
        neg = ~positive & mask
        loss_pos = torch.clamp(positive_margin - dots[pos], min=0).mean() if bool(pos.any()) else dots.new_zeros(())
        loss_neg = torch.clamp(dots[neg] - negative_margin, min=0).mean() if bool(neg.any()) else dots.new_zeros(())
        total = total + loss_pos + loss_neg
    return total / b


def distillation(semi, desc, semi_t, desc_t):
    """65-way KL(teacher || student) per cell plus 1 - cosine of the coarse descriptors, both means."""
    import torch.nn.functional as F

    kl = (
        F.kl_div(F.log_softmax(semi, dim=1), F.log_softmax(semi_t, dim=1), log_target=True, reduction="none")
        .sum(1)
        .mean()
    )
    cos = 1.0 - F.cosine_similarity(desc, desc_t, dim=1).mean()
    return kl, cos


def qat_losses(model, teacher, batch, config: QatConfig, device) -> Dict[str, "object"]:
    """The loss terms of one batch (torch scalars) and their weighted sum under "total"."""
    import torch
    import torch.nn.functional as F

    x = torch.from_numpy(np.concatenate([batch["image"], batch["warped"]]).astype(np.float32))[:, None].to(device)
    semi, desc = model(x)
    b = len(batch["image"])
    target = torch.from_numpy(np.concatenate([batch["target"], batch["target_warped"]])).to(device)
    terms = {"detector": F.cross_entropy(semi, target, ignore_index=-100)}
    terms["descriptor"] = descriptor_hinge(
        desc[:b], desc[b:], batch["h"], batch["valid"], config.positive_margin, config.negative_margin
    )
    total = terms["detector"] + config.descriptor_weight * terms["descriptor"]
    if config.distill > 0:
        with torch.no_grad():
            semi_t, desc_t = teacher(x)
        terms["kl"], terms["cosine"] = distillation(semi, desc, semi_t, desc_t)
        total = total + config.distill * (terms["kl"] + terms["cosine"])
    terms["total"] = total
    return terms
