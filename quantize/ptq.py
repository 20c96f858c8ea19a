"""Post-training quantisation of the raw-head network with amd-quark, XINT8 (the DPUCZDX8G scheme).

XINT8: int8 weights, activations and bias, symmetric (zero point 0), per tensor, power-of-two
scales (scale = 2**-fix_point). The model quantised is the deployable form (models/deployable.py):
the open layout's BatchNorm-after-ReLU is already rewritten exactly into a per-channel add
(depthwise 1x1 conv, weight 1) with its scale moved into the next conv, and cross-layer
equalisation is applied; the report says so. After quantisation every scale is checked to be an
exact power of two and every zero point 0; anything else fails loudly.
"""

import contextlib
import io
import math
import os
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

from ..core.errors import SuperPointDpuError, require
from ..core.onnx_graph import graph_index
from .calibration import CalibrationReader, CalibrationSet

# amd-quark's Percentile calibration yields float (not power-of-two) bias scales: not offered.
METHODS = ("minmse", "nonoverflow")
ALGORITHMS = ("none", "adaround", "adaquant")


_QUANTIZED = "_quantized"


class QuantizationError(SuperPointDpuError):
    """Quantisation failed or produced something the DPU cannot run."""


@dataclass
class PtqConfig:
    """What to quantise with: calibration method, fine-tuning algorithm and its effort."""

    method: str = "minmse"
    algorithm: str = "none"
    iterations: int = 500
    learning_rate: Optional[float] = None
    seed: int = 0
    border_ring: int = 1  # outlier-aware fix points of the H/8 tensors ignore this many border cells; 0: off
    ring_strides: tuple = (8,)
    bias_correction: bool = False  # per-channel mean outputs made FP32's (quantize/bias_correction.py); off: see there

    def __post_init__(self):
        if self.method not in METHODS:
            raise QuantizationError(f"calibration method must be one of {METHODS}, got {self.method!r}")
        if self.algorithm not in ALGORITHMS:
            raise QuantizationError(f"algorithm must be one of {ALGORITHMS}, got {self.algorithm!r}")


@dataclass
class QuantizedTensor:
    name: str
    kind: str  # "activation", "weight" or "bias"
    fix_point: int
    consumer: str


@dataclass
class PtqReport:
    model: str
    fp32_model: str
    config: Dict
    calibration_images: List[str]
    skipped_images: List[List[str]]
    seconds: float
    rewrites: List[str]
    tensors: List[QuantizedTensor] = field(default_factory=list)

    def to_dict(self) -> Dict:
        return asdict(self)


STALE_BUILD_LOCK_S = 600  # amd-quark builds its kernels in about 2 min on 2 cores; a lock older than this is stale


def check_quark_build_lock(max_age_s: float = STALE_BUILD_LOCK_S) -> None:
    """QuantizationError if a killed run left amd-quark's kernel build locked.

    On first import amd-quark compiles its custom ops with torch's cpp_extension. That holds a ``lock`` file in the
    extension's build folder and deletes it when the build ends, even on an exception. A process killed mid-build
    (SIGKILL or SIGTERM: the OOM killer, a Jupyter kernel restart) leaves the file behind, and every later import
    waits for it forever without a word. The build folders are under ``TORCH_EXTENSIONS_DIR`` when set (as torch
    reads it), else under torch's default build root.
    """
    root = os.environ.get("TORCH_EXTENSIONS_DIR")
    if not root:
        try:
            from torch.utils.cpp_extension import get_default_build_root
        except ImportError:
            return  # no torch: require() then names the missing extra
        root = get_default_build_root()
    for lock in sorted([*Path(root).glob("quark*/lock"), *Path(root).glob("*/quark*/lock")]):
        age = time.time() - lock.stat().st_mtime
        if age > max_age_s:
            raise QuantizationError(
                f"{lock} is {age / 60:.0f} min old: a run was killed while amd-quark built its kernels, and "
                "importing amd-quark would wait for it forever; delete that file (no other quantisation is "
                "running) and run again"
            )


