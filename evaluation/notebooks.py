"""Settings the notebooks share: full-size runs by default, small inputs when $SUPERPOINT_DPU_NOTEBOOK_QUICK is set
(the test suite executes every notebook that way), and the data each one uses (bundled, or a path from the
environment). The notebooks read these and call the package; they hold no logic of their own."""

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Optional, Tuple

from ..core.artifacts import sample_path

QUICK_ENV = "SUPERPOINT_DPU_NOTEBOOK_QUICK"
ALL_SIZES_ENV = "SUPERPOINT_DPU_ALL_SIZES"  # notebook 02 off the board: all six paper sizes, not the small ones
OFF_BOARD_MAX_PIXELS = 240 * 320  # off the board the emulation runs on the CPU: sizes up to this many pixels
SEQUENCE_ENV = "SUPERPOINT_DPU_SEQUENCE"  # a TUM-format sequence folder for notebook 03
FRAMES_ENV = "SUPERPOINT_DPU_FRAMES"  # a folder of frames for notebook 02


@dataclass(frozen=True)
class NotebookSettings:
    """quick: small inputs; size: network input (H, W) where the notebook chooses it; rgbd / mono: the RGB-D and
    monocular sequences of notebook 03; frames: the frames of notebook 02; repeats: timed runs per measurement."""

    quick: bool
    size: Tuple[int, int]
    rgbd: Path
    mono: Path
    extra_sequence: Optional[Path]
    frames: Path
    repeats: int


def settings() -> NotebookSettings:
    quick = os.environ.get(QUICK_ENV, "") not in ("", "0")
    extra = os.environ.get(SEQUENCE_ENV)
    return NotebookSettings(
        quick=quick,
        size=(120, 160) if quick else (480, 640),
        rgbd=sample_path("icl_nuim_tum"),
        mono=sample_path("tum_fr2_desk"),
        extra_sequence=Path(extra) if extra else None,
        frames=Path(os.environ.get(FRAMES_ENV) or sample_path("tum_fr2_desk")),
        repeats=3 if quick else 20,
    )


def bench_plan(choice, config: NotebookSettings) -> Tuple[Dict[str, object], str]:
    """Arguments of evaluation.softmax_bench.run_softmax_bench for notebook 02: on the board the compiled xmodel
    at its own size (one xmodel is one size); elsewhere the INT8 emulation re-targeted to the paper's sizes up to
    240x320 (four of the six; all six with $SUPERPOINT_DPU_ALL_SIZES=1, which at 480x640 and 376x1241 takes the
    emulation's seconds per frame; two small ones, one round, in quick mode). ``plan["note"]`` says which."""
    from .softmax_bench import PAPER_SIZES

    model = getattr(choice.backend, "model_path", None)
    if choice.kind == "dpu":
        sizes = [tuple(choice.fixed_size)]
    elif config.quick:
        sizes = [(60, 80), (120, 160)]
    elif os.environ.get(ALL_SIZES_ENV, "") not in ("", "0"):
        sizes = [(h, w) for h, w, _ in PAPER_SIZES]
    else:
        sizes = [(h, w) for h, w, _ in PAPER_SIZES if h * w <= OFF_BOARD_MAX_PIXELS]
    skipped = [f"{h}x{w}" for h, w, _ in PAPER_SIZES if (h, w) not in sizes]
    note = f"sizes {', '.join(f'{h}x{w}' for h, w in sizes)}" + (
        f"; not run here: {', '.join(skipped)} (set ${ALL_SIZES_ENV}=1 for them)"
        if skipped and choice.kind != "dpu"
        else ""
    )
    plan = {"frame_folders": [config.frames], "backend": choice.kind, "model": model, "sizes": sizes}
    if config.quick:
        plan.update(rounds=1, min_pass_s=0.1, min_frames=2, max_frames=4)
    return plan, note


def expected_output(nb, title: str) -> str:
    """Markdown of an executed notebook (nbformat node): each code cell and the text it printed, pictures noted, so
    that a board user sees what to expect (docs/notebooks/, written by tools/render_notebooks.py)."""
    lines = [
        f"# {title}: expected output",
        "",
        "What the notebook printed on a PC (the INT8 DPU emulation, `SUPERPOINT_DPU_NOTEBOOK_QUICK=1`: small inputs),",
        "written by `python tools/render_notebooks.py`. On the board the backend line names the DPU, the times are the",
        "board's and the sizes are the full ones; the numbers of keypoints and matches are of the same order.",
        "",
    ]
    for cell in nb.cells:
        if cell.cell_type != "code":
            continue
        lines += ["```python", cell.source.rstrip(), "```", ""]
        text = "".join(o.get("text", "") for o in cell.outputs if o.get("output_type") == "stream").rstrip()
        text += "".join(
            o.get("data", {}).get("text/plain", "") for o in cell.outputs if o.get("output_type") == "execute_result"
        )
        if text:
            lines += ["```text", text, "```", ""]
        if any("image/png" in o.get("data", {}) for o in cell.outputs):
            lines += ["*(a picture)*", ""]
    return "\n".join(lines)


def code_blocks(markdown: str) -> list:
    """The ```python blocks of a markdown text, in order (to check a rendering against the notebook's cells)."""
    blocks, current = [], None
    for line in markdown.splitlines():
        if current is None and line == "```python":
            current = []
        elif current is not None and line == "```":
            blocks.append("\n".join(current))
            current = None
        elif current is not None:
            current.append(line)
    return blocks
