"""QAT (quantize/qat/), its export (quantize/qat_export.py) and the labels (quantize/labels.py).

Real images from data/ at tiny sizes, the real default weights; QAT itself runs a few steps only.
"""

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
from conftest import BOAT, TUM

torch = pytest.importorskip("torch")
pytest.importorskip("brevitas")
pytest.importorskip("onnxruntime")

from superpoint_dpu.core.errors import ConfigError, WeightsError  # noqa: E402
from superpoint_dpu.core.fixed_point import float2fix, unclipped_fix_point  # noqa: E402
from superpoint_dpu.quantize import qat, qat_export  # noqa: E402
from superpoint_dpu.quantize.calibration import CalibrationError  # noqa: E402
from superpoint_dpu.quantize.labels import (  # noqa: E402
    AdaptationConfig,
    Label,
    adapt,
    dense_heatmap,
    detect_points,
    load_labels,
    make_labels,
)
from superpoint_dpu.quantize.training_data import load_training_images  # noqa: E402

SIZE = (48, 64)


@pytest.fixture(scope="module")
def float_model(weights_path):
    from superpoint_dpu.models.deployable import deployable
    from superpoint_dpu.models.weights import load_superpoint

    net, _ = load_superpoint(weights_path)
    return deployable(net)


@pytest.fixture(scope="module")
def images():
    return load_training_images([TUM[0].parent], *SIZE, progress=False)


@pytest.fixture(scope="module")
def plain_labels(float_model, images):
    """Single-view labels (the float detector's points) of the training images, for the loop tests."""
    heat = dense_heatmap(float_model, images.images)
    return [Label(*detect_points(h, AdaptationConfig()), h) for h in heat]


@pytest.fixture(scope="module")
def trained(tmp_path_factory, images, plain_labels, weights_path):
    """A 2-step INT8 QAT run (its checkpoint), then resumed to 3 steps."""
    out = tmp_path_factory.mktemp("qat")
    config = qat.QatConfig(steps=2, batch=1, size=SIZE, checkpoint_every=1, calibration_images=2, lr_schedule="cosine")
    qat.train(images.images, plain_labels, out, config, weights=weights_path, progress=False)
    config.steps = 3
    result = qat.train(images.images, plain_labels, out, config, weights=weights_path, progress=False)
    return out / "checkpoint.pt", result


def _codes(values, fix_point):
    return np.rint(values * 2.0**fix_point).astype(np.int64)


def test_fake_quantisers_give_the_dpu_integers_on_real_tensors(float_model, images):
    """Activation quantiser = float2fix DPU_ROUND (half up), weight/bias = STD_ROUND (half away), ties included."""
    model = qat.qat_from_float(float_model, qat.parse_bits("8"), images.images[:1])
    x = torch.from_numpy(images.images[:1])[:, None]
    with torch.no_grad():
        real = torch.relu(float_model.convs["conv1a"](x))
    fp = model.fix_points()["conv1a.act"]
    ties = torch.floor(real * 2**fp) / 2**fp + 0.5 / 2**fp  # every value exactly half-way between codes
    act = model.acts["conv1a"]
    for values in (real, ties):
        with torch.no_grad():
            got = _codes(act(values).numpy(), fp)
        assert np.array_equal(got, float2fix(values.numpy(), fp, 8, "DPU_ROUND").astype(np.int64))
    assert np.any(ties.numpy() * 2**fp % 1 == 0.5)

    conv = model.convs["conv3a"]
    fps = model.fix_points()
    w_fp, b_fp = fps["conv3a.weight"], fps["conv3a.bias"]
    for fp_, tensor, quant in ((w_fp, conv.weight, conv.weight_quant), (b_fp, conv.bias, conv.bias_quant)):
        w = tensor.detach()
        tied = torch.floor(w * 2**fp_) / 2**fp_ - 0.5 / 2**fp_  # negative and positive ties
        for values in (w, tied):
            with torch.no_grad():
                out = quant(values)
            out = out.value if hasattr(out, "value") else out
            assert np.array_equal(
                _codes(out.numpy(), fp_), float2fix(values.numpy(), fp_, 8, "STD_ROUND").astype(np.int64)
            )
    tied = np.array([-2.5, -0.5, 0.5, 2.5], np.float32)
    assert float2fix(tied, 0, 8, "STD_ROUND").tolist() == [-3, -1, 1, 3]
    assert float2fix(tied, 0, 8, "DPU_ROUND").tolist() == [-2, 0, 1, 3]


