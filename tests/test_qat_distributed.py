"""Distributed QAT on the CPU: torchrun with 2 gloo ranks against one process, resuming on another number of
ranks, labels made on 2 ranks, and the shards (quantize/qat/distributed.py).

The runs are the real CLI (`python -m torch.distributed.run ... -m superpoint_dpu qat`) at 48x64 on the bundled TUM
frames, a few steps each.
"""

import os
import subprocess
import sys

import numpy as np
import pytest
from conftest import TUM

torch = pytest.importorskip("torch")
pytest.importorskip("brevitas")
pytest.importorskip("onnxruntime")

from superpoint_dpu.core.errors import ConfigError  # noqa: E402
from superpoint_dpu.quantize.qat import distributed, read_checkpoint  # noqa: E402
from superpoint_dpu.quantize.qat.distributed import Ranks  # noqa: E402


def _qat(out, *extra, ranks=1, weights=None, timeout=600):
    """`superpoint-dpu qat` at 48x64 on the TUM frames, on one process or on ``ranks`` torchrun ranks."""
    common = ["--images", str(TUM[0].parent), "--size", "48x64", "--batch", "2", "--export-size", "48x64"]
    args = ["qat", *common, "--weights", str(weights), "--out", str(out), *extra]
    if ranks == 1:
        cmd = [sys.executable, "-m", "superpoint_dpu", *args]
    else:
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={ranks}"]
        cmd += ["-m", "superpoint_dpu", *args]
    env = {k: v for k, v in os.environ.items() if k not in ("WORLD_SIZE", "RANK", "LOCAL_RANK")}
    env["OMP_NUM_THREADS"] = "1"
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return done.stdout


def _state(out):
    payload = read_checkpoint(out / "checkpoint.pt")
    return payload["step"], payload["model"], [r["total"] for r in payload["state"]["history"]]


def _assert_same_run(a, b):
    step_a, model_a, losses_a = _state(a)
    step_b, model_b, losses_b = _state(b)
    assert step_a == step_b
    np.testing.assert_allclose(losses_a, losses_b, rtol=1e-5)
    assert model_a.keys() == model_b.keys()
    for name in model_a:  # 4 Adam steps of lr 1e-4 move a weight up to 4e-4; a summation order moves it ~1e-6
        np.testing.assert_allclose(model_a[name].numpy(), model_b[name].numpy(), rtol=0, atol=1e-5, err_msg=name)
    fix_a = {k: float(v) for k, v in model_a.items() if k.endswith("fix_point")}
    fix_b = {k: float(v) for k, v in model_b.items() if k.endswith("fix_point")}
    assert {k: round(v) for k, v in fix_a.items()} == {k: round(v) for k, v in fix_b.items()}


def test_the_global_batch_is_the_same_images_on_any_number_of_ranks():
    for count, batch in ((4, 2), (7, 4), (3, 4)):
        for step in range(6):
            one = distributed.shard(count, batch, step, 0, Ranks())
            two = [distributed.shard(count, batch, step, 0, Ranks(2, r)) for r in (0, 1)]
            assert sorted(one) == sorted(two[0] + two[1])
            slots = [distributed.slots(batch, Ranks(2, r)) for r in (0, 1)]
            assert [one[s] for s in slots[0]] == two[0] and [one[s] for s in slots[1]] == two[1]
    epoch = [i for step in range(2) for i in distributed.shard(4, 2, step, 0, Ranks())]
    assert sorted(epoch) == [0, 1, 2, 3]  # an epoch sees every image once
    with pytest.raises(ConfigError, match="does not divide"):
        distributed.shard(4, 3, 0, 0, Ranks(2, 0))


def test_two_gloo_ranks_label_and_train_as_one_process_and_resume_on_another_count(tmp_path, weights_path):
    """The labels objective on 2 ranks against 1 process: the labels byte for byte (one thread per process: torch's
    conv sums differ with the thread count); 4 steps, losses and every parameter, fix points included; 2 steps on 2
    ranks resumed to 4 on 1 process gives the same; only rank 0 wrote, and only the run without --no-export
    exported. At a constant learning rate: resuming to more steps would stretch the cosine default, and on the
    cosine path the all-reduce's summation order flips the int8 codes of weights at a rounding boundary (44 of 1.3 M
    after 4 steps, measured), which moves the 4th loss by 1e-3 instead of 1e-7."""
    train = ["--homographies", "3", "--lr-schedule", "constant", "--steps", "4"]
    out = _qat(tmp_path / "one", *train, "--no-export", weights=weights_path)
    assert " ranks\n" not in out and "QAT checkpoint" in out
    out = _qat(tmp_path / "two", *train, ranks=2, weights=weights_path)
    assert out.count("QAT checkpoint") == 1 and "\n2 ranks\n" in out
    one = sorted((tmp_path / "one" / "labels").glob("*.npz"))
    two = sorted((tmp_path / "two" / "labels").glob("*.npz"))
    assert [p.name for p in one] == [p.name for p in two] and len(one) == len(TUM)
    for a, b in zip(one, two):
        assert a.read_bytes() == b.read_bytes(), a.name
    assert not list((tmp_path / "two" / "labels").glob("labels.part*.json"))
    index = (tmp_path / "one" / "labels" / "labels.json").read_text()
    assert (tmp_path / "two" / "labels" / "labels.json").read_text() == index
    _assert_same_run(tmp_path / "one", tmp_path / "two")
    labels = ["--labels", str(tmp_path / "one" / "labels"), "--homographies", "3", "--no-export"]
    labels += ["--lr-schedule", "constant", "--steps"]
    _qat(tmp_path / "resumed", *labels, "2", ranks=2, weights=weights_path)
    assert _state(tmp_path / "resumed")[0] == 2
    _qat(tmp_path / "resumed", *labels, "4", weights=weights_path)
    _assert_same_run(tmp_path / "one", tmp_path / "resumed")
    assert (tmp_path / "two" / "export" / "superpoint_qat_int8_48x64.onnx").is_file()
    assert not (tmp_path / "one" / "export").exists() and not (tmp_path / "resumed" / "export").exists()
