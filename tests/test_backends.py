"""ONNX export and the onnxruntime backend against PyTorch; bad model files."""

import numpy as np
import pytest

pytest.importorskip("onnx", reason="needs the host or dev extras")
pytest.importorskip("torch", reason="needs the host or dev extras")
import onnx
import torch
from conftest import TUM

from superpoint_dpu.core.errors import BackendError, ImageError, ModelError
from superpoint_dpu.core.io import read_image
from superpoint_dpu.models.export import export_onnx
from superpoint_dpu.runtime.backends import OnnxBackend, make_backend
from superpoint_dpu.runtime.pipeline import SuperPoint
from superpoint_dpu.runtime.preprocess import float_input, preprocess


@pytest.fixture(scope="module")
def onnx_240(tmp_path_factory, torch_backend):
    path = tmp_path_factory.mktemp("onnx") / "sp_240x320.onnx"
    report = export_onnx(torch_backend.network, path, 240, 320, metadata={"weights_sha256": "x"})
    assert max(report.values()) < 1e-4
    return path


def test_onnx_model_has_raw_heads_and_metadata(onnx_240):
    model = onnx.load(str(onnx_240))
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta["producer"] == "superpoint-dpu" and meta["height"] == "240" and meta["layout"] == "open"
    ops = {n.op_type for n in model.graph.node}
    assert "Softmax" not in ops and "DepthToSpace" not in ops


def test_onnx_backend_matches_torch_on_a_real_image(onnx_240, torch_backend):
    image = read_image(TUM[0])[120:360, 160:480]
    x = float_input(preprocess(image).image)
    ort_out = OnnxBackend(onnx_240).run(x)
    torch_out = torch_backend.run(x)
    for role, channels in (("semi", 65), ("desc", 256)):
        assert ort_out[role].shape == (1, 30, 40, channels)
        scale = np.abs(torch_out[role]).max()
        assert np.abs(ort_out[role] - torch_out[role]).max() <= 1e-4 * scale
    f_onnx = SuperPoint(OnnxBackend(onnx_240)).detect(image)
    f_torch = SuperPoint(torch_backend).detect(image)
    same = set(map(tuple, f_onnx.keypoints)) & set(map(tuple, f_torch.keypoints))
    assert len(same) >= 0.98 * len(f_torch)


def test_onnx_backend_without_model_exports_per_size(tmp_path, monkeypatch, weights_path):
    monkeypatch.setenv("SUPERPOINT_DPU_CACHE", str(tmp_path))
    backend = make_backend("onnx", weights=weights_path)
    out = backend.run(float_input(np.zeros((64, 96), np.float32)))
    assert out["semi"].shape == (1, 8, 12, 65)
    assert len(list((tmp_path / "onnx").glob("*64x96.onnx"))) == 1


def test_fixed_size_model_refuses_other_sizes(onnx_240):
    sp = SuperPoint(OnnxBackend(onnx_240))
    with pytest.raises(ImageError, match="240x320"):
        sp.detect(np.zeros((480, 640), np.uint8))
    with pytest.raises(BackendError, match="240x320"):
        sp.backend.run(float_input(np.zeros((80, 80), np.float32)))


def test_not_an_onnx_file(tmp_path):
    path = tmp_path / "model.onnx"
    path.write_bytes(b"\x00garbage")
    with pytest.raises(ModelError, match="not an ONNX model"):
        OnnxBackend(path)
    with pytest.raises(ModelError, match="does not exist"):
        OnnxBackend(tmp_path / "missing.onnx")


def test_onnx_model_that_is_not_superpoint(tmp_path):
    path = tmp_path / "other.onnx"
    net = torch.nn.Sequential(torch.nn.Conv2d(1, 4, 3, padding=1))
    torch.onnx.export(net, torch.zeros(1, 1, 32, 32), str(path), input_names=["x"], output_names=["y"], dynamo=False)
    with pytest.raises(ModelError, match="65 and 256"):
        OnnxBackend(path)


def test_export_size_must_be_multiple_of_8(tmp_path, torch_backend):
    with pytest.raises(ModelError, match="multiples of 8"):
        export_onnx(torch_backend.network, tmp_path / "x.onnx", 100, 64)


def test_unknown_backend_and_wrong_input():
    with pytest.raises(BackendError, match="unknown backend"):
        make_backend("tpu")


def test_torch_backend_rejects_wrong_input(torch_backend):
    with pytest.raises(BackendError, match="NHWC"):
        torch_backend.run(np.zeros((1, 1, 32, 32), np.float32))
    with pytest.raises(BackendError, match="multiples of 8"):
        torch_backend.run(np.zeros((1, 30, 32, 1), np.float32))
