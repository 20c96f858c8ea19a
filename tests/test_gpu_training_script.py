"""tools/gpu_training.sh, the prepared GPU run, end to end on the CPU at a tiny size (one step per stage)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import TUM

pytest.importorskip("torch")
pytest.importorskip("brevitas")
pytest.importorskip("onnxruntime")

from superpoint_dpu.quantize.qat import read_checkpoint  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def test_the_gpu_script_runs_every_stage_and_exports_each_variant(tmp_path, weights_path):
    settings = {"DEVICE": "cpu", "SIZE": "48x64", "BATCH": "1", "HOMOGRAPHIES": "2", "EXPORT": "48x64", "AMP": "bf16"}
    env = {**os.environ, **settings, "SUPERPOINT_DPU": f"{sys.executable} -m superpoint_dpu"}
    env["SUPERPOINT_DPU_WEIGHTS"] = str(weights_path)
    env.update({k: "1" for k in ("STEPS_FT", "STEPS4", "STEPS3", "STEPS424")})
    out = tmp_path / "run"
    done = subprocess.run(
        ["bash", str(ROOT / "tools" / "gpu_training.sh"), str(out), str(TUM[0].parent)],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    stages = [line.split()[1:3] for line in (out / "times.txt").read_text().splitlines()]
    assert stages == [[s, "rc=0"] for s in ("labels", "finetune", "int4", "int3", "int4-2-4")]
    assert (out / "fp32" / "superpoint_finetuned.pth").is_file()
    for bits in ("4", "3", "4-2-4"):
        export = out / f"int{bits}" / "export"
        assert (export / f"superpoint_qat_int{bits}_48x64.onnx").is_file(), sorted(export.iterdir())
        assert list(export.glob("*.qonnx.onnx")), sorted(export.iterdir())
        assert read_checkpoint(out / f"int{bits}" / "checkpoint.pt")["state"]["config"]["amp"] == "bf16"


def test_the_gpu_script_needs_images(tmp_path):
    done = subprocess.run(
        ["bash", str(ROOT / "tools" / "gpu_training.sh"), str(tmp_path)], capture_output=True, text=True
    )
    assert done.returncode == 2 and "training image folders" in done.stderr
