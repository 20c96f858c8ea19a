"""The SuperPoint pipeline: preprocess -> backend -> post-processing -> Features.

The same object runs on a PC (torch, onnxruntime, INT8 emulation) and on the board (DPU);
only the backend differs. Keypoints come back in the caller's pixel frame.
"""

import dataclasses
import time
from dataclasses import dataclass, field, replace
from typing import Dict, Iterable, Iterator, List, Optional, Tuple, Union

import numpy as np

from ..core.contract import DESC_CHANNELS, PLACEMENTS, PostprocessConfig, placement_name
from ..core.errors import ConfigError, ImageError
from ..core.pathlike import PathLike
from .auto import AutoPlacement
from .backends import Backend
from .postprocess import postprocess
from .preprocess import Preprocessed, float_input, preprocess, quantize_input
from .streaming import DEFAULT_QUEUE_SIZE, pipelined


@dataclass
class Features:
    """Keypoints [N, 2] (x, y) in the caller's pixels, scores [N], descriptors [N, 256] or None.

    ``timings`` holds seconds per stage (preprocess, backend, softmax, nms, descriptors, total);
    ``backend`` and ``softmax`` say what ran where; ``cells_evaluated`` is the fraction of cells
    whose softmax was computed.
    """

    keypoints: np.ndarray
    scores: np.ndarray
    descriptors: Optional[np.ndarray]
    image_size: Tuple[int, int]
    timings: Dict[str, float] = field(default_factory=dict)
    backend: str = ""
    softmax: str = "ps"
    cells_evaluated: float = 1.0

    def __len__(self) -> int:
        return len(self.keypoints)


@dataclass
class BackendRun:
    """One frame after the backend: the preprocessed input, the raw heads (None for a constant
    image, where the network is not run) and the preprocess/backend times in seconds."""

    pre: Preprocessed
    outputs: Optional[Dict[str, np.ndarray]]
    timings: Dict[str, float]


@dataclass
class Prepared:
    """One frame ready for the backend: the preprocessed image, the encoded backend input (None for a
    constant image, where the network is not run) and the preprocessing time in seconds."""

    pre: Preprocessed
    x: Optional[np.ndarray]
    preprocess_s: float


