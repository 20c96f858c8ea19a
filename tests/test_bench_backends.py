"""bench backends: every backend timed side by side per size, each as a ratio to FP32 onnxruntime."""

import json

from conftest import TUM, requires

from superpoint_dpu.cli import main


@requires("torch", "onnxruntime", "quark")
def test_bench_backends_times_every_backend_against_onnxruntime(int8_model, tmp_path, capsys):
    out = tmp_path / "b.json"
    argv = ["bench", "backends", "--sizes", "64x80", "--rounds", "2", "--threads", "1", "--image", str(TUM[0])]
    assert main(argv + ["--model", str(int8_model.model), "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    (size,) = report["sizes"]
    assert report["threads"] == 1 and (size["height"], size["width"]) == (64, 80)
    assert size["ratio"]["onnx"] == 1.0 and all(v > 0 for v in size["median_ms"].values())
    assert all(len(v) == 2 for v in size["rounds_ms"].values())
    assert size["identical"] and set(size["median_ms"]) == {"torch", "onnx", "int8-float", "int8"}
    assert "INT8 emulation, integer" in capsys.readouterr().out