def _quark_config(config: PtqConfig, num_images: int, verbose: bool = False):
    if not verbose:  # amd-quark logs pages of tables at INFO level
        os.environ.setdefault("QUARK_LOG_LEVEL", "error")
    if "quark.onnx" not in sys.modules:
        check_quark_build_lock()
    require("quark.onnx", "host")
    from quark.onnx import AdaQuantConfig, AdaRoundConfig, CalibMethod, QConfig, QLayerConfig, XInt8Spec

    method = {"minmse": CalibMethod.MinMSE, "nonoverflow": CalibMethod.MinMax}[config.method]
    activation = XInt8Spec(calibration_method=method)
    weight = XInt8Spec(calibration_method=CalibMethod.MinMax if config.method == "nonoverflow" else CalibMethod.MinMSE)
    algos = []
    if config.algorithm != "none":
        cls = AdaRoundConfig if config.algorithm == "adaround" else AdaQuantConfig
        kwargs = {
            "num_iterations": config.iterations,
            "batch_size": 1,
            "num_batches": max(1, num_images),
            "fixed_seed": config.seed,
        }
        if config.learning_rate is not None:
            kwargs["learning_rate"] = config.learning_rate
        algos.append(cls(**kwargs))
    return QConfig(
        global_config=QLayerConfig(input_tensors=activation, weight=weight),
        algo_config=algos,
        extra_options={"ForceQuantizeNoInputCheck": True},
    )


def quantize_onnx(
    fp32_path,
    out_path,
    calibration: CalibrationSet,
    config: PtqConfig = PtqConfig(),
    rewrites: Optional[List[str]] = None,
    verbose: bool = False,
) -> PtqReport:
    """Quantise ``fp32_path`` to a QDQ ONNX at ``out_path`` (atomically) and write ``out_path``.json."""
    import onnx

    from ..runtime.backends import describe_onnx_model, onnx_session

    fp32_path, out_path = Path(fp32_path).resolve(), Path(out_path).resolve()
    session = onnx_session(fp32_path, None)
    (height, width), _ = describe_onnx_model(session, fp32_path)
    if calibration.images.shape[1:] != (height, width):
        raise QuantizationError(
            f"calibration images are {calibration.images.shape[1]}x{calibration.images.shape[2]} "
            f"but {fp32_path} takes {height}x{width}; load them at the model's size"
        )
    quark_config = _quark_config(config, len(calibration), verbose)
    from quark.onnx import ModelQuantizer

    out_path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=str(out_path.parent), prefix="." + out_path.name, suffix=".onnx")
    os.close(fd)
    reader = CalibrationReader(calibration, session.get_inputs()[0].name)
    t0 = time.perf_counter()
    try:
        log = io.StringIO()
        with contextlib.ExitStack() as stack:
            if not verbose:  # amd-quark prints large tables; keep them for the error message instead
                stack.enter_context(contextlib.redirect_stdout(log))
                stack.enter_context(contextlib.redirect_stderr(log))
            # amd-quark writes quantized_info.csv into the working directory: give it a scratch one.
            stack.enter_context(contextlib.chdir(stack.enter_context(tempfile.TemporaryDirectory(prefix="quark-"))))
            ModelQuantizer(quark_config).quantize_model(str(fp32_path.resolve()), str(Path(tmp).resolve()), reader)
        if config.border_ring > 0:
            from .outliers import apply_interior_fix_points

            rewrites = list(rewrites or []) + [
                "outlier-aware fix point: " + line
                for line in apply_interior_fix_points(
                    fp32_path, tmp, calibration.images, config.border_ring, config.ring_strides
                )
            ]
        model = onnx.load(tmp)
        if config.bias_correction:
            from .bias_correction import correct_biases

            rewrites = list(rewrites or []) + [
                "bias correction: " + line
                for line in correct_biases(onnx.load(str(fp32_path)), model, calibration.images)
            ]
            onnx.save(model, tmp)
        tensors = check_dpu_quantization(model)
        os.replace(tmp, out_path)
    except QuantizationError:
        raise
    except Exception as exc:
        raise QuantizationError(f"amd-quark failed on {fp32_path}: {type(exc).__name__}: {exc}") from exc
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    report = PtqReport(
        str(out_path),
        str(fp32_path),
        asdict(config),
        calibration.paths,
        [list(s) for s in calibration.skipped],
        time.perf_counter() - t0,
        rewrites or [],
        tensors,
    )
    from ..core.io import write_json_atomic

    write_json_atomic(report_path(out_path), report.to_dict())
    return report


