"""A seeded subset of tools/fuzz_cli.py: mutated images, ONNX models, weights, homographies and TUM files through
the commands that read them end in a result or a clean error, never a traceback, a hang or a half-written file."""

import sys
from pathlib import Path

import pytest
from conftest import requires

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
import fuzz_cli  # noqa: E402

CASES = {"images": 24, "onnx": 16, "weights": 16, "homography": 16, "tum": 8}


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    work = tmp_path_factory.mktemp("fuzz")
    return work, fuzz_cli._setup(work)


@requires("torch", "onnxruntime", "quark", "evo")
@pytest.mark.parametrize("kind", list(CASES))
def test_mutated_files_end_in_a_result_or_a_clean_error(base, kind):
    work, files = base
    outcomes = fuzz_cli.fuzz(kind, CASES[kind], seed=7, work=work, base=files)
    bad = [o for o in outcomes if o.result not in ("result", "clean error")]
    assert not bad, bad
    assert any(o.result == "clean error" for o in outcomes)
