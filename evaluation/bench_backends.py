"""``bench backends``: the backends' frame time side by side at each size, as a ratio to FP32 onnxruntime.

For each input size: FP32 PyTorch, FP32 onnxruntime (the export at that size), and the INT8 emulation of the
default INT8 model (quantize/default_model.py) re-targeted to that size, in both arithmetics (the float one kept
for one release for this comparison, and the integer one), all with the same intra-op threads. Each size also
says whether the two emulations gave the same int8 outputs. Rounds alternate the backends (the order rotates every
round) so that a drift of the machine's load hits all alike; each round times one frame of
each after one untimed warm-up frame, and the table gives medians over the rounds and each one's ratio to FP32
onnxruntime measured in the same run. The frame is a real image fitted to the size; the backends see the same input.
"""

import statistics
import time
from dataclasses import asdict, dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
from tqdm import tqdm

from ..core.errors import ConfigError
from ..core.pathlike import PathLike
from ..runtime.backends import default_threads

REFERENCE = "onnx"
NAMES = ("torch", "onnx", "int8-float", "int8")
LABELS = {
    "torch": "FP32 torch",
    "onnx": "FP32 onnxruntime",
    "int8-float": "INT8 emulation, float",
    "int8": "INT8 emulation, integer",
}


@dataclass
class SizeTiming:
    height: int
    width: int
    median_ms: Dict[str, float]
    ratio: Dict[str, float]
    identical: bool = True  # the float and integer emulations' int8 outputs, on this frame
    rounds_ms: Dict[str, List[float]] = field(default_factory=dict)


@dataclass
class BackendsBench:
    threads: int
    rounds: int
    image: str
    sizes: List[SizeTiming]

    def to_dict(self):
        return asdict(self)


def _backends(size: Tuple[int, int], threads: int, weights, int8_model: PathLike):
    from ..models.export import cached_onnx_export
    from ..quantize.resize import resize_model
    from ..runtime.backends import OnnxBackend, TorchBackend
    from ..runtime.emulation import EmulationBackend

    resized = resize_model(int8_model, *size)
    return {
        "torch": TorchBackend(weights),
        "onnx": OnnxBackend(model=cached_onnx_export(weights, *size), threads=threads),
        "int8-float": EmulationBackend(resized, threads=threads, arithmetic="float"),
        "int8": EmulationBackend(resized, threads=threads),
    }


def run_backends_bench(
    sizes: Sequence[Tuple[int, int]],
    image: PathLike,
    int8_model: PathLike,
    weights=None,
    threads: Optional[int] = None,
    rounds: int = 5,
    progress: bool = True,
) -> BackendsBench:
    """Median frame times and ratios to FP32 onnxruntime per size (see the module docstring)."""
    import torch

    from ..core.io import read_image
    from ..runtime.pipeline import SuperPoint
    from ..runtime.preprocess import fit_to_size, preprocess

    if rounds < 1:
        raise ConfigError(f"--rounds must be >= 1, got {rounds}")
    threads = threads or default_threads()
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    results = []
    try:
        bar = tqdm(total=len(sizes) * rounds, desc="bench backends", unit="round", disable=not progress)
        for height, width in sizes:
            backends = _backends((height, width), threads, weights, int8_model)
            picture = preprocess(fit_to_size(read_image(image), height, width)[0]).image
            inputs = {name: SuperPoint(b).encode(picture) for name, b in backends.items()}
            first = {name: backend.run(inputs[name]) for name, backend in backends.items()}  # warm-up
            same = all(np.array_equal(first["int8"][k], first["int8-float"][k]) for k in ("semi", "desc"))
            times: Dict[str, List[float]] = {name: [] for name in NAMES}
            for r in range(rounds):
                order = NAMES[r % len(NAMES) :] + NAMES[: r % len(NAMES)]
                for name in order:
                    t0 = time.perf_counter()
                    backends[name].run(inputs[name])
                    times[name].append(1e3 * (time.perf_counter() - t0))
                bar.update(1)
            median = {name: statistics.median(v) for name, v in times.items()}
            ratio = {name: median[name] / median[REFERENCE] for name in NAMES}
            results.append(SizeTiming(height, width, median, ratio, same, times))
        bar.close()
    finally:
        torch.set_num_threads(previous)
    return BackendsBench(threads, rounds, str(image), results)


def format_table(bench: BackendsBench) -> str:
    head = f"{'size (W×H)':<12}" + "".join(f" {LABELS[n]:>30}" for n in NAMES) + "  int8 outputs"
    lines = [
        f"backend frame time, median of {bench.rounds} alternating rounds, {bench.threads} intra-op thread(s), "
        f"({bench.image}); ms and ratio to FP32 onnxruntime",
        head,
    ]
    for s in bench.sizes:
        cells = "".join(f" {s.median_ms[n]:>20.1f} ms {s.ratio[n]:>5.2f}x" for n in NAMES)
        lines.append(f"{s.width}x{s.height:<7}" + cells + ("  identical" if s.identical else "  DIFFER"))
    return "\n".join(lines)
