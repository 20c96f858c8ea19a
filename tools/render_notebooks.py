"""Execute every notebook on the PC path in quick mode and write docs/notebooks/<name>.md: each cell's code and what
it printed, the expected output a board user compares with. tests/test_notebooks.py checks the files are current.

Usage, from the repository root with the host extras installed: ``python tools/render_notebooks.py``
"""

import os
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    import nbformat
    from nbclient import NotebookClient

    from superpoint_dpu.core.io import write_text_atomic
    from superpoint_dpu.evaluation.notebooks import QUICK_ENV, expected_output
    from superpoint_dpu.quantize.default_model import default_int8_model

    os.environ[QUICK_ENV] = "1"
    os.environ.setdefault("SUPERPOINT_DPU_INT8", str(default_int8_model(None, 120, 160)))
    os.environ["MPLBACKEND"] = "module://matplotlib_inline.backend_inline"
    os.environ["PATH"] = str(Path(sys.executable).parent) + os.pathsep + os.environ.get("PATH", "")
    for path in sorted((ROOT / "notebooks").glob("*.ipynb")):
        nb = nbformat.read(path, as_version=4)
        with tempfile.TemporaryDirectory() as work:
            NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": work}}).execute()
        out = write_text_atomic(ROOT / "docs" / "notebooks" / f"{path.stem}.md", expected_output(nb, path.stem) + "\n")
        print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