class SuperPoint:
    """Detect SuperPoint keypoints and descriptors with any backend.

    ``backend`` is a backend object (runtime/backends.py's ``Backend``) or a name ("torch", "onnx", "int8", "dpu");
    ``weights`` and ``model`` select the weights file and the model file for named backends. ``config`` holds the
    detection parameters and the softmax placement; keyword ``options`` (softmax, threshold, nms_radius, border,
    max_keypoints) override its fields. Placement ``auto`` chooses per stream (runtime/auto.py); ``notes`` says
    what the backend and the choice did.
    """

    def __init__(
        self,
        backend: Union[str, Backend] = "torch",
        weights: Optional[PathLike] = None,
        model: Optional[PathLike] = None,
        config: Optional[PostprocessConfig] = None,
        descriptors: bool = True,
        **options,
    ):
        fields = {f.name for f in dataclasses.fields(PostprocessConfig)}
        unknown = sorted(set(options) - fields)
        if unknown:
            raise ConfigError(f"unknown SuperPoint option(s) {unknown}; the detection options are {sorted(fields)}")
        self.config = replace(config or PostprocessConfig(), **options)
        if isinstance(backend, str):
            from .backends import make_backend

            backend = make_backend(backend, weights=weights, model=model)
        if not isinstance(backend, Backend):
            missing = [
                a for a in ("name", "input", "outputs", "fixed_size", "softmax", "run") if not hasattr(backend, a)
            ]
            raise ConfigError(
                f"{type(backend).__name__} is not a backend: it lacks {missing} "
                "(the Backend protocol, runtime/backends.py)"
            )
        self.backend = backend
        self.descriptors = descriptors
        available = tuple(p for p in PLACEMENTS if p != "ps-int8" or backend.softmax is not None)
        self.auto = AutoPlacement(available) if self.config.softmax == "auto" else None

    @property
    def notes(self) -> List[str]:
        """What the backend says about itself, and what placement ``auto`` chose and why."""
        notes = list(getattr(self.backend, "notes", []))
        return notes + ([self.auto.reason] if self.auto is not None and self.auto.reason else [])

    def encode(self, image: np.ndarray) -> np.ndarray:
        """The backend input for a preprocessed [H, W] image: float32, or int8 with its fix point."""
        info = self.backend.input
        if info.dtype == "int8":
            return quantize_input(image, info.fix_point)
        return float_input(image)

    def detect(self, image: Union[np.ndarray, PathLike]) -> Features:
        """Features of one image (array: grey/BGR/BGRA, uint8/uint16/float in [0, 1]; or a path)."""
        return self.report(self.run_backend(image))

    def detect_placements(self, image: Union[np.ndarray, PathLike], placements) -> Dict[str, Features]:
        """Features for several softmax placements from one backend run: {placement: Features}."""
        return self.finish(self.run_backend(image), placements)

    def stream(
        self, frames: Iterable[Union[np.ndarray, PathLike]], queue_size: int = DEFAULT_QUEUE_SIZE
    ) -> Iterator[Features]:
        """Features of each frame, in order, with the backend of the next frame overlapping the
        post-processing of this one (runtime/streaming.py: a worker thread, a bounded queue).

        The worker preprocesses frame n+1 before it hands over frame n, so that the
        post-processing of frame n runs while the worker waits on the backend, not against the
        worker's own Python work for the GIL. Breaking out of the loop, or an error in either
        stage, stops and joins the worker; the error is raised here.
        """
        return pipelined(frames, self.execute, self.report, queue_size, prepare=self.prepare)

    def run_backend(self, image: Union[np.ndarray, PathLike]) -> BackendRun:
        """The first half of ``detect``: preprocess, encode and run the backend."""
        return self.execute(self.prepare(image))

    def prepare(self, image: Union[np.ndarray, PathLike]) -> Prepared:
        """Preprocess and encode one image for the backend (``execute``)."""
        t0 = time.perf_counter()
        pre = preprocess(image)
        fixed = self.backend.fixed_size
        if fixed is not None and pre.size != tuple(fixed):
            raise ImageError(
                f"the model takes {fixed[0]}x{fixed[1]} (HxW) but the image gives {pre.size[0]}x{pre.size[1]} "
                f"after cropping to multiples of 8; resize the image or use a model of this size "
                f"(superpoint-dpu export --height {pre.size[0]} --width {pre.size[1]})"
            )
        x = None if float(pre.image.max()) == float(pre.image.min()) else self.encode(pre.image)
        return Prepared(pre, x, time.perf_counter() - t0)

    def execute(self, prepared: Prepared) -> BackendRun:
        """Run the backend on a ``prepare``d frame: the raw heads and the stage times."""
        if prepared.x is None:
            return BackendRun(prepared.pre, None, {"preprocess": prepared.preprocess_s, "backend": 0.0})
        t1 = time.perf_counter()
        outputs = self.backend.run(prepared.x)
        return BackendRun(
            prepared.pre, outputs, {"preprocess": prepared.preprocess_s, "backend": time.perf_counter() - t1}
        )

    def report(self, run: BackendRun) -> Features:
        """The Features of one backend run with the configured placement (``auto``: probe, then the choice)."""
        if self.auto is None:
            return self.finish(run, (self.config.softmax,))[self.config.softmax]
        results = self.finish(run, self.auto.placements(run.pre.size))
        if run.outputs is None:
            return next(iter(results.values()))
        return results[self.auto.record(run.timings["preprocess"] + run.timings["backend"], results)]

    def finish(self, run: BackendRun, placements) -> Dict[str, Features]:
        """The second half of ``detect``: post-process one backend run for each placement."""
        pre = run.pre
        if run.outputs is None:
            return {p: self._no_features(pre, run.timings["preprocess"], placement_name(p)) for p in placements}
        fix_points = {role: info.fix_point for role, info in self.backend.outputs.items()}
        result = {}
        for asked in placements:
            placement = placement_name(asked)
            t3 = time.perf_counter()
            det = postprocess(
                run.outputs, fix_points, replace(self.config, softmax=placement), self.descriptors, self.backend.softmax
            )
            keypoints = det.keypoints + np.array(pre.offset, np.float32)
            timings = {**run.timings, **det.timings}
            timings["total"] = run.timings["preprocess"] + run.timings["backend"] + time.perf_counter() - t3
            result[asked] = Features(
                keypoints,
                det.scores,
                det.descriptors,
                pre.source_size,
                timings,
                self.backend.name,
                placement,
                det.cells_evaluated,
            )
        return result

    def _no_features(self, pre, elapsed: float, placement: str) -> Features:
        """A constant image has no features. The network is not run: its response there is an
        artefact of its biases (the default weights fire a periodic grid on a black frame)."""
        timings = {k: 0.0 for k in ("backend", "softmax", "nms", "descriptors")}
        timings["preprocess"] = timings["total"] = elapsed
        desc = np.zeros((0, DESC_CHANNELS), np.float32) if self.descriptors else None
        return Features(
            np.zeros((0, 2), np.float32),
            np.zeros(0, np.float32),
            desc,
            pre.source_size,
            timings,
            self.backend.name,
            placement,
            0.0,
        )