def test_export_round_trip_reproduces_training_outputs(trained, tmp_path, weights_path):
    """train -> QDQ ONNX -> EmulationBackend: the int8 outputs of the Brevitas model within one step,
    the exported weight/bias codes those of the trained fix points, every shift within the DPU limits."""
    import onnx
    from onnx import numpy_helper

    from superpoint_dpu.core.io import read_image
    from superpoint_dpu.quantize.ptq import check_dpu_quantization
    from superpoint_dpu.runtime.emulation import EmulationBackend
    from superpoint_dpu.runtime.preprocess import fit_to_size, preprocess, quantize_input

    checkpoint, _ = trained
    height, width = 96, 128
    report = qat_export.export_qat(checkpoint, tmp_path, height, width, weights=weights_path)
    model, _ = qat.load_qat_model(checkpoint)
    model.eval()
    fps = model.fix_points()
    proto = onnx.load(report.int8_model)
    listed = {t.name: t.fix_point for t in check_dpu_quantization(proto)}
    assert (
        listed["convs.conv2b.weight"] == fps["conv2b.weight"]
        and listed["adds.convDa.bias"] == fps["convDa.affine.bias"]
    )
    inits = {t.name: numpy_helper.to_array(t) for t in proto.graph.initializer}
    bias = model.convs["convPb"].bias.detach().numpy()
    assert np.array_equal(inits["convs.convPb.bias_quantized"], float2fix(bias, fps["convPb.bias"], 8, "STD_ROUND"))
    from superpoint_dpu.quantize.outliers import conv_shift_cuts

    rows = qat.shift_report(model)
    for row in rows:
        assert 0 <= row["shift_cut"] <= 16 and min(0, row["shift_cut"] - 16) <= row["shift_bias"] <= 15
    from_graph = conv_shift_cuts(proto)  # amd-quark's reading of the same graph
    assert len(from_graph) == len(rows) == 22
    assert sorted(c for _, c in from_graph) == sorted(r["shift_cut"] for r in rows)

    emulation = EmulationBackend(report.int8_model)
    assert emulation.outputs["semi"].fix_point == fps["semi"] and emulation.input.fix_point == fps["input"]
    image = preprocess(fit_to_size(read_image(BOAT / "1.png"), height, width)[0]).image
    got = emulation.run(quantize_input(image, emulation.input.fix_point))
    floated = EmulationBackend(report.int8_model, arithmetic="float").run(
        quantize_input(image, emulation.input.fix_point)
    )
    assert all(np.array_equal(got[r], floated[r]) for r in ("semi", "desc"))  # integer = float path (below 2^24)
    with torch.no_grad():
        semi, desc = model(torch.from_numpy(image)[None, None])
    for role, tensor in (("semi", semi), ("desc", desc)):
        expected = _codes(tensor[0].permute(1, 2, 0).numpy(), fps[role])
        diff = np.abs(expected - got[role][0].astype(np.int64))
        assert diff.max() <= 1 and diff.mean() < 0.01, role
    handoff = json.loads((tmp_path / "vitis" / "fix_points.json").read_text())
    assert handoff["parameters"]["convs.conv1a.weight"] == fps["conv1a.weight"]
    state = torch.load(str(tmp_path / "vitis" / "deployable_qat.pth"), weights_only=True)
    w = state["convs.conv4a.weight"].numpy() * 2.0 ** fps["conv4a.weight"]
    assert np.array_equal(w, np.rint(w))  # on the trained int8 grid


def test_few_qat_steps_reduce_the_loss_on_a_fixed_batch(float_model, images, plain_labels):
    model = qat.qat_from_float(float_model, qat.parse_bits("8"), images.images[:2])
    config = qat.QatConfig(size=SIZE, fix_point_lr=0.0)  # the training defaults (lr 1e-4, distillation 1)
    batch = qat.make_batch(
        images.images, plain_labels, [0, 1], np.random.default_rng(0), AdaptationConfig(**config.warp)
    )
    losses, _ = _steps_on_one_batch(model, float_model, batch, config)
    assert losses[-1] < 0.8 * losses[0], losses


def _steps_on_one_batch(model, teacher, batch, config, steps: int = 6):
    """``steps`` optimiser steps on the same batch: the total loss of each, and the last step's term names."""
    optimizer = qat.training._optimizer(model, config)
    scaler = qat.training.grad_scaler(config, torch.device("cpu"))
    losses = []
    for _ in range(steps):
        terms = qat.qat_losses(model, teacher, batch, config, torch.device("cpu"))
        optimizer.zero_grad()
        qat.training.backward_step(terms["total"], optimizer, scaler)
        model.enforce_dpu_limits()
        losses.append(float(terms["total"].detach()))
    return losses, set(terms)


def test_heatmap_fidelity_weighs_the_pixels_a_detection_can_see():
    """Zero for equal heads; a pixel moved around the threshold counts, one moved far below the floor does not."""
    from superpoint_dpu.quantize.qat.losses import heatmap_fidelity

    teacher = torch.full((1, 65, 2, 2), -10.0)
    teacher[:, 64] = 5.0  # every cell: the dustbin wins, pixels near p = 3e-7
    teacher[0, 10, 0, 0] = 2.0  # one pixel of one cell near p = 0.05, above the threshold 0.015
    assert float(heatmap_fidelity(teacher.clone(), teacher)) == 0.0
    far = teacher.clone()
    far[0, 20, 1, 1] = -6.0  # still far below threshold / 4 after the move: no detection can see it
    assert float(heatmap_fidelity(far, teacher)) == 0.0
    lowered = teacher.clone()
    lowered[0, 10, 0, 0] = 0.0  # p drops from 0.05 to 0.007: the point would be lost
    raised = teacher.clone()
    raised[0, 30, 1, 0] = 2.0  # a new point where the teacher has none
    assert float(heatmap_fidelity(lowered, teacher)) > 0.0 and float(heatmap_fidelity(raised, teacher)) > 0.0