def report_path(model_path) -> Path:
    model_path = Path(model_path)
    return model_path.with_name(model_path.stem + ".quant.json")


def _fix_point(node, values) -> int:
    """The fix point of a Q/DQ node; QuantizationError unless its scale is a power of two, zero point int8 0."""
    scale = values.get(node.input[1])
    zero = values.get(node.input[2]) if len(node.input) > 2 else None
    if scale is None or scale.size != 1:
        raise QuantizationError(f"{node.name}: scale is not one per-tensor constant (per-channel is not DPU-legal)")
    s = float(scale.reshape(()))
    fp = -math.log2(s) if s > 0 else float("nan")
    if not math.isfinite(fp) or fp != round(fp):
        raise QuantizationError(f"{node.name}: scale {s!r} is not a power of two")
    if zero is None or zero.dtype != np.int8 or np.any(zero != 0):
        detail = None if zero is None else (str(zero.dtype), zero.tolist())
        raise QuantizationError(f"{node.name}: zero point must be int8 0, got {detail}")
    return int(round(fp))


def check_dpu_quantization(model) -> List[QuantizedTensor]:
    """Every QuantizeLinear/DequantizeLinear: one power-of-two scale, zero point 0, int8.

    Returns each quantised tensor (named by its float source) with its kind and fix point;
    QuantizationError on the first violation.
    """
    values, producers, consumers = graph_index(model)
    qdq = [n for n in model.graph.node if n.op_type in ("QuantizeLinear", "DequantizeLinear")]
    if not qdq:
        raise QuantizationError("the quantised model has no QuantizeLinear/DequantizeLinear nodes")
    fix = {n.name: _fix_point(n, values) for n in qdq}
    tensors = []
    for node in (n for n in qdq if n.op_type == "DequantizeLinear"):
        source = node.input[0]
        quant = producers.get(source)
        if quant is not None and quant.op_type == "QuantizeLinear":
            if fix[quant.name] != fix[node.name]:
                raise QuantizationError(f"{quant.name} and {node.name} disagree on the fix point of {quant.input[0]}")
            source = quant.input[0]
        users = consumers.get(node.output[0], [])
        kind = "activation"
        if source in values:
            kind = "bias" if any(len(u.input) > 2 and u.input[2] == node.output[0] for u in users) else "weight"
            if source.endswith(_QUANTIZED):  # amd-quark stores constants as <name>_quantized int8 data
                source = source[: -len(_QUANTIZED)]
        tensors.append(QuantizedTensor(source, kind, fix[node.name], users[0].name if users else ""))
    return tensors


def format_report(report: PtqReport) -> str:
    acts = [t for t in report.tensors if t.kind == "activation"]
    lines = [
        f"quantised {report.fp32_model} -> {report.model} in {report.seconds:.1f} s "
        f"({report.config['method']}, {report.config['algorithm']}, {len(report.calibration_images)} images)",
        f"{len(report.tensors)} quantised tensors, all power-of-two scales with zero point 0; "
        f"activation fix points: " + ", ".join(str(t.fix_point) for t in acts),
    ]
    lines += [f"rewrite: {r}" for r in report.rewrites]
    if report.skipped_images:
        lines.append(f"skipped {len(report.skipped_images)} unreadable calibration files")
    return "\n".join(lines)


