"""The prepared GPU runs (tools/gpu_training.sh, tools/gpu_int8.sh), end to end on the CPU at a tiny size."""

import os
import re
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest
from conftest import TUM

pytest.importorskip("torch")
pytest.importorskip("brevitas")
pytest.importorskip("onnxruntime")

from superpoint_dpu.quantize.qat import read_checkpoint  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def _run(script, out, settings, weights_path):
    """tools/SCRIPT OUT <the TUM frames> with ``settings`` and the test weights; the stages of its times.txt."""
    env = {**os.environ, **settings, "SUPERPOINT_DPU": f"{sys.executable} -m superpoint_dpu"}
    env["SUPERPOINT_DPU_WEIGHTS"] = str(weights_path)
    done = subprocess.run(
        ["bash", str(ROOT / "tools" / script), str(out), str(TUM[0].parent)],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    return [line.split()[1:3] for line in (out / "times.txt").read_text().splitlines()]


def test_the_gpu_script_runs_every_stage_and_exports_each_variant(tmp_path, weights_path):
    settings = {"DEVICE": "cpu", "SIZE": "48x64", "BATCH": "1", "HOMOGRAPHIES": "2", "EXPORT": "48x64", "AMP": "bf16"}
    settings.update({k: "1" for k in ("STEPS_FT", "STEPS4", "STEPS3", "STEPS424")})
    out = tmp_path / "run"
    stages = _run("gpu_training.sh", out, settings, weights_path)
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


def test_the_int8_script_sizes_the_steps_from_its_probe_and_packs_each_seed(tmp_path, weights_path):
    settings = {"DEVICE": "cpu", "SIZE": "48x64", "IMAGE_SIZE": "48x64", "BATCH": "1", "EXPORT": "48x64"}
    settings.update({"SEEDS": "0 1", "BUDGET_S": "4", "PROBE_STEPS": "3", "STEP_MULTIPLE": "2"})
    out, results = tmp_path / "run", tmp_path / "results"
    settings["RESULTS"] = str(results)
    stages = _run("gpu_int8.sh", out, settings, weights_path)
    assert stages == [[s, "rc=0"] for s in ("probe", "int8_s0", "pack_0", "int8_s1", "pack_1")]
    per_step = re.search(r"\(([0-9.]+) s a step after the first\)", (out / "probe.log").read_text()).group(1)
    steps = max(2, int(4 / (2 * max(float(per_step), 0.001)) / 2) * 2)  # BUDGET_S / (seeds x s), whole 2s
    assert (out / "steps.txt").read_text().startswith(f"steps {steps}: {per_step} s a step in the probe (3 steps")
    for seed in (0, 1):
        state = read_checkpoint(out / f"int8_s{seed}" / "checkpoint.pt")
        assert state["step"] == steps and state["state"]["config"]["seed"] == seed
        assert state["state"]["config"]["objective"] == "fidelity"
        with tarfile.open(out / f"int8_s{seed}.tar.gz") as archive:
            names = set(archive.getnames())
        assert f"int8_s{seed}/export/superpoint_qat_int8_48x64.onnx" in names, sorted(names)
        assert {f"int8_s{seed}.log", "steps.txt"} <= names
        assert "(--match-count)" in (out / f"int8_s{seed}.log").read_text()
    kept = {"times.txt", "steps.txt", "probe.log", "int8_s0.tar.gz", "int8_s1.tar.gz"}
    assert {p.name for p in results.iterdir()} == kept
    assert (results / "times.txt").read_text() == (out / "times.txt").read_text()


@pytest.mark.parametrize(
    "settings, message",
    [
        ({}, "training image folders"),
        ({"BUDGET_S": "0"}, "whole numbers above 0"),
        ({"PROBE_STEPS": "1"}, "at least 2"),
        ({"SEEDS": " "}, "SEEDS is empty"),
    ],
)
def test_the_int8_script_refuses_bad_settings(tmp_path, settings, message):
    args = [str(tmp_path)] + ([str(TUM[0].parent)] if settings else [])
    done = subprocess.run(
        ["bash", str(ROOT / "tools" / "gpu_int8.sh"), *args],
        env={**os.environ, **settings},
        capture_output=True,
        text=True,
    )
    assert done.returncode == 2 and message in done.stderr, done.stderr
