"""Where the bundled sample data lives (tests/data of a source checkout)."""
from pathlib import Path

from ..runtime.errors import SuperPointDpuError

DATA_DIR = Path(__file__).resolve().parents[1] / "tests" / "data"


def sample_path(*parts: str) -> Path:
    """A file or folder of the bundled sample data; a clear error outside a source checkout."""
    path = DATA_DIR.joinpath(*parts)
    if not path.exists():
        raise SuperPointDpuError(
            f"sample data {path} is not there (it ships in tests/data of the source checkout); "
            f"pass your own files instead"
        )
    return path
