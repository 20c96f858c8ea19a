"""Where the bundled sample data lives: data/ of a checkout, superpoint_dpu/data of an installed wheel."""
from pathlib import Path

from ..runtime.errors import SuperPointDpuError

DATA_DIR = Path(__file__).resolve().parents[1] / "data"


def sample_path(*parts: str) -> Path:
    """A file or folder of the bundled sample data; a clear error where the installation lacks it."""
    path = DATA_DIR.joinpath(*parts)
    if not path.exists():
        raise SuperPointDpuError(
            f"sample data {path} is not there (it ships in the package as superpoint_dpu/data, and this "
            f"installation lacks it); reinstall superpoint-dpu, or pass your own files instead"
        )
    return path
