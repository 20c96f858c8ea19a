"""``superpoint-dpu board-check``: the one-command acceptance run for a board owner.

On a KV260 (or any supported board) it runs every pre-check, programs the overlay and loads the xmodel, runs the
frames with one runner and with several (the outputs must be the same), records the DPU's raw int8 outputs to an
``.npz``, and measures this board's version of the paper's Tables II and III (per softmax placement: inference,
softmax and rest times, serial and streamed FPS, matches between consecutive frames). Everything goes to one JSON
file to send back.

Given the INT8 QDQ model with the same fix points (``--int8 MODEL_int8.onnx``) where onnxruntime is installed (a
PC; the board has none), the recorded outputs are compared byte for byte with the emulation: per tensor, how
many bytes differ and by how much. On the board, copy the ``.npz`` to a PC and run
``superpoint-dpu board-check --compare RECORDING.npz --int8 MODEL_int8.onnx`` there. This is how the
emulation-against-hardware gap is measured the first time someone runs it on a board.

The recording holds ``input`` [N, H, W, 1], ``semi`` [N, h, w, 65] and ``desc`` [N, h, w, 256], int8, stacked,
plus ``fix_points`` (input, semi, desc); tests/fakes/vart.py replays this format.

Board-side module: numpy and OpenCV at import; the backends import what they need.
"""

import os
import platform
import sys
import threading
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np

from ..core.errors import ConfigError, SuperPointDpuError
from ..core.io import PathLike, read_image, write_bytes_atomic
from ..runtime.preprocess import fit_to_size

ROLES = ("semi", "desc")
DEFAULT_FRAMES = ("tum_fr2_desk",)  # bundled consecutive frames (sample data)


@dataclass
class TensorDiff:
    """One output tensor of the DPU against the emulation: bytes compared and how they differ."""

    role: str
    fix_point_dpu: int
    fix_point_emulation: int
    bytes: int
    differing: int
    max_abs_lsb: int
    one_lsb: int
    first_index: Optional[List[int]] = None

    @property
    def identical(self) -> bool:
        return self.differing == 0 and self.fix_point_dpu == self.fix_point_emulation


@dataclass
class BoardCheck:
    """What board-check did and measured; ``to_dict`` is the JSON report."""

    board: str
    xmodel: str
    xmodel_sha256: str
    fingerprint: str
    size: List[int]
    fix_points: Dict[str, int]
    notes: List[str]
    frames: List[str]
    one_runner_ms: float
    threads: int
    threaded_fps: float
    threaded_identical: bool
    threaded_differing_frames: int
    recording: str
    comparison: List[TensorDiff] = field(default_factory=list)
    comparison_note: str = ""
    placements: Dict[str, dict] = field(default_factory=dict)
    environment: Dict[str, str] = field(default_factory=dict)

    def to_dict(self) -> dict:
        out = asdict(self)
        for row, diff in zip(out["comparison"], self.comparison):
            row["identical"] = diff.identical
        return out


def _sha256(path: Path) -> str:
    import hashlib

    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _environment() -> Dict[str, str]:
    import cv2

    env = {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "numpy": np.__version__,
        "opencv": cv2.__version__,
    }
    module = sys.modules.get("pynq_dpu")
    if module is not None:
        env["pynq_dpu"] = str(getattr(module, "__version__", "unknown"))
        env["pynq_dpu_path"] = str(getattr(module, "__file__", ""))
    return env


def load_frames(folders: Sequence[PathLike], size, max_frames: int) -> List[tuple]:
    """[(name, image fitted to ``size``)] of the first ``max_frames`` images of ``folders`` in name order."""
    from ..evaluation.softmax_bench import list_frames

    paths = [p for folder in folders for p in list_frames(folder)][:max_frames]
    if len(paths) < 2:
        raise ConfigError(
            f"board-check needs at least 2 consecutive frames, found {len(paths)} in "
            f"{', '.join(str(f) for f in folders)}; give a folder of frames with --frames"
        )
    return [(str(p), fit_to_size(read_image(p), *size)[0]) for p in paths]


