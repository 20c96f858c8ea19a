"""Settings the notebooks share: full-size runs by default, small inputs when $SUPERPOINT_DPU_NOTEBOOK_QUICK is set
(the test suite executes every notebook that way), and the data each one uses (bundled, or a path from the
environment). The notebooks read these and call the package; they hold no logic of their own."""
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Tuple

from .data import sample_path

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
