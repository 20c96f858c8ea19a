"""Every notebook runs top to bottom on the PC path (INT8 emulation), and on a fake board (tests/fakes on the
kernel's path: pynq_dpu + vart + xir built from the real sources, docs/TOOLCHAIN.md) it takes the DPU backend."""

import os
import sys
from pathlib import Path

import nbformat
import pytest

pytest.importorskip("nbclient", reason="needs the host or dev extras")
from conftest import INT8_SIZE
from nbclient import NotebookClient
from xmodel_factory import write_superpoint_xmodel

ROOT = Path(__file__).parent.parent
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
FAKES = Path(__file__).parent / "fakes"


def execute(path: Path, workdir: Path) -> nbformat.NotebookNode:
    """Run the notebook in a fresh kernel of this interpreter; any cell that raises fails the test."""
    nb = nbformat.read(path, as_version=4)
    client = NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(workdir)}})
    client.execute()
    return nb


def first_output(nb) -> str:
    for cell in nb.cells:
        if cell.cell_type == "code" and cell.outputs:
            return "".join(o.get("text", "") for o in cell.outputs if o.output_type == "stream")
    return ""


def images_in(nb) -> int:
    return sum("image/png" in o.get("data", {}) for c in nb.cells if c.cell_type == "code" for o in c.outputs)


@pytest.fixture
def pc_path(monkeypatch, int8_model, tmp_path):
    """The PC path with small inputs: the session's 120x160 INT8 model, a private output folder."""
    monkeypatch.setenv("SUPERPOINT_DPU_INT8", str(int8_model.model))
    monkeypatch.setenv("SUPERPOINT_DPU_NOTEBOOK_QUICK", "1")
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    monkeypatch.setenv("PATH", str(Path(sys.executable).parent) + os.pathsep + os.environ.get("PATH", ""))
    return tmp_path


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs_on_the_pc_path(path, pc_path):
    from superpoint_dpu.evaluation.notebooks import code_blocks, expected_output

    nb = execute(path, pc_path)
    doc = ROOT / "docs" / "notebooks" / f"{path.stem}.md"
    assert doc.is_file(), f"{doc} is missing: run `python tools/render_notebooks.py`"
    rendered, stored = expected_output(nb, path.stem), doc.read_text()
    assert code_blocks(stored) == code_blocks(rendered), f"{doc} is out of date: run `python tools/render_notebooks.py`"
    assert stored.count("```text") == rendered.count("```text")
    assert "INT8 DPU emulation" in first_output(nb) or path.stem.startswith("04")
    if not path.stem.startswith("04"):
        assert images_in(nb) >= 1


BOARD_NOTEBOOKS = [p for p in NOTEBOOKS if not p.stem.startswith("04")]  # 04 is the PC / docker side


@pytest.mark.parametrize("path", BOARD_NOTEBOOKS, ids=[p.stem for p in BOARD_NOTEBOOKS])
def test_notebook_takes_the_dpu_on_a_fake_board(path, pc_path, monkeypatch, int8_model):
    from superpoint_dpu.runtime.emulation import EmulationBackend

    emu = EmulationBackend(int8_model.model)
    xmodel = write_superpoint_xmodel(
        pc_path / "superpoint_kv260.xmodel",
        h=INT8_SIZE[0],
        w=INT8_SIZE[1],
        swap=True,
        softmax_fix_point=7,
        input_fix_point=emu.input.fix_point,
        fix_points={65: emu.outputs["semi"].fix_point, 256: emu.outputs["desc"].fix_point},
    )
    for name in ("dpu.bit", "dpu.xclbin"):
        (pc_path / name).write_bytes(b"")
    monkeypatch.setenv("PYTHONPATH", str(FAKES) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    monkeypatch.setenv("SUPERPOINT_DPU_BOARD", "kv260")
    monkeypatch.setenv("SUPERPOINT_DPU_BITSTREAM", str(pc_path / "dpu.bit"))
    monkeypatch.setenv("SUPERPOINT_DPU_XMODEL", str(xmodel))
    monkeypatch.setenv("FAKE_VART_INT8_MODEL", str(int8_model.model))
    nb = execute(path, pc_path)
    out = first_output(nb)
    assert "DPU on the kv260" in out and "fingerprint checked" in out
    assert "CPU subgraph 'subgraph_cpu'" in out
    assert images_in(nb) >= 1


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebooks_are_stored_without_outputs_or_logic(path):
    """The diff of a notebook is its code, and its code only calls the package, prints and plots."""
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code and all(not c.outputs and c.execution_count is None for c in code)
    for cell in code:
        lines = cell.source.splitlines()
        assert not any(line.lstrip().startswith(("def ", "class ", "lambda", "while ")) for line in lines), cell.source
    first = code[0].source
    assert "choose_backend" in first or "settings()" in first