def encode_frames(sp, images) -> List[np.ndarray]:
    """The int8 backend inputs of (name, image) frames, prepared once by the pipeline's own preprocessing."""
    inputs = []
    for name, image in images:
        x = sp.prepare(image).x
        if x is None:
            raise ConfigError(f"frame {name} is constant: the network is not run on it; give frames with content")
        inputs.append(x)
    return inputs


def record_runs(backend, inputs: List[np.ndarray]) -> Dict[str, np.ndarray]:
    """The backend's raw heads for each int8 input [1, H, W, 1], stacked: {"input", "semi", "desc"}."""
    outs = [backend.run(x) for x in inputs]
    return {"input": np.concatenate(inputs), **{r: np.concatenate([o[r] for o in outs]) for r in ROLES}}


def write_recording(path: PathLike, runs: Dict[str, np.ndarray], fix_points: Dict[str, int]) -> Path:
    """The recording as an .npz, written atomically."""
    import io

    buffer = io.BytesIO()
    np.savez_compressed(buffer, fix_points=np.array([fix_points[k] for k in ("input",) + ROLES], np.int64), **runs)
    return write_bytes_atomic(path, buffer.getvalue())


def read_recording(path: PathLike):
    """(runs, fix points) of a recording; ConfigError naming the file when it is not one."""
    try:
        with np.load(str(path)) as data:
            runs = {k: data[k] for k in ("input",) + ROLES}
            fix = [int(v) for v in data["fix_points"]]
    except (OSError, ValueError, KeyError) as exc:
        raise ConfigError(
            f"{path} is not a board-check recording (.npz with input, semi, desc, fix_points): {exc}"
        ) from None
    return runs, dict(zip(("input",) + ROLES, fix))


def compare(runs: Dict[str, np.ndarray], fix_points: Dict[str, int], emulation) -> List[TensorDiff]:
    """Each recorded head against the emulation run on the recorded inputs, byte for byte."""
    expected = record_runs(emulation, [x[None] for x in runs["input"]])
    diffs = []
    for role in ROLES:
        got, want = runs[role].astype(np.int16), expected[role].astype(np.int16)
        delta = np.abs(got - want)
        where = np.argwhere(delta > 0)
        diffs.append(
            TensorDiff(
                role,
                fix_points[role],
                emulation.outputs[role].fix_point,
                int(delta.size),
                int((delta > 0).sum()),
                int(delta.max(initial=0)),
                int((delta == 1).sum()),
                where[0].tolist() if len(where) else None,
            )
        )
    return diffs


def _emulation_for(int8_model: PathLike, size, input_fix_point: int):
    from ..runtime.emulation import EmulationBackend

    emu = EmulationBackend(int8_model)
    if tuple(emu.fixed_size) != tuple(size):
        raise ConfigError(
            f"{Path(int8_model).name} takes {emu.fixed_size[0]}x{emu.fixed_size[1]} but the xmodel "
            f"{size[0]}x{size[1]}: give the INT8 model of the xmodel's size"
        )
    if emu.input.fix_point != input_fix_point:
        raise ConfigError(
            f"{Path(int8_model).name} quantises its input with fix point {emu.input.fix_point}, the "
            f"xmodel with {input_fix_point}: give the INT8 model the xmodel was made from"
        )
    return emu


def compare_recording(recording: PathLike, int8_model: PathLike) -> List[TensorDiff]:
    """``--compare``: a recording made on a board against the emulation of ``int8_model``, on a PC."""
    runs, fix_points = read_recording(recording)
    emu = _emulation_for(int8_model, runs["input"].shape[1:3], fix_points["input"])
    return compare(runs, fix_points, emu)


