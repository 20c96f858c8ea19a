"""Re-target a quantised SuperPoint QDQ model to another input size without quantising again.

The raw-head network is fully convolutional (convs, ReLUs, 2x2 max-pools, the QDQ pairs and
the DPU-rounding ops): no node depends on the input size, only the declared input/output shapes
and the inferred ``value_info`` do. Rewriting those gives the model that quantising at the new
size would give with the same fix points (weights and biases are quantised independently of the
calibration images; only activation fix points can differ), which the tests check bit for bit.
The result is cached next to the source, tagged with the source's SHA-256.
"""

from pathlib import Path

from ..core.artifacts import sha256_of
from ..core.contract import CELL
from ..core.errors import ConfigError, ModelError, require
from ..core.io import PathLike, write_bytes_atomic

MIN_SIDE = 16
SOURCE_KEY = "resized_from_sha256"
# Ops whose result does not depend on the spatial size of their input (beyond its shape).
SIZE_FREE_OPS = frozenset(
    {
        "Conv",
        "Relu",
        "MaxPool",
        "QuantizeLinear",
        "DequantizeLinear",
        "Identity",
        "Add",
        "Mul",
        "Floor",
        "Clip",
        "Constant",
        "BatchNormalization",
    }
)


def resized_path(path: PathLike, height: int, width: int) -> Path:
    """Where ``resize_model`` caches ``path`` re-targeted to HxW: next to it."""
    path = Path(path)
    return path.with_name(f"{path.stem}-as-{height}x{width}{path.suffix}")


def _set_dims(value_info, dims) -> None:
    shape = value_info.type.tensor_type.shape
    del shape.dim[:]
    for d in dims:
        shape.dim.add().dim_value = int(d)


def _cached(target: Path, digest: str) -> bool:
    import onnx

    if not target.is_file():
        return False
    try:
        meta = {p.key: p.value for p in onnx.load(str(target), load_external_data=False).metadata_props}
    except Exception:
        return False
    return meta.get(SOURCE_KEY) == digest


def resize_model(path: PathLike, height: int, width: int) -> Path:
    """``path`` (a SuperPoint raw-head ONNX model, FP32 or QDQ) re-targeted to HxW; cached next to it.

    Returns ``path`` itself when it already has that size. ModelError if the model is not a
    SuperPoint raw-head model or holds a size-dependent op; ConfigError for a bad size.
    """
    onnx = require("onnx", "host")
    path = Path(path)
    if height % CELL or width % CELL or height < MIN_SIDE or width < MIN_SIDE:
        raise ConfigError(
            f"the input size {height}x{width} (HxW) must be multiples of {CELL}, at least "
            f"{MIN_SIDE}x{MIN_SIDE}; crop the frames first (runtime/preprocess.py does)"
        )
    if not path.is_file():
        raise ModelError(f"model {path} does not exist; create one with `superpoint-dpu quantize`")
    data = path.read_bytes()
    try:
        model = onnx.load_from_string(data)
    except Exception as exc:
        raise ModelError(f"{path} is not an ONNX model ({type(exc).__name__}: {exc})") from exc
    graph = model.graph
    dims = [d.dim_value for d in graph.input[0].type.tensor_type.shape.dim] if len(graph.input) == 1 else []
    if len(dims) != 4 or dims[:2] != [1, 1] or len(graph.output) != 2:
        raise ModelError(
            f"{path} is not a SuperPoint raw-head model (one input [1, 1, H, W], two outputs); "
            f"export one with `superpoint-dpu export` or `superpoint-dpu quantize`"
        )
    if (dims[2], dims[3]) == (height, width):
        return path
    other = sorted({n.op_type for n in graph.node} - SIZE_FREE_OPS)
    if other:
        raise ModelError(
            f"{path} holds ops {other} whose behaviour may depend on the input size; it cannot be "
            f"re-targeted by rewriting shapes: quantise it again at {height}x{width}"
        )
    digest = sha256_of(path)
    target = resized_path(path, height, width)
    if _cached(target, digest):
        return target
    _set_dims(graph.input[0], (1, 1, height, width))
    for out in graph.output:
        channels = out.type.tensor_type.shape.dim[1].dim_value
        _set_dims(out, (1, channels, height // CELL, width // CELL))
    del graph.value_info[:]
    meta = {p.key: p for p in model.metadata_props}
    for key, value in (("height", str(height)), ("width", str(width)), (SOURCE_KEY, digest)):
        if key in meta:
            meta[key].value = value
        else:
            model.metadata_props.add(key=key, value=value)
    try:
        model = onnx.shape_inference.infer_shapes(model, strict_mode=True)
    except Exception as exc:
        raise ModelError(f"{path} re-targeted to {height}x{width} is not consistent: {exc}") from exc
    write_bytes_atomic(target, model.SerializeToString())
    return target
