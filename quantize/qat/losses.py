"""Training batches and the losses of the two objectives.

"labels": cell cross-entropy on an image and its warp against homographic-adaptation labels, the descriptor hinge
over the warped pair, and distillation to the float model. "fidelity": the float model is the target, and what
decides a keypoint is weighted most: the 65-way KL per cell, the log-heatmap around the detection threshold (where a
point flips in or out, or loses its NMS contest to a neighbour), the descriptor cosine, and optionally the point
count and the descriptors' neighbour distributions across the image and its warp (what matching reads).
"""

from typing import Dict, Sequence

import numpy as np

from ...core.contract import DEFAULT_THRESHOLD
from .config import AMP_DTYPES, QatConfig
from .photometric import augment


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


def make_batch(
    images: np.ndarray, labels, indices: Sequence[int], rng, warp_config, crop=None, photometric: bool = False
):
    """Image, warp, their 65-way targets, the warp's valid cells and H for each index (numpy).

    ``rng``: one generator for all the warps, or one per index (training keys each image's warp by its step and
    slot, quantize/qat/distributed.py). With ``labels`` None (the "fidelity" objective) the targets are left out.
    ``crop`` (H, W): a random window of each image, at a multiple of 8 so that the 8x8 cells stay where they are in
    the whole image: the network sees the content at the scale it runs at. ``photometric``: each view then gets
    its own photometric change (quantize/qat/photometric.py), drawn after the warp from the same generator.
    """
    import cv2

    from ...core.geometry import warp_points
    from ..labels import random_homography

    full_h, full_w = images.shape[1:]
    height, width = crop or (full_h, full_w)
    ones = np.ones((height, width), np.float32)
    out = {"image": [], "warped": [], "target": [], "target_warped": [], "valid": [], "h": []}
    rngs = [rng] * len(indices) if isinstance(rng, np.random.Generator) else list(rng)
    for i, r in zip(indices, rngs):
        y0 = 8 * int(r.integers(0, (full_h - height) // 8 + 1)) if height < full_h else 0
        x0 = 8 * int(r.integers(0, (full_w - width) // 8 + 1)) if width < full_w else 0
        image = images[i][y0 : y0 + height, x0 : x0 + width]
        h = random_homography(r, height, width, warp_config)
        warped = cv2.warpPerspective(image, h, (width, height), flags=cv2.INTER_LINEAR)
        valid = cv2.erode(
            cv2.warpPerspective(ones, h, (width, height), flags=cv2.INTER_NEAREST), np.ones((7, 7), np.uint8)
        )
        cells = valid.reshape(height // 8, 8, width // 8, 8).mean(axis=(1, 3)) > 0.99
        if photometric:
            image, warped = augment(image, r), augment(warped, r)
        out["image"].append(image)
        out["warped"].append(warped)
        out["valid"].append(cells)
        out["h"].append(h)
        if labels is None:
            continue
        points = labels[i].keypoints - np.array([x0, y0], dtype=np.float64)
        kept = np.all((points >= 0) & (points < [width, height]), axis=1) if len(points) else np.zeros(0, bool)
        points, scores = points[kept], labels[i].scores[kept]
        moved = warp_points(points, h) if len(points) else np.zeros((0, 2))
        inside = np.all(np.isfinite(moved), axis=1)
        out["target"].append(cell_targets(points, scores, height, width))
        moved, scores = moved[inside], scores[inside]
        out["target_warped"].append(np.where(cells, cell_targets(moved, scores, height, width), -100))
    return {k: np.stack(v) for k, v in out.items() if v}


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


def heatmap_fidelity(semi, semi_t, threshold: float = DEFAULT_THRESHOLD):
    """Mean squared log-probability error of the 64 pixel classes, both floored at ``threshold`` / 4, over the cells
    where either model has a pixel above that floor.

    The floor leaves out what no detection can see (a pixel far below the threshold may move freely); above it, an
    error in log p is what moves a point across the threshold or past its neighbour in the NMS.
    """
    import torch
    import torch.nn.functional as F

    floor = float(np.log(threshold / 4))
    student = F.log_softmax(semi, dim=1)[:, :64].clamp(min=floor)
    teacher = F.log_softmax(semi_t, dim=1)[:, :64].clamp(min=floor)
    active = (torch.maximum(student.detach(), teacher).amax(1) > floor)[:, None].expand_as(student)
    return per_image_mean((student - teacher) ** 2, active)


def point_count(semi, semi_t, threshold: float = DEFAULT_THRESHOLD, width: float = 0.25):
    """Mean over the images of the squared log ratio of the two models' soft counts of pixels above ``threshold``.

    A pixel counts sigmoid((log p - log threshold) / ``width``): near 1 well above the threshold, near 0 well below.
    The heatmap term weighs every pixel's error alike; a small shift of the whole response level of one image (the
    dark, low-texture frames) moves many weak points across the threshold at once, and this term sees it.
    """
    import torch
    import torch.nn.functional as F

    log_threshold = float(np.log(threshold))

    def soft_count(logits):
        log_p = F.log_softmax(logits, dim=1)[:, :64]
        return torch.sigmoid((log_p - log_threshold) / width).flatten(1).sum(1)

    return ((torch.log1p(soft_count(semi)) - torch.log1p(soft_count(semi_t))) ** 2).mean()


MATCHING_TEMPERATURE = 0.1  # a cosine gap of 0.1 is a factor e between two neighbours' probabilities


def matching_fidelity(desc, semi_t, desc_t, threshold: float = DEFAULT_THRESHOLD, temperature=MATCHING_TEMPERATURE):
    """KL(teacher || student) of each point cell's distribution over the other view's cells, mean over the images.

    ``desc`` holds the images then their warps (2b views, as ``qat_losses`` builds ``x``). For every cell where the
    teacher has a pixel at or above ``threshold`` (where a keypoint can be), the softmax over its descriptor's cosine
    to every cell of the other view, divided by ``temperature``; both ways. The cosine term weighs every cell's error
    alike, but matching reads only which neighbour is nearest: FP32's nearest and second-nearest neighbour in the warp
    differ by a median 0.04 of cosine on the validation views, about the INT8 descriptors' error, and the shipped model
    changes 8 % of those nearest neighbours (docs/QAT.md).
    """
    import torch
    import torch.nn.functional as F

    views = desc.shape[0]
    student_d = F.normalize(desc.flatten(2), dim=1)
    teacher_d = F.normalize(desc_t.flatten(2), dim=1)
    points = (F.softmax(semi_t, dim=1)[:, :64].amax(1) >= threshold).flatten(1)
    losses = []
    for i in range(views):
        j = (i + views // 2) % views
        rows = points[i]
        if not bool(rows.any()):
            losses.append(desc.new_zeros(()))
            continue
        log_s = F.log_softmax(student_d[i][:, rows].T @ student_d[j] / temperature, dim=1)
        log_t = F.log_softmax(teacher_d[i][:, rows].T @ teacher_d[j] / temperature, dim=1)
        losses.append(F.kl_div(log_s, log_t, log_target=True, reduction="batchmean"))
    return torch.stack(losses).mean()


def per_image_mean(values, mask):
    """The mean over the images of each image's mean of ``values`` where ``mask`` holds (0 for an image without).

    Each image counts once whatever its number of valid entries, so the mean over a global batch is the mean of
    its shards' means: what DistributedDataParallel's averaged gradients optimise.
    """
    mask = mask.to(values.dtype)
    count = mask.flatten(1).sum(1)
    total = (values * mask).flatten(1).sum(1)
    return (total / count.clamp(min=1)).mean()


def student(model, x, config: QatConfig):
    """The QAT model's (semi, desc) on ``x`` as float32, its forward pass under ``config.amp`` autocast.

    Under autocast only the convs run in bf16/fp16. They read int8-grid activations, weights and bias, which both
    formats hold exactly, sum in float32 and round the sum to the narrow format (bf16: 8 significant bits, fp16: 11).
    Every fake quantiser gets its input back in float32 (the model's ``unit``), so its power-of-two scaling, rounding
    and clipping are those of the float32 model. The rounded sums flip a few activation codes, which later layers
    propagate: training-time noise only (docs/QAT.md gives the measure); the export and the emulation compute in
    float32 and int32. The teacher and the losses stay in float32.
    """
    import torch

    if config.amp == "off":
        return model(x)
    with torch.autocast(x.device.type, dtype=getattr(torch, AMP_DTYPES[config.amp])):
        semi, desc = model(x)
    return semi.float(), desc.float()


def fidelity_losses(model, teacher, x, config: QatConfig) -> Dict[str, "object"]:
    """The "fidelity" objective: KL per cell, the log-heatmap term, the descriptor cosine, and the point-count and
    matching terms where weighted (torch scalars)."""
    import torch

    semi, desc = student(model, x, config)
    with torch.no_grad():
        semi_t, desc_t = teacher(x)
    terms = {}
    terms["kl"], terms["cosine"] = distillation(semi, desc, semi_t, desc_t)
    terms["heatmap"] = heatmap_fidelity(semi, semi_t)
    terms["total"] = terms["kl"] + config.heatmap_weight * terms["heatmap"] + terms["cosine"]
    if config.count_weight > 0:
        terms["count"] = point_count(semi, semi_t)
        terms["total"] = terms["total"] + config.count_weight * terms["count"]
    if config.matching_weight > 0:
        terms["matching"] = matching_fidelity(desc, semi_t, desc_t)
        terms["total"] = terms["total"] + config.matching_weight * terms["matching"]
    return terms


def qat_losses(model, teacher, batch, config: QatConfig, device) -> Dict[str, "object"]:
    """The loss terms of one batch (torch scalars) and their weighted sum under "total"."""
    import torch
    import torch.nn.functional as F

    x = torch.from_numpy(np.concatenate([batch["image"], batch["warped"]]).astype(np.float32))[:, None].to(device)
    if config.objective == "fidelity":
        return fidelity_losses(model, teacher, x, config)
    semi, desc = student(model, x, config)
    b = len(batch["image"])
    target = torch.from_numpy(np.concatenate([batch["target"], batch["target_warped"]])).to(device)
    cells = F.cross_entropy(semi, target.clamp(min=0), reduction="none")
    terms = {"detector": per_image_mean(cells, target >= 0)}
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
