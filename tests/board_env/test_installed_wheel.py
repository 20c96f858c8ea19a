"""The board side as a board user gets it: the wheel installed, without the host extras, in a venv with numpy 1.26
and an OpenCV built for it, as on Kria-PYNQ; no torch, onnx, onnxruntime or amd-quark. ``make board-test`` builds
that venv and runs this file there, on the fake board (tests/fakes), whose DPU replays what
tests/board_env/record.py recorded on the host (the board has no onnxruntime, so the emulation cannot run here).

Skipped unless $SUPERPOINT_DPU_BOARD_ENV names the folder record.py wrote.
"""

import importlib
import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest
from record import BOARD_NOTEBOOKS, execute_notebook, fake_board_env

RECORDED = os.environ.get("SUPERPOINT_DPU_BOARD_ENV")
pytestmark = pytest.mark.skipif(
    not RECORDED, reason="the board-environment job (make board-test) sets $SUPERPOINT_DPU_BOARD_ENV"
)
HOST_ONLY = ("torch", "onnx", "onnxruntime", "quark", "brevitas")
BOARD_SIDE = ("runtime", "compile", "overlays", "evaluation")


@pytest.fixture
def board(tmp_path):
    """The recorded fake board's files, and the environment of a process on it that replays the recording."""
    out = Path(RECORDED)
    env = fake_board_env(out, FAKE_VART_REPLAY=str(out / "replay.npz"))
    env["FAKE_BOARD_ROOT"] = str(tmp_path / "board")
    env["PATH"] = str(Path(sys.executable).parent) + os.pathsep + env.get("PATH", "")
    return out, env


def test_this_is_the_boards_environment_with_the_installed_wheel():
    import numpy

    import superpoint_dpu

    assert numpy.__version__.startswith("1.26."), numpy.__version__
    assert [m for m in HOST_ONLY if importlib.util.find_spec(m) is not None] == []
    # what the README's board install brings and the notebooks need: matplotlib (01, 02) and evo (03), the [eval] extra
    assert [
        m for m in ("matplotlib", "evo", "cv2", "tqdm", "google.protobuf") if importlib.util.find_spec(m) is None
    ] == []
    package = Path(superpoint_dpu.__file__).resolve()
    assert Path(sys.prefix).resolve() in package.parents, f"{package} is not the installed wheel"
    for name in (
        "data/boat_gf/H_1_2",
        "data/tum_fr2_desk/rgb.txt",
        "data/xmodels/tf2_custom_op_vai25_kv260.xmodel",
        "notebooks/01_detect_and_match.ipynb",
    ):
        assert (package.parent / name).is_file(), name


def test_every_board_side_module_imports_without_the_host_packages():
    import superpoint_dpu

    root = Path(superpoint_dpu.__file__).parent
    modules = [
        f"superpoint_dpu.{folder}.{p.stem}"
        for folder in BOARD_SIDE
        for p in sorted((root / folder).glob("*.py"))
        if p.stem not in ("__init__", "kernels")  # runtime/kernels.py is numba code, loaded only where numba is
    ]
    code = (
        "import importlib, sys\n"
        f"for name in {modules!r}:\n"
        "    importlib.import_module(name)\n"
        "from superpoint_dpu.runtime.compiled import kernels\n"
        "assert kernels() is None, 'no numba here: the numpy post-processing'\n"
        "print(','.join(sorted(m for m in ('matplotlib', 'evo', 'scipy', 'pandas', 'numba') if m in sys.modules)))"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert len(modules) > 30 and proc.stdout.strip() == ""


def test_board_check_runs_on_the_fake_board_from_the_wheel(board, tmp_path):
    out, env = board
    proc = subprocess.run(
        [
            "superpoint-dpu",
            "board-check",
            "--max-frames",
            "4",
            "--rounds",
            "1",
            "--min-pass-s",
            "0.05",
            "--json",
            str(tmp_path / "board_check.json"),
            "--record",
            str(tmp_path / "board_check_kv260.npz"),
        ],
        env=env,
        cwd=str(tmp_path),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "board-check on the kv260" in proc.stdout and "outputs identical to one runner's" in proc.stdout
    assert "not compared: give --int8" in proc.stdout and (tmp_path / "board_check.json").is_file()
    for placement in ("ps", "ps-sparse", "ps-int8"):
        assert any(line.startswith(placement + " ") for line in proc.stdout.splitlines())
    recording = tmp_path / "board_check_kv260.npz"
    host = os.environ.get("SUPERPOINT_DPU_HOST_CLI")
    if host:  # back on the PC, where onnxruntime is: the board's recording against the emulation
        compare = subprocess.run(
            [host, "board-check", "--compare", str(recording), "--int8", str(out / "superpoint_int8.onnx")],
            capture_output=True,
            text=True,
            timeout=600,
        )
        print(compare.stdout)
        assert compare.returncode == 0, compare.stdout + compare.stderr
        assert "semi  identical" in compare.stdout and "desc  identical" in compare.stdout


@pytest.mark.parametrize("name", BOARD_NOTEBOOKS)
def test_notebook_runs_on_the_fake_board_from_the_wheel(board, tmp_path, name):
    import superpoint_dpu

    _, env = board
    notebook = Path(superpoint_dpu.__file__).parent / "notebooks" / f"{name}.ipynb"
    nb = execute_notebook(notebook, tmp_path, env)
    first = next(c for c in nb.cells if c.cell_type == "code")
    text = "".join(o.get("text", "") for o in first.outputs if o.output_type == "stream")
    assert "DPU on the kv260" in text and "fingerprint checked" in text, text
    images = sum("image/png" in o.get("data", {}) for c in nb.cells if c.cell_type == "code" for o in c.outputs)
    assert images >= 1


def test_the_on_board_suite_passes_on_the_fake_board(board, tmp_path):
    """tests/board runs on real hardware only; here it runs on the fake board, so that it cannot rot unseen."""
    _, env = board
    env = dict(env, SUPERPOINT_DPU_BOARD_SUITE_ON_FAKE="1")
    suite = Path(__file__).resolve().parents[1] / "board"
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-m", "board", str(suite)],
        env=env,
        cwd=str(tmp_path),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0 and "5 passed" in proc.stdout, proc.stdout[-3000:] + proc.stderr[-3000:]
