"""board-check on the fake board: the full report, bit-exactness against the emulation, a one-LSB perturbation
found and named, and the offline --compare of a recording."""

import json

import numpy as np
import pytest
from conftest import INT8_SIZE
from xmodel_factory import write_superpoint_xmodel

from superpoint_dpu.cli import main

H, W = INT8_SIZE


@pytest.fixture
def board(fakes, int8_model, tmp_path, monkeypatch):
    """The fake board whose DPU computes the emulation of the session's INT8 model, and a matching xmodel."""
    from superpoint_dpu.runtime.emulation import EmulationBackend

    pynq_dpu, vart = fakes
    monkeypatch.setenv("FAKE_VART_INT8_MODEL", str(int8_model.model))
    emu = EmulationBackend(int8_model.model)
    xmodel = write_superpoint_xmodel(
        tmp_path / "superpoint_kv260.xmodel",
        h=H,
        w=W,
        swap=True,
        softmax_fix_point=7,
        input_fix_point=emu.input.fix_point,
        fix_points={65: emu.outputs["semi"].fix_point, 256: emu.outputs["desc"].fix_point},
    )
    return vart, xmodel, int8_model.model


def _check(tmp_path, xmodel, int8, *extra):
    return main(
        [
            "board-check",
            "--xmodel",
            str(xmodel),
            "--int8",
            str(int8),
            "--max-frames",
            "4",
            "--rounds",
            "1",
            "--min-pass-s",
            "0.01",
            "--json",
            str(tmp_path / "report.json"),
            "--record",
            str(tmp_path / "outputs.npz"),
            *extra,
        ]
    )


def test_board_check_prints_the_full_report_and_the_emulated_dpu_is_identical(board, tmp_path, capsys):
    vart, xmodel, int8 = board
    assert _check(tmp_path, xmodel, int8, "--threads", "3") == 0
    out = capsys.readouterr().out
    assert "board-check on the kv260: superpoint_kv260.xmodel (120x160, fingerprint 0x101000016010407" in out
    assert "fingerprint checked against the kv260 overlay" in out and "3 runners on 3 threads" in out
    assert "outputs identical to one runner's" in out
    assert "  semi  identical (78000 bytes)" in out and "  desc  identical (307200 bytes)" in out
    for placement in ("ps", "ps-sparse", "ps-int8"):
        assert any(line.startswith(f"{placement} ") for line in out.splitlines()), out
    assert "paper, KV260 160x120: PS softmax 119.2 FPS" in out
    report = json.loads((tmp_path / "report.json").read_text())
    assert [d["identical"] for d in report["comparison"]] == [True, True] and report["threaded_identical"]
    assert set(report["placements"]) == {"ps", "ps-sparse", "ps-int8"} and report["environment"]["numpy"]
    with np.load(tmp_path / "outputs.npz") as rec:
        assert rec["input"].shape == (4, H, W, 1) and rec["semi"].dtype == np.int8
        assert rec["desc"].shape == (4, H // 8, W // 8, 256)
    assert main(["board-check", "--compare", str(tmp_path / "outputs.npz"), "--int8", str(int8)]) == 0
    assert capsys.readouterr().out.count("identical") == 2


def test_one_lsb_in_one_byte_is_found_and_named(board, tmp_path, capsys):
    vart, xmodel, int8 = board
    vart.perturb = ("head1_download", 123, 1)  # head1 is semi: swap=True names desc head0
    assert _check(tmp_path, xmodel, int8) == 1
    out = capsys.readouterr().out
    assert "  desc  identical (307200 bytes)" in out
    semi = [line for line in out.splitlines() if line.startswith("  semi")]
    assert semi and "1 of 78000 bytes differ (1 by 1 LSB, at most 1 LSB)" in semi[0], out
    assert "first at [frame, y, x, channel] = [0, 0, 1, 58]" in semi[0]
    assert "DIFFERENT from one runner's in 1 frames" in out  # the several-runner pass saw the true byte


def test_board_check_refuses_what_would_abort_on_the_board(board, tmp_path, capsys):
    from xmodel_factory import FP_30

    vart, _, int8 = board
    wrong = write_superpoint_xmodel(tmp_path / "vai30.xmodel", h=H, w=W, fingerprint=FP_30)
    assert main(["board-check", "--xmodel", str(wrong)]) == 2
    assert "0x101000056010407" in capsys.readouterr().err and vart.created == []


def test_off_the_board_it_says_what_to_run_instead(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr("importlib.util.find_spec", lambda name: None)
    assert main(["board-check", "--xmodel", str(tmp_path / "x.xmodel")]) == 2
    err = capsys.readouterr().err
    assert "board-check runs on the board, and this is not one: pynq_dpu is not installed" in err
    assert "--compare RECORDING.npz --int8 MODEL_int8.onnx" in err
