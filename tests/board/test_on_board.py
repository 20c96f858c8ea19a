"""On a real board, run by its owner: ``pytest -m board tests/board`` in the PYNQ venv (as root, as Kria-PYNQ's
selftest runs DPU-PYNQ's tests/test_vart.py). Skipped anywhere else, the fake board included.

$SUPERPOINT_DPU_XMODEL names the compiled SuperPoint xmodel (default ./superpoint_kv260.xmodel); the tests that
need it are skipped without it. The same checks as ``superpoint-dpu board-check``, as assertions. The board-side job
(make board-test) runs this file on the fake board ($SUPERPOINT_DPU_BOARD_SUITE_ON_FAKE=1), so that it cannot rot
unseen.
"""

import importlib.util
import os
from pathlib import Path

import numpy as np
import pytest

FAKES = Path(__file__).resolve().parents[1] / "fakes"


def _real_board() -> str:
    """Why this is not a real board, or "" where it is."""
    spec = importlib.util.find_spec("pynq_dpu")
    if spec is None or spec.origin is None:
        return "pynq_dpu is not installed (it exists only on the board)"
    if FAKES in Path(spec.origin).resolve().parents and not os.environ.get("SUPERPOINT_DPU_BOARD_SUITE_ON_FAKE"):
        return "pynq_dpu is the test fake"
    from superpoint_dpu.core.errors import ConfigError
    from superpoint_dpu.overlays.boards import detect_board

    try:
        detect_board()
    except ConfigError as exc:
        return str(exc)
    return ""


WHY_NOT = _real_board()
pytestmark = [pytest.mark.board, pytest.mark.skipif(bool(WHY_NOT), reason=f"not on a board: {WHY_NOT}")]


@pytest.fixture(scope="module")
def xmodel():
    from superpoint_dpu.evaluation.board_check import default_xmodel

    path = default_xmodel()
    if not path.is_file():
        pytest.skip(f"{path} does not exist: set $SUPERPOINT_DPU_XMODEL to the compiled SuperPoint xmodel")
    return path


@pytest.fixture(scope="module")
def overlay():
    from superpoint_dpu.overlays.boards import load_overlay

    return load_overlay()


def test_the_board_stack_is_the_one_the_fakes_mirror():
    import pynq_dpu
    import vart  # noqa: F401
    import xir  # noqa: F401

    assert pynq_dpu.__version__.startswith("2.5")
    assert int(np.__version__.split(".")[0]) < 2, "numpy 2 breaks pynq: reinstall numpy 1.26"


def test_a_vitis_ai_3_xmodel_is_refused_before_vart_sees_it(overlay):
    from superpoint_dpu.core.artifacts import sample_path
    from superpoint_dpu.core.errors import XModelError
    from superpoint_dpu.runtime.dpu import DpuBackend

    with pytest.raises(XModelError, match="0x101000056010407"):
        DpuBackend(sample_path("xmodels", "tf2_custom_op_vai30_kv260.xmodel"), overlay=overlay)


def test_the_xmodel_passes_the_prechecks(xmodel):
    from superpoint_dpu.runtime.dpu import check_deployable

    _, verdict = check_deployable(xmodel)
    assert verdict.ok


def test_one_runner_and_several_give_the_same_outputs(xmodel, overlay):
    from superpoint_dpu.core.artifacts import sample_path
    from superpoint_dpu.evaluation.board_check import _threaded, encode_frames, load_frames, record_runs
    from superpoint_dpu.runtime.dpu import DpuBackend
    from superpoint_dpu.runtime.pipeline import SuperPoint

    one = DpuBackend(xmodel, overlay=overlay)
    four = DpuBackend(xmodel, overlay=overlay, threads=4)
    sp = SuperPoint(one)
    inputs = encode_frames(sp, load_frames([sample_path("tum_fr2_desk")], one.fixed_size, 4))
    serial = record_runs(one, inputs)
    threaded, _ = _threaded(four, inputs * 3, 4)
    for k, out in enumerate(threaded):
        for role in ("semi", "desc"):
            np.testing.assert_array_equal(out[role][0], serial[role][k % len(inputs)])


def test_board_check_end_to_end(xmodel, tmp_path):
    from superpoint_dpu.evaluation.board_check import format_board_check, run_board_check

    result = run_board_check(xmodel, max_frames=4, threads=2, record=tmp_path / "outputs.npz", rounds=1, min_pass_s=0.5)
    print(format_board_check(result))
    assert result.threaded_identical and (tmp_path / "outputs.npz").is_file()
    assert set(result.placements) == {"ps", "ps-sparse", "ps-int8"}
    assert all(r["serial_fps"] > 0 and r["keypoints"] > 0 for r in result.placements.values())
