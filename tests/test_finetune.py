"""FP32 fine-tuning (quantize/finetune.py): the loss falls, the result loads as weights, the card tells the truth."""

import json

import numpy as np
import pytest
from conftest import TUM

torch = pytest.importorskip("torch")
pytest.importorskip("onnxruntime")

from superpoint_dpu.core.artifacts import sha256_of  # noqa: E402
from superpoint_dpu.core.errors import ConfigError  # noqa: E402
from superpoint_dpu.models.weights import load_superpoint  # noqa: E402
from superpoint_dpu.quantize import finetune as ft  # noqa: E402
from superpoint_dpu.quantize.labels import AdaptationConfig, Label, dense_heatmap, detect_points  # noqa: E402
from superpoint_dpu.quantize.qat import QatConfig  # noqa: E402
from superpoint_dpu.quantize.training_data import load_training_images  # noqa: E402

SIZE = (48, 64)


@pytest.fixture(scope="module")
def data(weights_path):
    from superpoint_dpu.models.deployable import deployable

    images = load_training_images([TUM[0].parent], *SIZE, progress=False)
    net, _ = load_superpoint(weights_path)
    heat = dense_heatmap(deployable(net), images.images)
    return images, [Label(*detect_points(h, AdaptationConfig()), h) for h in heat]


def test_finetune_writes_loadable_weights_and_a_true_model_card(data, tmp_path, weights_path):
    images, labels = data
    config = QatConfig(steps=8, batch=2, size=SIZE, lr=1e-3, distill=0.0, lr_schedule="constant")
    result = ft.finetune(images.images, labels, tmp_path, config, weights=weights_path, sources=["tum"], progress=False)
    assert result.steps == 8 and len(result.losses) == 8
    card = json.loads((tmp_path / ft.CARD_NAME).read_text())
    assert card["sha256"] == result.sha256 == sha256_of(tmp_path / ft.WEIGHTS_NAME)
    assert card["started_from"]["sha256"] == sha256_of(weights_path)
    assert card["data"] == {"images": len(images.images), "sources": ["tum"], "labels": "homographic adaptation"}
    assert "bits" not in card["config"] and card["config"]["distill"] == 0.0
    assert card["steps"] == 8 and set(card["losses"]["last_10_steps"]) == {"detector", "descriptor", "total"}
    tuned, info = load_superpoint(tmp_path / ft.WEIGHTS_NAME)
    start, start_info = load_superpoint(weights_path)
    assert info.layout == start_info.layout
    moved = [k for k, v in tuned.state_dict().items() if not torch.equal(v, start.state_dict()[k])]
    assert moved, "the weights must have trained"
    assert not [k for k in moved if "running_" in k], "the BatchNorm statistics must stay as loaded"
    x = torch.from_numpy(images.images[:1, None].astype(np.float32))
    with torch.no_grad():
        assert not torch.equal(tuned(x)[0], start(x)[0])


def test_finetune_reduces_the_label_loss(data, tmp_path, weights_path):
    """Fixed data, 12 steps at a high learning rate: the label losses of the last steps are below the first's."""
    images, labels = data
    config = QatConfig(steps=12, batch=2, size=SIZE, lr=1e-3, distill=0.0)
    result = ft.finetune(images.images, labels, tmp_path, config, weights=weights_path, progress=False)
    first, last = ft.mean_losses(result.losses, slice(0, 3)), ft.mean_losses(result.losses, slice(-3, None))
    assert last["total"] < first["total"], (first, last)


def test_finetune_refuses_what_it_cannot_do(data, tmp_path, weights_path):
    images, labels = data
    with pytest.raises(ConfigError, match="make the labels"):
        ft.finetune(images.images, labels[:1], tmp_path, QatConfig(size=SIZE), weights=weights_path)
    with pytest.raises(ConfigError, match="trains on labels"):
        ft.finetune(images.images, labels, tmp_path, QatConfig(size=SIZE, objective="fidelity"), weights=weights_path)
    assert not any(tmp_path.iterdir()), "nothing is written when the run is refused"


def test_cli_finetune_then_detect_with_the_weights(tmp_path, weights_path, capsys):
    from superpoint_dpu.cli import main

    common = ["--images", str(TUM[0].parent), "--size", "48x64", "--homographies", "2", "--weights", str(weights_path)]
    assert main(["finetune", *common, "--out", str(tmp_path / "run"), "--steps", "2", "--batch", "1"]) == 0
    out = capsys.readouterr().out
    assert "SHA-256" in out and (tmp_path / "run" / "labels").is_dir()
    tuned = tmp_path / "run" / ft.WEIGHTS_NAME
    assert main(["detect", str(TUM[0]), "--weights", str(tuned), "--json", str(tmp_path / "d.json")]) == 0
    assert json.loads((tmp_path / "d.json").read_text())
