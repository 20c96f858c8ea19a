"""Settings the notebooks share: full-size runs by default, small inputs when $SUPERPOINT_DPU_NOTEBOOK_QUICK is set
(the test suite executes every notebook that way), and the data each one uses (bundled, or a path from the
environment). The notebooks read these and call the package; they hold no logic of their own."""

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Optional, Tuple

from ..core.artifacts import sample_path

QUICK_ENV = "SUPERPOINT_DPU_NOTEBOOK_QUICK"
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


def bench_plan(choice, config: NotebookSettings) -> Dict[str, object]:
    """Arguments of evaluation.softmax_bench.run_softmax_bench for notebook 02: on the board the compiled xmodel
    at its own size (one xmodel is one size); elsewhere the INT8 emulation re-targeted to the paper's six sizes
    (two small ones, one round, in quick mode)."""
    from .softmax_bench import PAPER_SIZES

    model = getattr(choice.backend, "model_path", None)
    if choice.kind == "dpu":
        sizes = [tuple(choice.fixed_size)]
    elif config.quick:
        sizes = [(60, 80), (120, 160)]
    else:
        sizes = [(h, w) for h, w, _ in PAPER_SIZES]
    plan = {"frame_folders": [config.frames], "backend": choice.kind, "model": model, "sizes": sizes}
    if config.quick:
        plan.update(rounds=1, min_pass_s=0.1, min_frames=2, max_frames=4)
    return plan
