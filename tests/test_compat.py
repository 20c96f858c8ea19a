"""Code that the Vitis AI 2.5 docker runs (Python 3.7, PyTorch 1.10) must stay 3.7-compatible."""

import subprocess
import sys
from pathlib import Path

from conftest import requires

ROOT = Path(__file__).resolve().parents[1]
DOCKER_SIDE = [
    ROOT / "models",
    ROOT / "runtime" / "errors.py",
    ROOT / "runtime" / "__init__.py",
    ROOT / "runtime" / "lazy.py",
    ROOT / "superpoint_dpu" / "__init__.py",
    ROOT / "quantize" / "vitis.py",
]


@requires("vermin")
def test_docker_side_code_parses_on_python_3_7():
    vermin = Path(sys.executable).parent / "vermin"
    assert vermin.exists(), "vermin is part of the [dev] extra"
    cmd = [str(vermin), "--target=3.7-", "--violations", "--no-tips", "--eval-annotations", *map(str, DOCKER_SIDE)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr


BOARD_SIDE = ("runtime", "compile", "overlays", "evaluation")
HEAVY = ("torch", "onnx", "onnxruntime", "matplotlib", "evo", "brevitas", "onnxruntime.quantization", "numba")
COMPILED = {"kernels"}  # runtime/kernels.py is numba itself, imported only by runtime.compiled.kernels()


def test_board_side_modules_import_nothing_heavy():
    """Every module the board may load imports numpy/OpenCV/protobuf only; the rest is imported where used (numba
    too: the compiled post-processing is optional)."""
    modules = [
        f"superpoint_dpu.{folder}.{path.stem}"
        for folder in BOARD_SIDE
        for path in sorted((ROOT / folder).glob("*.py"))
        if path.stem != "__init__" and path.stem not in COMPILED
    ]
    from conftest import heavy_imports

    assert len(modules) > 30 and heavy_imports(modules, HEAVY) == []
