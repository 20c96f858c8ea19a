"""The INT8 model `--backend int8` runs without --model (quantize/default_model.py): the shipped QAT model for the
shipped weights, re-targeted to the size asked for; PTQ's default recipe for any other weights."""

import json

import numpy as np
import pytest
from conftest import TUM, requires

from superpoint_dpu.core.artifacts import CACHE_ENV, PROJECT_INT8_MODELS, PROJECT_WEIGHTS, sha256_of
from superpoint_dpu.core.errors import WeightsError


def test_the_shipped_int8_model_belongs_to_the_shipped_weights_and_is_checked(monkeypatch):
    from superpoint_dpu.core.artifacts import project_int8_model

    path = project_int8_model(PROJECT_WEIGHTS["optical"][1])
    assert path.name == PROJECT_INT8_MODELS["optical"][0] and sha256_of(path) == PROJECT_INT8_MODELS["optical"][1]
    card = json.loads(path.with_suffix(".json").read_text())
    assert card["sha256"] == PROJECT_INT8_MODELS["optical"][1] and card["licence"].startswith("Apache-2.0")
    assert card["started_from"]["sha256"] == PROJECT_WEIGHTS["optical"][1]
    assert project_int8_model("0" * 64) is None  # weights of one's own have no shipped INT8 model
    monkeypatch.setitem(PROJECT_INT8_MODELS, "optical", (path.name, "0" * 64))
    with pytest.raises(WeightsError, match="damaged installation"):
        project_int8_model(PROJECT_WEIGHTS["optical"][1])


@requires("onnx", "onnxruntime")
def test_the_shipped_model_is_the_dpu_scheme_and_its_card_gives_its_fix_points():
    import onnx

    from superpoint_dpu.core.artifacts import project_int8_model
    from superpoint_dpu.quantize.ptq import check_dpu_quantization
    from superpoint_dpu.runtime.emulation import EmulationBackend

    path = project_int8_model(PROJECT_WEIGHTS["optical"][1])
    tensors = check_dpu_quantization(onnx.load(str(path)))  # power-of-two scales, zero point 0, int8
    card = json.loads(path.with_suffix(".json").read_text())
    assert len(tensors) == card["quantised_tensors"]
    emulation = EmulationBackend(path)
    assert emulation.fixed_size == (480, 640) and emulation.input.fix_point == card["fix_points"]["input"]
    assert {k: emulation.outputs[k].fix_point for k in ("semi", "desc")} == {
        k: card["fix_points"][k] for k in ("semi", "desc")
    }


@requires("torch", "onnx", "onnxruntime")
def test_default_int8_model_is_the_shipped_one_re_targeted_and_the_integer_path_is_exact(monkeypatch, tmp_path):
    from superpoint_dpu.core.io import read_image
    from superpoint_dpu.quantize import default_model
    from superpoint_dpu.runtime.emulation import EmulationBackend
    from superpoint_dpu.runtime.preprocess import fit_to_size, preprocess, quantize_input

    monkeypatch.setenv(CACHE_ENV, str(tmp_path))
    path = default_model.default_int8_model(None, 120, 160)
    assert path.is_relative_to(tmp_path) and path.name.endswith("-as-120x160.onnx")
    integer = EmulationBackend(path)
    floated = EmulationBackend(path, arithmetic="float")
    assert integer.fixed_size == (120, 160) and {layer.path for layer in integer.layers} == {"fast"}
    for image_path in TUM[:2]:
        x = quantize_input(preprocess(fit_to_size(read_image(image_path), 120, 160)[0]).image, integer.input.fix_point)
        a, b = integer.run(x), floated.run(x)
        assert all(a[k].dtype == np.int8 and np.array_equal(a[k], b[k]) for k in ("semi", "desc"))
    # a damaged copy in the cache is replaced from the package, not used
    copy = next(tmp_path.rglob("*" + PROJECT_INT8_MODELS["optical"][0]))
    copy.write_bytes(b"damaged")
    assert default_model.default_int8_model("optical", 120, 160) == path
    assert sha256_of(copy) == PROJECT_INT8_MODELS["optical"][1]


def test_other_weights_get_the_ptq_default_recipe(monkeypatch, weights_path):
    from superpoint_dpu.quantize import default_model, ptq

    calls = []
    monkeypatch.setattr(ptq, "cached_int8_model", lambda *args: calls.append(args) or "ptq.onnx")
    assert default_model.shipped_int8_model(weights_path) is None
    assert default_model.default_int8_model(weights_path, 120, 160, progress=False) == "ptq.onnx"
    assert calls == [(weights_path, 120, 160, False)]