def export_deployable(weights, path, height: int, width: int, equalization: bool = True) -> List[str]:
    """Export the deployable FP32 form of ``weights`` to ``path``; return the rewrites done."""
    import torch

    from ..models.deployable import deployable, max_relative_difference
    from ..models.export import export_onnx, probe_image
    from ..models.weights import load_superpoint

    net, info = load_superpoint(weights)
    model = deployable(net, equalization=equalization)
    diff = max_relative_difference(net, model, torch.from_numpy(probe_image(height, width))[None, None])
    if max(diff.values()) > 1e-3:
        raise QuantizationError(f"the deployable form differs from the network: {diff}")
    export_onnx(model, path, height, width, metadata={"weights_sha256": info.sha256, "form": "deployable"})
    rewrites = []
    if info.layout == "open":
        rewrites += [
            "10 BatchNorms after ReLU (which cannot fold into their conv) kept as per-channel affines: "
            "depthwise 1x1 convs, a DPU op",
            "2 BatchNorms right after the heads' last convs folded into them",
        ]
    if equalization:
        rewrites.append(
            "three-way equalisation per unit (conv output channel, affine weight, consumer input "
            "channel to their geometric mean; exact through ReLU and max-pool), 8 sweeps"
        )
    rewrites.append(f"max relative difference to the loaded network: semi {diff['semi']:.1e}, desc {diff['desc']:.1e}")
    return rewrites


def quantize_superpoint(
    images,
    height: int,
    width: int,
    out_path,
    weights=None,
    fp32_path=None,
    config: PtqConfig = PtqConfig(),
    num_images: Optional[int] = None,
    exclude=(),
    equalization: bool = True,
    progress: bool = True,
    verbose: bool = False,
) -> PtqReport:
    """Calibrate on ``images`` and quantise: the FP32 model given, or the deployable form of ``weights``.

    Without ``fp32_path`` the deployable FP32 model is written next to the output as *_fp32.onnx
    (it is the FP32 reference the INT8 model should be compared with).
    """
    from .calibration import load_calibration_set

    out_path = Path(out_path)
    if fp32_path is None:
        fp32_path = out_path.with_name(out_path.stem + "_fp32.onnx")
        rewrites = export_deployable(weights, fp32_path, height, width, equalization)
    else:
        rewrites = [
            "FP32 model used as given (no rewrite by superpoint-dpu); amd-quark converts any "
            "BatchNormalization it cannot fold into a Conv"
        ]
    calibration = load_calibration_set(
        images, height, width, num_images=num_images, seed=config.seed, exclude=exclude, progress=progress
    )
    return quantize_onnx(fp32_path, out_path, calibration, config, rewrites, verbose)


def cached_int8_model(weights, height: int, width: int, progress: bool = True) -> Path:
    """The INT8 model of ``weights`` at HxW, quantised on the bundled TUM frames with the default recipe, in the
    artifact cache (core/artifacts.py; the key holds the weights and the recipe, so a changed default quantises
    again)."""
    from ..core.artifacts import artifact_path, cache_key, sample_path, sha256_of
    from ..models.weights import resolve_weights

    path, _ = resolve_weights(weights)
    recipe = repr(sorted(asdict(PtqConfig()).items()))
    target = artifact_path("int8", cache_key(sha256_of(path), recipe), f"{height}x{width}_int8.onnx")
    if not target.is_file() or not target.with_name(target.stem + "_fp32.onnx").is_file():
        if progress:
            print(f"quantising the INT8 model once ({height}x{width}, calibration on {sample_path('tum_fr2_desk')})")
        quantize_superpoint([sample_path("tum_fr2_desk")], height, width, target, weights=path, progress=progress)
    return target