def _threaded(backend, inputs: List[np.ndarray], threads: int):
    """Run ``inputs`` on ``threads`` threads at once; (outputs in input order, frames per second)."""
    import time

    results: List[Optional[Dict[str, np.ndarray]]] = [None] * len(inputs)
    errors: List[BaseException] = []
    todo = list(range(len(inputs)))

    def work():
        while True:
            try:
                index = todo.pop()
            except IndexError:
                return
            try:
                results[index] = backend.run(inputs[index])
            except Exception as exc:  # reported to the caller after the join
                errors.append(exc)
                return

    workers = [threading.Thread(target=work) for _ in range(threads)]
    t0 = time.perf_counter()
    for w in workers:
        w.start()
    for w in workers:
        w.join()
    elapsed = time.perf_counter() - t0
    if errors:
        raise errors[0]
    return results, len(inputs) / elapsed


def run_board_check(
    xmodel: PathLike,
    board: Optional[str] = None,
    bitstream: Optional[PathLike] = None,
    frames: Optional[Sequence[PathLike]] = None,
    max_frames: int = 8,
    threads: int = 2,
    int8_model: Optional[PathLike] = None,
    record: Optional[PathLike] = None,
    rounds: int = 3,
    min_pass_s: float = 2.0,
    progress: bool = True,
) -> BoardCheck:
    """The whole acceptance run on this board (see the module docstring)."""
    import time

    from ..core.artifacts import sample_path
    from ..core.contract import PLACEMENTS
    from ..runtime.dpu import DpuBackend, check_deployable
    from ..runtime.pipeline import SuperPoint
    from .softmax_bench import bench_size

    if threads < 2:
        raise ConfigError(f"--threads must be at least 2 (the check compares one runner with several), got {threads}")
    if max_frames < 2 or rounds < 1:
        raise ConfigError(f"--max-frames must be >= 2 and --rounds >= 1, got {max_frames} and {rounds}")
    xmodel = Path(xmodel)
    _, verdict = check_deployable(xmodel, board)
    from ..overlays.boards import load_overlay

    overlay = load_overlay(verdict.board, bitstream)
    single = DpuBackend(xmodel, overlay=overlay, board=verdict.board)
    size = single.fixed_size
    fix_points = {"input": single.input.fix_point, **{r: single.outputs[r].fix_point for r in ROLES}}
    folders = list(frames) if frames else [sample_path(name) for name in DEFAULT_FRAMES]
    images = load_frames(folders, size, max_frames)
    sp = SuperPoint(single)
    inputs = encode_frames(sp, images)
    t0 = time.perf_counter()
    runs = record_runs(single, inputs)
    one_ms = 1e3 * (time.perf_counter() - t0) / len(inputs)
    record = Path(record or f"board_check_{verdict.board}.npz")
    write_recording(record, runs, fix_points)
    several = DpuBackend(xmodel, overlay=overlay, board=verdict.board, threads=threads)
    outputs, threaded_fps = _threaded(several, inputs, threads)
    differing = sum(not all(np.array_equal(out[r], runs[r][k][None]) for r in ROLES) for k, out in enumerate(outputs))
    notes = list(single.notes) + [n for n in several.notes[1:] if n not in single.notes]
    result = BoardCheck(
        verdict.board,
        str(xmodel),
        _sha256(xmodel),
        f"0x{verdict.expected_fingerprint:x}",
        list(size),
        fix_points,
        notes,
        [name for name, _ in images],
        one_ms,
        threads,
        threaded_fps,
        differing == 0,
        differing,
        str(record),
        environment=_environment(),
    )
    if int8_model is not None:
        try:
            emu = _emulation_for(int8_model, size, fix_points["input"])
        except SuperPointDpuError as exc:
            result.comparison_note = f"not compared: {exc}"
        else:
            result.comparison = compare(runs, fix_points, emu)
    else:
        result.comparison_note = (
            f"not compared: give --int8 MODEL_int8.onnx where onnxruntime is installed, or "
            f"copy {record.name} to a PC and run `superpoint-dpu board-check --compare "
            f"{record.name} --int8 MODEL_int8.onnx`"
        )
    placements = PLACEMENTS if single.softmax is not None else tuple(p for p in PLACEMENTS if p != "ps-int8")
    fitted = [image for _, image in images]
    _, table = bench_size(
        lambda p: SuperPoint(single, softmax=p), fitted, placements, rounds=rounds, warmup=1, min_pass_s=min_pass_s
    )
    result.placements = {p: asdict(r) for p, r in table.items()}
    return result


