"""ONNX export of the raw-head network at a fixed input size, checked against PyTorch.

The ONNX model keeps PyTorch's NCHW layout: input ``image`` [1, 1, H, W] float32 in [0, 1],
outputs ``semi`` [1, 65, H/8, W/8] and ``desc`` [1, 256, H/8, W/8]. The runtime's ONNX
backend converts to the NHWC backend contract. Metadata records the weights it came from.
"""

import inspect
import os
import tempfile
import warnings
from pathlib import Path
from typing import Dict, Optional

import numpy as np

from ..core.artifacts import artifact_path, cache_key, sha256_of
from ..core.contract import CELL
from ..core.errors import ModelError

PRODUCER = "superpoint-dpu"
OPSET = 17


def check_size(height: int, width: int) -> None:
    if height % CELL or width % CELL or height < 2 * CELL or width < 2 * CELL:
        raise ModelError(
            "the export size must be multiples of {} and at least {}x{}, got {}x{} (HxW)".format(
                CELL, 2 * CELL, 2 * CELL, height, width
            )
        )


def probe_image(height: int, width: int, seed: int = 0) -> np.ndarray:
    """A deterministic textured test image in [0, 1] (smooth blobs and edges, not white noise)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    image = np.zeros((height, width), np.float32)
    for _ in range(12):
        cy, cx = rng.uniform(0, height), rng.uniform(0, width)
        r = rng.uniform(4, max(height, width) / 4)
        image += rng.uniform(-1, 1) * (((yy - cy) ** 2 + (xx - cx) ** 2) < r * r)
    image -= image.min()
    return image / max(float(image.max()), 1e-6)


def export_onnx(
    network,
    path,
    height: int,
    width: int,
    metadata: Optional[Dict[str, str]] = None,
    check: bool = True,
    tolerance: float = 1e-3,
) -> Dict[str, float]:
    """Write ``network`` as ONNX to ``path`` (atomically); return the check against PyTorch.

    The check runs onnxruntime and PyTorch on a probe image and compares both heads
    (max abs difference relative to the output's max abs value); ModelError above ``tolerance``.
    """
    import torch

    check_size(height, width)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    network = network.eval()
    dummy = torch.zeros(1, 1, height, width)
    kwargs = {}
    if "dynamo" in inspect.signature(torch.onnx.export).parameters:
        kwargs["dynamo"] = False
    fd, tmp = tempfile.mkstemp(dir=str(path.parent), prefix="." + path.name, suffix=".tmp")
    os.close(fd)
    try:
        with warnings.catch_warnings():
            # PyTorch >= 2.9 flags the TorchScript exporter as legacy; it is the one that also
            # exists in PyTorch 1.10 (Vitis AI 2.5) and gives the plain Conv/Relu graph we want.
            warnings.simplefilter("ignore", DeprecationWarning)
            torch.onnx.export(
                network,
                dummy,
                tmp,
                input_names=["image"],
                output_names=["semi", "desc"],
                opset_version=OPSET,
                do_constant_folding=True,
                **kwargs,
            )
        import onnx

        model = onnx.load(tmp)
        info = {
            "producer": PRODUCER,
            "layout": getattr(network, "layout", "unknown"),
            "height": str(height),
            "width": str(width),
        }
        info.update(metadata or {})
        del model.metadata_props[:]
        for key, value in sorted(info.items()):
            entry = model.metadata_props.add()
            entry.key, entry.value = key, str(value)
        onnx.save(model, tmp)
        report = compare_with_torch(network, tmp, height, width) if check else {}
        if check and max(report.values()) > tolerance:
            raise ModelError("the exported ONNX model differs from PyTorch: {}".format(report))
        os.replace(tmp, str(path))
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return report


def compare_with_torch(network, onnx_path, height: int, width: int) -> Dict[str, float]:
    """Relative max abs difference of each head between onnxruntime and PyTorch on a probe image."""
    import onnxruntime as ort
    import torch

    image = probe_image(height, width)[None, None]
    with torch.no_grad():
        expected = [t.numpy() for t in network(torch.from_numpy(image))]
    session = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    got = session.run(["semi", "desc"], {"image": image})
    return {
        name: float(np.abs(g - e).max() / max(float(np.abs(e).max()), 1e-12))
        for name, g, e in zip(("semi", "desc"), got, expected)
    }


def cached_onnx_export(weights, height: int, width: int) -> Path:
    """An FP32 ONNX export of ``weights`` at HxW in the artifact cache (made on first use, core/artifacts.py)."""
    from .weights import load_superpoint, resolve_weights

    path, _ = resolve_weights(weights)
    target = artifact_path("onnx", cache_key(sha256_of(path)), f"{height}x{width}.onnx")
    if not target.is_file():
        network, info = load_superpoint(path)
        export_onnx(network, target, height, width, metadata={"weights_sha256": info.sha256})
    return target
