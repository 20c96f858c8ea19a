"""Record what the board-side checks will replay: run on the host (onnxruntime, the INT8 emulation as the fake
DPU), it writes into OUT_DIR the INT8 model, a matching compiled-xmodel look-alike, an empty bitstream and
.xclbin, and ``replay.npz``: every DPU run of board-check and of notebooks 01-03 on the fake board.

    python tests/board_env/record.py OUT_DIR

``make board-test`` runs it, then the board-side tests in a venv that has only the installed wheel, numpy 1.26
and no torch, onnx, onnxruntime or amd-quark (tests/board_env/test_installed_wheel.py), where the fake DPU
replays this file.
"""

import os
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
TESTS = HERE.parent
ROOT = TESTS.parent
SIZE = (120, 160)
BOARD_NOTEBOOKS = ("01_detect_and_match", "02_softmax_placement", "03_visual_odometry")


def fake_board_env(out: Path, **extra) -> dict:
    """The environment of a process on the fake board whose files are in ``out``."""
    return dict(
        os.environ,
        PYTHONPATH=str(TESTS / "fakes"),
        SUPERPOINT_DPU_BOARD="kv260",
        SUPERPOINT_DPU_BITSTREAM=str(out / "dpu.bit"),
        SUPERPOINT_DPU_XMODEL=str(out / "superpoint_kv260.xmodel"),
        SUPERPOINT_DPU_NOTEBOOK_QUICK="1",
        FAKE_BOARD_ROOT=str(out / "board"),
        MPLBACKEND="module://matplotlib_inline.backend_inline",
        **extra,
    )


def execute_notebook(path: Path, workdir: Path, env: dict):
    """Run a notebook in a fresh kernel of this interpreter with ``env``; a cell that raises fails."""
    import nbformat
    from nbclient import NotebookClient

    saved = dict(os.environ)
    os.environ.clear()
    os.environ.update(env)
    os.environ["PATH"] = str(Path(sys.executable).parent) + os.pathsep + saved.get("PATH", "")
    try:
        nb = nbformat.read(str(path), as_version=4)
        NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(workdir)}}).execute()
    finally:
        os.environ.clear()
        os.environ.update(saved)
    return nb


def main(out: Path) -> int:
    sys.path.insert(0, str(TESTS))
    from xmodel_factory import write_superpoint_xmodel

    from superpoint_dpu.quantize.default_model import default_int8_model
    from superpoint_dpu.runtime.emulation import EmulationBackend

    out.mkdir(parents=True, exist_ok=True)
    model = Path(default_int8_model(None, *SIZE))
    (out / "superpoint_int8.onnx").write_bytes(model.read_bytes())
    emu = EmulationBackend(model)
    write_superpoint_xmodel(
        out / "superpoint_kv260.xmodel",
        h=SIZE[0],
        w=SIZE[1],
        swap=True,
        softmax_fix_point=7,
        input_fix_point=emu.input.fix_point,
        fix_points={65: emu.outputs["semi"].fix_point, 256: emu.outputs["desc"].fix_point},
    )
    for name in ("dpu.bit", "dpu.xclbin"):
        (out / name).write_bytes(b"")
    replay = out / "replay.npz"
    replay.unlink(missing_ok=True)
    env = fake_board_env(out, FAKE_VART_INT8_MODEL=str(model), FAKE_VART_RECORD=str(replay))
    check = [
        sys.executable,
        "-m",
        "superpoint_dpu.cli",
        "board-check",
        "--max-frames",
        "4",
        "--rounds",
        "1",
        "--min-pass-s",
        "0.05",
        "--json",
        str(out / "host_board_check.json"),
        "--record",
        str(out / "host_board_check.npz"),
        "--int8",
        str(model),
    ]
    subprocess.run(check, env=env, cwd=str(out), check=True)
    for name in BOARD_NOTEBOOKS:
        execute_notebook(ROOT / "notebooks" / f"{name}.ipynb", out, env)
        print(f"recorded notebook {name} on the fake board")
    print(f"wrote {replay} and the fake board's files in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1]).resolve()))