def format_diffs(diffs: List[TensorDiff]) -> List[str]:
    lines = []
    for d in diffs:
        head = f"  {d.role:<5}"
        if d.fix_point_dpu != d.fix_point_emulation:
            lines.append(f"{head} fix points differ: DPU {d.fix_point_dpu}, emulation {d.fix_point_emulation}")
        if d.differing == 0:
            lines.append(f"{head} identical ({d.bytes} bytes)")
        else:
            lines.append(
                f"{head} {d.differing} of {d.bytes} bytes differ ({d.one_lsb} by 1 LSB, at most "
                f"{d.max_abs_lsb} LSB); first at [frame, y, x, channel] = {d.first_index}"
            )
    return lines


def format_board_check(result: BoardCheck) -> str:
    """The report for the terminal: pre-checks, runners, bit-exactness, and Tables II/III for this board."""
    from .softmax_bench import PAPER_TABLE_II

    h, w = result.size
    lines = [
        f"board-check on the {result.board}: {Path(result.xmodel).name} ({h}x{w}, fingerprint "
        f"{result.fingerprint}, sha256 {result.xmodel_sha256[:16]}...)",
        f"fix points: input {result.fix_points['input']}, semi {result.fix_points['semi']}, desc "
        f"{result.fix_points['desc']}",
    ]
    lines += [f"  {note}" for note in result.notes]
    lines.append(
        f"frames: {len(result.frames)}; one runner {result.one_runner_ms:.2f} ms per frame; "
        f"{result.threads} runners on {result.threads} threads {result.threaded_fps:.1f} frames/s, outputs "
        + (
            "identical to one runner's"
            if result.threaded_identical
            else f"DIFFERENT from one runner's in {result.threaded_differing_frames} frames"
        )
    )
    lines.append(f"raw int8 outputs recorded in {result.recording}")
    lines.append("DPU against the INT8 emulation, byte for byte:")
    lines += format_diffs(result.comparison) if result.comparison else [f"  {result.comparison_note}"]
    paper = PAPER_TABLE_II.get((h, w))
    lines.append("")
    lines.append(
        f"{'placement':<10} {'inference ms':>12} {'softmax ms':>10} {'rest ms':>8} {'serial FPS':>10} "
        f"{'stream FPS':>10} {'matches':>8}"
    )
    for placement, r in result.placements.items():
        lines.append(
            f"{placement:<10} {r['backend_ms']:>12.2f} {r['softmax_ms']:>10.2f} {r['rest_ms']:>8.2f} "
            f"{r['serial_fps']:>10.1f} {r['stream_fps']:>10.1f} {r['matches']:>8.1f}"
        )
    if paper:
        lines.append(
            f'paper, KV260 {w}x{h}: PS softmax {paper[0]} FPS ({paper[1]} matches), "DPU softmax" '
            f"{paper[2]} FPS ({paper[3]} matches)"
        )
    return "\n".join(lines)


def default_xmodel() -> Path:
    """$SUPERPOINT_DPU_XMODEL, else ./superpoint_kv260.xmodel (as choose_backend looks)."""
    from ..runtime.choose import DEFAULT_XMODEL, XMODEL_ENV

    return Path(os.environ.get(XMODEL_ENV) or DEFAULT_XMODEL)