def test_fidelity_objective_trains_without_labels_and_reduces_its_loss(float_model, images, tmp_path, weights_path):
    model = qat.qat_from_float(float_model, qat.parse_bits("8"), images.images[:2])
    config = qat.QatConfig(size=SIZE, fix_point_lr=0.0, objective="fidelity")
    batch = qat.make_batch(images.images, None, [0, 1], np.random.default_rng(0), AdaptationConfig(**config.warp))
    assert "target" not in batch and batch["warped"].shape == (2, *SIZE)
    losses, names = _steps_on_one_batch(model, float_model, batch, config)
    assert names == {"kl", "cosine", "heatmap", "total"}
    assert losses[-1] < 0.8 * losses[0], losses
    config = qat.QatConfig(steps=1, batch=1, size=SIZE, calibration_images=1, objective="fidelity")
    result = qat.train(images.images, None, tmp_path, config, weights=weights_path, progress=False)
    assert result.steps == 1 and set(result.losses[0]) == {"kl", "cosine", "heatmap", "total"}
    with pytest.raises(ConfigError, match="no labels"):
        qat.train(images.images, None, tmp_path / "b", qat.QatConfig(size=SIZE), weights=weights_path, progress=False)
    with pytest.raises(ConfigError, match="objective must be one of"):
        qat.QatConfig(objective="distill")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU (tools/gpu_int8.sh's device)")
def test_training_on_cuda_starts_from_the_cpu_fix_points_and_exports(images, tmp_path, weights_path):
    """What tools/gpu_int8.sh runs, on the GPU: the calibration feeds the teacher on the training device, and every
    term and fix-point rule runs there."""
    config = qat.QatConfig(steps=0, batch=2, size=SIZE, calibration_images=2, objective="fidelity", matching_weight=1)
    start = {}
    for device in ("cpu", "cuda"):
        config.device = device
        start[device] = qat.train(images.images, None, tmp_path / device, config, weights=weights_path, progress=False)
    assert start["cuda"].fix_points == start["cpu"].fix_points
    config.steps, config.bias_fix_points = 2, "unclipped"
    result = qat.train(images.images, None, tmp_path / "trained", config, weights=weights_path, progress=False)
    assert result.steps == 2 and {"kl", "cosine", "heatmap", "matching", "total"} <= set(result.losses[0])
    report = qat_export.export_qat(result.checkpoint, tmp_path / "export", *SIZE, weights=weights_path)
    assert Path(report.int8_model).is_file()


def test_point_count_term_sees_a_shift_of_the_response_level_and_pushes_it_back():
    """Equal heads cost nothing; a student whose no-point logit is raised everywhere (fewer points above the
    threshold, the dark-frame failure) costs more, and its gradient lowers that logit."""
    import torch

    g = torch.Generator().manual_seed(0)
    teacher = torch.randn(2, 65, 6, 8, generator=g)
    teacher[:, 64] += 4  # a dominant no-point class, as in SuperPoint: pixel probabilities near the threshold
    assert float(qat.losses.point_count(teacher, teacher)) == 0.0
    student = teacher.clone()
    student[:, 64] += 0.5
    student.requires_grad_(True)
    loss = qat.losses.point_count(student, teacher)
    loss.backward()
    assert float(loss) > 0.01
    assert float(student.grad[:, 64].sum()) > 0, "lowering the no-point logit must lower the loss"
    bigger = teacher.clone()
    bigger[:, 64] += 1.0
    assert float(qat.losses.point_count(bigger, teacher)) > float(loss)


def test_matching_term_reads_the_point_cells_neighbour_distributions(float_model, images):
    """Zero for the teacher's own descriptors and any rescaling of them; a cell of the view without points moves
    nothing unless the other view's point cells can match it; training with it reduces it."""
    import torch

    g = torch.Generator().manual_seed(0)
    desc_t = torch.randn(2, 8, 3, 4, generator=g)
    semi_t = torch.full((2, 65, 3, 4), -10.0)
    semi_t[:, 64] = 5.0
    semi_t[0, 7, 1, 2] = 2.0  # the only point cell: view 0, cell (1, 2)
    matching = qat.losses.matching_fidelity
    assert float(matching(desc_t.clone(), semi_t, desc_t)) == 0.0
    assert float(matching(3.0 * desc_t, semi_t, desc_t)) < 1e-6
    other_cell = desc_t.clone()
    other_cell[0, :, 0, 0] = torch.randn(8, generator=g)  # view 0, not a point cell; view 1 has none
    assert float(matching(other_cell, semi_t, desc_t)) == 0.0
    candidate = desc_t.clone()
    candidate[1, :, 0, 0] = desc_t[0, :, 1, 2]  # view 1 gets a copy of the point cell: its nearest neighbour moves
    assert float(matching(candidate, semi_t, desc_t)) > 0.1

    model = qat.qat_from_float(float_model, qat.parse_bits("8"), images.images[:2])
    config = qat.QatConfig(size=SIZE, fix_point_lr=0.0, objective="fidelity", matching_weight=1.0)
    batch = qat.make_batch(images.images, None, [0, 1], np.random.default_rng(0), AdaptationConfig(**config.warp))
    losses, names = _steps_on_one_batch(model, float_model, batch, config)
    assert names == {"kl", "cosine", "heatmap", "matching", "total"}
    assert losses[-1] < 0.8 * losses[0], losses
    with pytest.raises(ConfigError, match="matching weights must be >= 0"):
        qat.QatConfig(matching_weight=-1.0)
    with pytest.raises(ConfigError, match="belong to the fidelity objective"):
        qat.QatConfig(objective="labels", matching_weight=1.0)


def test_crops_keep_the_cell_grid_and_shift_the_labels(images, plain_labels):
    """A 32x32 crop of a 48x64 image sits at a multiple of 8 and its targets are the label points inside it."""
    warp = AdaptationConfig(scale=0.0, rotation_deg=0.0, perspective=0.0, translation=0.0)  # H = identity
    rngs = [np.random.default_rng(k) for k in range(len(images.images))]
    batch = qat.make_batch(images.images, plain_labels, range(len(images.images)), rngs, warp, crop=(32, 32))
    for k, (crop, label) in enumerate(zip(batch["image"], plain_labels)):
        windows = [(y, x) for y in range(0, 17, 8) for x in range(0, 33, 8)]
        y0, x0 = next((y, x) for y, x in windows if np.array_equal(images.images[k][y : y + 32, x : x + 32], crop))
        inside = np.all((label.keypoints >= [x0, y0]) & (label.keypoints < [x0 + 32, y0 + 32]), axis=1)
        expected = qat.losses.cell_targets(label.keypoints[inside] - [x0, y0], label.scores[inside], 32, 32)
        assert np.array_equal(batch["target"][k], expected)
    with pytest.raises(ConfigError, match="at least the training size"):
        qat.QatConfig(size=(64, 64), image_size=(48, 64))


def test_training_is_resumable_and_checkpointed(trained, images, plain_labels, weights_path):
    checkpoint, result = trained
    payload = qat.read_checkpoint(checkpoint)
    assert payload["step"] == 3 and len(payload["state"]["history"]) == 3
    assert len(result.losses) == 3 and all(np.isfinite(r["total"]) for r in result.losses)
    # asking for fewer steps than the checkpoint holds is refused: it would export the longer run as the shorter
    before = checkpoint.read_bytes()
    config = qat.QatConfig(steps=2, batch=1, size=SIZE, checkpoint_every=1, calibration_images=2, lr_schedule="cosine")
    with pytest.raises(ConfigError, match="holds 3 steps, more than the 2 asked for"):
        qat.train(images.images, plain_labels, checkpoint.parent, config, weights=weights_path, progress=False)
    assert checkpoint.read_bytes() == before


def test_an_fp16_run_resumes_at_its_gradient_scale(tmp_path, images, plain_labels, weights_path):
    """The GradScaler's state goes into the checkpoint and comes back on resume: a resumed fp16 run keeps the scale
    it had found, instead of starting again at 2^16 and skipping the steps that overflow on the way down."""
    config = qat.QatConfig(steps=1, batch=1, size=SIZE, checkpoint_every=1, calibration_images=2, amp="fp16")
    qat.train(images.images, plain_labels, tmp_path, config, weights=weights_path, progress=False)
    path = tmp_path / "checkpoint.pt"
    payload = torch.load(path, weights_only=True)
    assert payload["scaler"]["scale"] in (2.0**16, 2.0**15)  # the first step: the default scale, or one backoff
    payload["scaler"]["scale"] = 1024.0  # as if the run had backed off six times
    torch.save(payload, path)
    config.steps = 2
    qat.train(images.images, plain_labels, tmp_path, config, weights=weights_path, progress=False)
    assert qat.read_checkpoint(path)["scaler"]["scale"] in (1024.0, 512.0)
    config.amp, config.steps = "off", 3  # resumed in float32: no scaler, and none saved
    qat.train(images.images, plain_labels, tmp_path, config, weights=weights_path, progress=False)
    assert "scaler" not in qat.read_checkpoint(path)


def test_step_seconds_leave_this_runs_first_step_out(images, tmp_path, weights_path):
    """tools/gpu_int8.sh sizes its runs from this figure; the first step carries the warm-up."""
    config = qat.QatConfig(steps=3, batch=1, size=SIZE, calibration_images=1, objective="fidelity")
    result = qat.train(images.images, None, tmp_path, config, weights=weights_path, progress=False)
    assert 0 < 2 * result.step_seconds <= result.seconds
    assert f"({result.step_seconds:.3f} s a step after the first)" in qat.format_result(result).splitlines()[0]
    config.steps = 4  # resumed: one step in this run, no figure
    result = qat.train(images.images, None, tmp_path, config, weights=weights_path, progress=False)
    assert result.step_seconds is None and "a step after the first" not in qat.format_result(result)


def test_cosine_schedule_anneals_both_learning_rates(trained):
    checkpoint, _ = trained
    config = qat.QatConfig(steps=3, size=SIZE, lr_schedule="cosine")  # as the fixture trained
    assert [qat.lr_factor(config, s) for s in (0, 3)] == [1.0, 0.0]
    assert qat.lr_factor(qat.QatConfig(steps=3, size=SIZE), 2) == pytest.approx(0.25)  # the default: cosine
    assert qat.lr_factor(qat.QatConfig(steps=3, size=SIZE, lr_schedule="constant"), 2) == 1.0
    groups = qat.read_checkpoint(checkpoint)["optimizer"]["param_groups"]  # after step 2 of 3 (0-based)
    assert np.allclose([g["lr"] for g in groups], [config.lr * 0.25, config.fix_point_lr * 0.25])
    with pytest.raises(ConfigError, match="lr_schedule"):
        qat.QatConfig(lr_schedule="step")
    constant = qat.QatConfig(steps=3, size=SIZE, lr_schedule="constant")
    older = {k: v for k, v in asdict(constant).items() if k != "lr_schedule"}  # before the setting: constant
    assert qat.checkpoints._same_run(older, asdict(constant)) and not qat.checkpoints._same_run(older, asdict(config))


@pytest.mark.parametrize("amp, worst_codes", [("bf16", 32), ("fp16", 8)])
def test_mixed_precision_keeps_the_fake_quantisers_exact(float_model, images, amp, worst_codes):
    """bf16 / fp16 autocast: the convs run in the narrow format, every fake quantiser in float32 and on its grid, the
    quantised weights are those of float32, the heads come back float32 within a few codes of the float32 pass, and
    training under it (fp16: with its GradScaler) reduces the loss."""
    dtype = getattr(torch, qat.config.AMP_DTYPES[amp])
    model = qat.qat_from_float(float_model, qat.parse_bits("8"), images.images[:2])
    x = torch.from_numpy(images.images[:2])[:, None]
    fix = model.fix_points()
    seen = {}
    watched = {f"{n}.act": m for n, m in model.acts.items()} | {
        f"{n}.affine.act": m for n, m in model.affine_acts.items()
    }
    watched |= {f"conv:{n}": m for n, m in model.convs.items()}
    hooks = [
        m.register_forward_hook(lambda m, inp, out, name=name: seen.__setitem__(name, (inp[0], out)))
        for name, m in watched.items()
    ]
    config = qat.QatConfig(size=SIZE, fix_point_lr=0.0, amp=amp)
    with torch.no_grad():
        semi, desc = qat.losses.student(model, x, config)
        for name, (inp, out) in seen.items():
            out = out.value if hasattr(out, "value") else out
            if name.startswith("conv:"):
                assert out.dtype == dtype, name
                continue
            assert inp.dtype == torch.float32 and out.dtype == torch.float32, name
            codes = out * 2.0 ** fix[name]
            assert torch.equal(codes, torch.round(codes)) and float(codes.abs().max()) <= 128, name
        assert len(seen) == len(watched)
        conv = model.convs["conv3a"]
        with torch.autocast("cpu", dtype=dtype):
            w_amp = conv.quant_weight().value
        assert torch.equal(w_amp, conv.quant_weight().value)
        for hook in hooks:
            hook.remove()
        semi_32, _ = model(x)
    assert semi.dtype == torch.float32 and desc.dtype == torch.float32
    steps = (semi - semi_32).abs() * 2 ** fix["semi"]
    worst, typical = float(steps.max()), float(steps.median())
    assert worst <= worst_codes and typical <= 3, (worst, typical, steps.mean())
    batch = qat.make_batch(
        images.images, None, [0, 1], np.random.default_rng(0), AdaptationConfig(**config.warp), photometric=False
    )
    losses, _ = _steps_on_one_batch(
        model, float_model, batch, qat.QatConfig(**{**asdict(config), "objective": "fidelity"})
    )
    assert losses[-1] < 0.8 * losses[0], losses
    with pytest.raises(ConfigError, match="amp must be one of off, bf16, fp16"):
        qat.QatConfig(amp="tf32")
    # a run may resume with another precision, as on another device
    assert qat.checkpoints._same_run(asdict(config), {**asdict(config), "amp": "off"})


def test_shift_limits_are_enforced(float_model, images):
    model = qat.qat_from_float(float_model, qat.parse_bits("8"), images.images[:1])
    model.set_fix_point("conv2a.weight", 30)  # shift_cut far above 16
    model.set_fix_point("conv3a.bias", -20)  # shift_bias far above 15
    moved = model.enforce_dpu_limits()
    assert any("conv2a.weight" in m for m in moved) and any("conv3a.bias" in m for m in moved)
    rows = {r["conv"]: r for r in qat.shift_report(model)}
    assert rows["conv2a"]["shift_cut"] == 16 and rows["conv3a"]["shift_bias"] == 15


def _clips(values: np.ndarray, fix_point: int) -> bool:
    codes = np.sign(values) * np.floor(np.abs(values) * 2.0**fix_point + 0.5)  # STD_ROUND, as the bias quantiser
    return bool(codes.min() < -128 or codes.max() > 127)


def test_unclipped_bias_fix_points_are_the_finest_that_clip_nothing(
    float_model, images, tmp_path, weights_path, monkeypatch
):
    model = qat.qat_from_float(float_model, qat.parse_bits("8"), images.images[:1])
    biases = [link[1] for link in qat.model.conv_links(model.affine_names)]
    for bias in biases:
        model.set_fix_point(bias, 14)  # finer than any of them holds unclipped
    moved = qat.unclip_biases(model)
    assert len(moved) == len(biases) and all("(unclipped)" in m for m in moved)
    fps = model.fix_points()
    for bias in biases:
        values = model.bias_values(bias).detach().double().numpy()
        assert not _clips(values, fps[bias]) and _clips(values, fps[bias] + 1), bias
        assert unclipped_fix_point(values) == fps[bias]
    assert qat.unclip_biases(model) == []  # coarser than the bound is left alone
    assert unclipped_fix_point(np.array([-0.25])) == 9 and unclipped_fix_point(np.array([0.25])) == 8
    assert unclipped_fix_point(np.zeros(3)) == 0
    config = qat.QatConfig(steps=1, batch=1, size=SIZE, calibration_images=1, objective="fidelity")
    config.bias_fix_points = "unclipped"
    result = qat.train(images.images, None, tmp_path, config, weights=weights_path, progress=False)
    trained, _ = qat.load_qat_model(result.checkpoint)
    for bias in biases:
        values = trained.bias_values(bias).detach().double().numpy()
        assert result.fix_points[bias] <= unclipped_fix_point(values), bias
    again = "a.bias: fix point 9 -> 8 (unclipped)"
    monkeypatch.setattr(qat.training, "unclip_biases", lambda model: [again])  # a bias pushed finer every step
    config.steps = 3
    assert qat.train(images.images, None, tmp_path / "c", config, weights=weights_path, progress=False).shift_moves == [
        again
    ]
    moves = ["a.bias: fix point 9 -> 8 (unclipped)", "b.weight: fix point 3 -> 2 (shift_cut 17)"]
    text = qat.format_result(qat.QatResult("c.pt", 1, 0.0, [], {}, moves))
    assert "bias held unclipped: a.bias" in text and "DPU shift limit: b.weight" in text
    with pytest.raises(ConfigError, match="bias_fix_points must be one of"):
        qat.QatConfig(bias_fix_points="frozen")


def test_low_bit_variant_exports_qdq_and_qonnx(float_model, images, tmp_path, weights_path):
    """4-2-4: the bit widths land where the paper puts them; QDQ (with clips) matches the model; QONNX written."""
    pytest.importorskip("onnxoptimizer")
    import onnx

    from superpoint_dpu.runtime.emulation import EmulationBackend
    from superpoint_dpu.runtime.preprocess import quantize_input

    spec = qat.parse_bits("4-2-4")
    assert spec.bits["conv1a"] == 4 and spec.bits["convPb"] == spec.bits["convDb"] == 4
    assert spec.bits["conv3b"] == 2 and not spec.dpu
    model = qat.qat_from_float(float_model, spec, images.images[:1])
    checkpoint = qat.save_checkpoint(tmp_path / "c.pt", model)
    report = qat_export.export_qat(checkpoint, tmp_path, *SIZE, weights=weights_path)
    graph = onnx.load(report.qonnx_model).graph
    values = {i.name: onnx.numpy_helper.to_array(i) for i in graph.initializer}
    values.update(
        {n.output[0]: onnx.numpy_helper.to_array(n.attribute[0].t) for n in graph.node if n.op_type == "Constant"}
    )
    bits = [int(values[n.input[3]]) for n in graph.node if n.op_type == "Quant"]
    assert len(bits) >= 60 and set(bits) == {2, 4, 8}
    emulation = EmulationBackend(report.int8_model)
    image = images.images[0]
    got = emulation.run(quantize_input(image, 7))
    floated = EmulationBackend(report.int8_model, arithmetic="float").run(quantize_input(image, 7))
    assert all(np.array_equal(got[r], floated[r]) for r in ("semi", "desc"))  # the clips on the integer codes
    with torch.no_grad():
        semi, _ = model.eval()(torch.from_numpy(image)[None, None])
    expected = _codes(semi[0].permute(1, 2, 0).numpy(), model.fix_points()["semi"])
    assert expected.min() >= -8 and expected.max() <= 7
    assert np.abs(expected - got["semi"][0]).max() <= 1
    _check_in_qonnx(report.qonnx_model, model, image)


def _check_in_qonnx(path, model, image):
    """The QONNX file loads in qonnx and its executor gives the Brevitas model's outputs exactly: the export
    rewrites Brevitas' "ROUND" (ties to even) into the trained rounding (qat_export._dpu_rounding_in_qonnx); with
    "ROUND" half of the semi values here were 1-4 steps off."""
    pytest.importorskip("qonnx")
    from qonnx.core.modelwrapper import ModelWrapper
    from qonnx.core.onnx_exec import execute_onnx
    from qonnx.util.cleanup import cleanup_model

    wrapper = cleanup_model(ModelWrapper(str(path)))  # shapes inferred, constants folded: what FINN starts from
    graph = wrapper.graph
    with torch.no_grad():
        semi, desc = model.eval()(torch.from_numpy(image)[None, None])
    out = execute_onnx(wrapper, {graph.input[0].name: image[None, None].astype(np.float32)})
    got = [out[o.name] for o in graph.output]
    fix = model.fix_points()
    for name, value, reference in zip(("semi", "desc"), got, (semi, desc)):
        step = 2.0 ** -fix[name]
        steps = np.abs(value - reference.numpy()) / step
        assert value.shape == tuple(reference.shape), name
        assert steps.max() == 0, (name, steps.max(), np.mean(steps > 0))


def test_labels_are_consistent_under_a_known_warp(float_model, tmp_path):
    import cv2

    from superpoint_dpu.core.io import read_image
    from superpoint_dpu.evaluation.homography import warp_points
    from superpoint_dpu.runtime.preprocess import fit_to_size, preprocess

    height, width = 120, 160
    image = preprocess(fit_to_size(read_image(BOAT / "1.png"), height, width)[0]).image
    h = np.array([[0.95, 0.08, 6.0], [-0.06, 0.97, 4.0], [0.0, 0.0, 1.0]])
    warped = cv2.warpPerspective(image, h, (width, height), flags=cv2.INTER_LINEAR)
    config = AdaptationConfig(num_homographies=6)
    a = adapt(float_model, image, config, np.random.default_rng(0))
    b = adapt(float_model, warped, config, np.random.default_rng(1))
    moved = warp_points(a.keypoints, h)
    inside = (moved[:, 0] >= 8) & (moved[:, 0] < width - 8) & (moved[:, 1] >= 8) & (moved[:, 1] < height - 8)
    assert inside.sum() >= 10
    d = np.sqrt(((moved[inside][:, None] - b.keypoints[None]) ** 2).sum(-1)).min(1)
    assert np.mean(d <= 3) >= 0.5, np.mean(d <= 3)
    assert a.heatmap.shape == (height, width) and float(a.heatmap.max()) <= 1.0

    paths = [str(BOAT / "1.png")]
    index = make_labels(image[None], paths, tmp_path / "labels", config, device="cpu", progress=False)
    first = (tmp_path / "labels").glob("*.npz").__next__().stat().st_mtime_ns
    make_labels(image[None], paths, tmp_path / "labels", config, device="cpu", progress=False)
    assert next((tmp_path / "labels").glob("*.npz")).stat().st_mtime_ns == first  # cached
    assert len(load_labels(index.parent, paths, (height, width))) == 1
    moved = tmp_path / "elsewhere" / "1.png"  # the same image in another folder (another checkout, venv)
    moved.parent.mkdir()
    moved.write_bytes((BOAT / "1.png").read_bytes())
    make_labels(image[None], [str(moved)], tmp_path / "labels", config, device="cpu", progress=False)
    assert next((tmp_path / "labels").glob("*.npz")).stat().st_mtime_ns == first  # still cached
    assert len(load_labels(index.parent, [str(moved)], (height, width))) == 1
    with pytest.raises(ConfigError, match="other images"):
        load_labels(index.parent, paths, (height, width))
    with pytest.raises(ConfigError, match="240x320"):
        load_labels(index.parent, paths, (240, 320))


def test_bad_inputs_raise_clear_errors(tmp_path, weights_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(CalibrationError, match="no image files"):
        load_training_images([tmp_path / "empty"], *SIZE, progress=False)
    with pytest.raises(CalibrationError, match="no training image folders"):
        load_training_images([], *SIZE)
    for text in ("9", "8-4", "four", "4-2-1", ""):
        with pytest.raises(ConfigError, match="does not parse"):
            qat.parse_bits(text)
    with pytest.raises(ConfigError):
        qat.QatConfig(bits="4-x-4")
    with pytest.raises(WeightsError, match="not a superpoint-dpu QAT checkpoint"):
        qat.read_checkpoint(weights_path)  # the float weights of the network: another kind of file
    torch.save({"kind": qat.CHECKPOINT_KIND, "shapes": {"fc": [10, 5, 1]}}, str(tmp_path / "other.pt"))
    with pytest.raises(WeightsError, match="another model"):
        qat.read_checkpoint(tmp_path / "other.pt")
    from superpoint_dpu.cli import main

    assert main(["qat", "--images", str(tmp_path / "empty"), "--out", str(tmp_path / "run"), "--steps", "1"]) == 2
    assert main(["qat", "--images", str(tmp_path), "--bits", "5-5", "--out", str(tmp_path / "run")]) == 2


def test_cli_labels_then_qat_then_fidelity_ready_export(tmp_path, weights_path):
    """`labels` and `qat` end to end at a tiny size: labels reused, checkpoint, QDQ model the emulation loads."""
    from superpoint_dpu.cli import main
    from superpoint_dpu.runtime.emulation import EmulationBackend

    common = ["--images", str(TUM[0].parent), "--size", "48x64", "--homographies", "2", "--weights", str(weights_path)]
    assert main(["labels", *common, "--out", str(tmp_path / "labels")]) == 0
    assert len(list((tmp_path / "labels").glob("*.npz"))) == len(TUM)
    run = ["qat", *common, "--labels", str(tmp_path / "labels"), "--out", str(tmp_path / "run"), "--steps", "1"]
    run += ["--batch", "1", "--export-size", "48x64"]
    assert main([*run, "--no-export"]) == 0
    assert not (tmp_path / "run" / "export").exists()
    assert main(run) == 0  # the finished checkpoint: exported, not trained further
    assert qat.read_checkpoint(tmp_path / "run" / "checkpoint.pt")["step"] == 1
    model = tmp_path / "run" / "export" / "superpoint_qat_int8_48x64.onnx"
    assert EmulationBackend(model).outputs["desc"].shape == (1, 6, 8, 256)
    assert (tmp_path / "run" / "export" / "superpoint_qat_int8_48x64_fp32.onnx").is_file()
    fidelity = ["qat", *common, "--objective", "fidelity", "--out", str(tmp_path / "fid"), "--steps", "1"]
    assert main([*fidelity, "--batch", "1", "--export-size", "48x64"]) == 0
    assert not (tmp_path / "fid" / "labels").exists()  # the fidelity objective needs no labels
    assert EmulationBackend(tmp_path / "fid" / "export" / "superpoint_qat_int8_48x64.onnx").layers
    assert main([*fidelity, "--batch", "1", "--export-size", "48x64", "--match-count"]) == 0
    card = json.loads((tmp_path / "fid" / "export" / "superpoint_qat_int8_48x64.qat.json").read_text())
    assert -8 <= card["detector_bias_codes"] <= 8


def test_photometric_views_change_the_light_not_the_geometry(images, plain_labels):
    """Each view gets its own photometric change (seeded), in [0, 1]; the warps and targets stay as without it."""
    from superpoint_dpu.quantize.qat.photometric import augment

    image = images.images[0]
    a, b = augment(image, np.random.default_rng(3)), augment(image, np.random.default_rng(3))
    np.testing.assert_array_equal(a, b)
    assert a.dtype == np.float32 and a.shape == image.shape and 0.0 <= a.min() and a.max() <= 1.0
    assert np.abs(a - image).mean() > 0.01
    warp = AdaptationConfig(**qat.QatConfig(size=SIZE).warp)
    labels = plain_labels
    plain = qat.make_batch(images.images, labels, [0, 1], [np.random.default_rng(s) for s in (0, 1)], warp)
    lit = qat.make_batch(
        images.images, labels, [0, 1], [np.random.default_rng(s) for s in (0, 1)], warp, photometric=True
    )
    for key in ("h", "valid", "target", "target_warped"):
        np.testing.assert_array_equal(plain[key], lit[key])
    assert not np.array_equal(plain["image"], lit["image"]) and not np.array_equal(plain["warped"], lit["warped"])


def test_export_with_detector_bias_codes_moves_the_qdq_model_and_the_vitis_handoff_alike(
    trained, tmp_path, weights_path
):
    import onnx

    from superpoint_dpu.quantize.count_calibration import detector_bias

    checkpoint = trained[0]
    plain = qat_export.export_qat(checkpoint, tmp_path / "plain", *SIZE, weights=weights_path)
    raised = qat_export.export_qat(checkpoint, tmp_path / "raised", *SIZE, weights=weights_path, detector_bias_codes=2)
    assert raised.detector_bias_codes == 2 and "2 codes added" in qat_export.format_export(raised)
    assert raised.fix_points == plain.fix_points  # bias codes only: no fix point moves

    def codes(report):
        model = onnx.load(report.int8_model)
        name = detector_bias(model)
        return next(onnx.numpy_helper.to_array(t) for t in model.graph.initializer if t.name == name).astype(int)

    a, b = codes(plain), codes(raised)
    assert np.array_equal(b[:64], a[:64] + 2) and b[64] == a[64]
    fp = plain.fix_points["convPb.bias"]

    def vitis_bias(report):
        state = torch.load(f"{report.vitis_dir}/deployable_qat.pth", weights_only=True)
        return state["convs.convPb.bias"].numpy() * 2.0**fp

    assert np.array_equal(vitis_bias(plain), a) and np.array_equal(vitis_bias(raised), b)
    lowered = qat_export.export_qat(checkpoint, tmp_path / "low", *SIZE, weights=weights_path, detector_bias_codes=-1)
    assert "1 codes taken from" in qat_export.format_export(lowered)
    c = codes(lowered)
    assert np.array_equal(c[:64], a[:64] - 1) and c[64] == a[64] and np.array_equal(vitis_bias(lowered), c)
    with pytest.raises(qat_export.QuantizationError, match="int8 range"):
        qat_export.export_qat(checkpoint, tmp_path / "far", *SIZE, weights=weights_path, detector_bias_codes=400)
