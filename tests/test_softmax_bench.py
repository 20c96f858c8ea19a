"""Re-targeting a QDQ model to another size, and the softmax-placement benchmark on a tiny size."""

import json
import math
import os
from dataclasses import fields

import cv2
import numpy as np
import pytest

pytest.importorskip("onnx", reason="needs the host or dev extras")
import onnx
from conftest import BOAT, DATA, TUM
from onnx import helper

from superpoint_dpu.cli import main
from superpoint_dpu.core.errors import ConfigError, ImageError, ModelError
from superpoint_dpu.core.io import read_image
from superpoint_dpu.evaluation.bench_plots import plot_softmax_bench
from superpoint_dpu.evaluation.softmax_bench import (
    PlacementResult,
    format_tables,
    pick_folder,
    run_softmax_bench,
    verified_matches,
)
from superpoint_dpu.quantize.outliers import fix_points, set_fix_points
from superpoint_dpu.quantize.ptq import quantize_superpoint
from superpoint_dpu.quantize.resize import resize_model
from superpoint_dpu.runtime.emulation import EmulationBackend
from superpoint_dpu.runtime.preprocess import fit_to_size, preprocess, quantize_input

SOURCE = (64, 80)
TARGET = (48, 96)


@pytest.fixture(scope="module")
def models(tmp_path_factory, weights_path):
    folder = tmp_path_factory.mktemp("resize")
    paths = {}
    for size in (SOURCE, TARGET):
        paths[size] = folder / f"sp_{size[0]}x{size[1]}_int8.onnx"
        quantize_superpoint(
            [DATA / "tum_fr2_desk"], *size, paths[size], weights=weights_path, num_images=2, progress=False
        )
    return paths


def test_resized_model_equals_one_quantised_at_that_size_with_the_same_fix_points(models, tmp_path):
    resized = resize_model(models[SOURCE], *TARGET)
    assert resized != models[SOURCE] and resized.parent == models[SOURCE].parent
    quantised = onnx.load(str(models[TARGET]))
    source_fix_points = fix_points(onnx.load(str(models[SOURCE])))
    assert fix_points(quantised) != source_fix_points  # calibration at another size moved some
    set_fix_points(quantised, source_fix_points)
    reference_path = tmp_path / "target_with_source_fix_points.onnx"
    onnx.save(quantised, str(reference_path))
    a, b = EmulationBackend(resized), EmulationBackend(reference_path)
    assert a.fixed_size == TARGET and a.input == b.input and a.outputs == b.outputs
    for path in TUM + [BOAT / "1.png"]:
        x = quantize_input(preprocess(fit_to_size(read_image(path), *TARGET)[0]).image, a.input.fix_point)
        out_a, out_b = a.run(x), b.run(x)
        assert np.array_equal(out_a["semi"], out_b["semi"]) and np.array_equal(out_a["desc"], out_b["desc"])


def test_resize_is_cached_and_rebuilt_when_the_source_changes(models, tmp_path):
    source = tmp_path / "src_int8.onnx"
    source.write_bytes(models[SOURCE].read_bytes())
    first = resize_model(source, 32, 40)
    stamp = first.stat().st_mtime_ns
    assert resize_model(source, 32, 40) == first and first.stat().st_mtime_ns == stamp
    assert resize_model(source, *SOURCE) == source  # already that size
    source.write_bytes(models[TARGET].read_bytes())  # another model under the same name
    rebuilt = resize_model(source, 32, 40)
    assert (
        rebuilt == first
        and EmulationBackend(rebuilt).outputs["semi"].fix_point
        == EmulationBackend(models[TARGET]).outputs["semi"].fix_point
    )
    meta = {p.key: p.value for p in onnx.load(str(rebuilt)).metadata_props}
    assert (meta["height"], meta["width"]) == ("32", "40")


def test_resize_refuses_bad_sizes_and_size_dependent_models(models, tmp_path):
    with pytest.raises(ConfigError, match="multiples of 8"):
        resize_model(models[SOURCE], 60, 80)
    x = helper.make_tensor_value_info("image", onnx.TensorProto.FLOAT, [1, 1, 16, 16])
    y = helper.make_tensor_value_info("flat", onnx.TensorProto.FLOAT, [1, 256])
    z = helper.make_tensor_value_info("same", onnx.TensorProto.FLOAT, [1, 1, 16, 16])
    graph = helper.make_graph(
        [helper.make_node("Flatten", ["image"], ["flat"]), helper.make_node("Identity", ["image"], ["same"])],
        "g",
        [x],
        [y, z],
    )
    path = tmp_path / "flatten.onnx"
    onnx.save(helper.make_model(graph), str(path))
    with pytest.raises(ModelError, match="Flatten"):
        resize_model(path, 32, 32)
    with pytest.raises(ModelError, match="does not exist"):
        resize_model(tmp_path / "missing.onnx", 32, 32)


def test_verified_matches_keeps_the_geometric_ones():
    cv2.setRNGSeed(0)
    rng = np.random.default_rng(0)
    kp1 = rng.uniform(0, 300, (100, 2)).astype(np.float32)
    kp2 = kp1 + np.float32([6.0, 0.0])  # a sideways translation: epipolar lines are the rows
    kp2[70:] = rng.uniform(0, 300, (30, 2))  # 30 wrong matches
    pairs = np.stack([np.arange(100), np.arange(100)], axis=1)
    assert 68 <= verified_matches(kp1, kp2, pairs) <= 75
    assert verified_matches(kp1, kp2, pairs[:7]) == 0


def test_frames_go_to_the_folder_of_the_closest_aspect_ratio():
    tum, boat = TUM[0].parent, BOAT
    assert pick_folder([tum, boat], 480, 640) == tum
    assert pick_folder([tum, boat], 680, 850) == boat
    with pytest.raises(ImageError, match="at least 2"):
        pick_folder([DATA / "xmodels"], 480, 640)


def test_bench_on_a_tiny_size_fills_every_column(models, tmp_path):
    bench = run_softmax_bench(
        [TUM[0].parent],
        "int8",
        models[SOURCE],
        sizes=[(60, 80)],
        rounds=2,
        min_pass_s=0.0,
        min_frames=3,
        progress=False,
    )
    assert bench.threads >= 1 and len(bench.sizes) == 1
    size = bench.sizes[0]
    assert (size.height, size.width, size.run_height, size.run_width) == (60, 80, 56, 80)
    assert size.dataset == "TUM" and size.num_frames == len(TUM) and size.frames_per_pass >= 3
    assert list(size.placements) == ["ps", "ps-sparse", "ps-int8"]
    for result in size.placements.values():
        for f in fields(PlacementResult):
            value = getattr(result, f.name)
            if isinstance(value, float):
                assert math.isfinite(value) and value >= 0, f.name
        assert result.backend_ms > 0 and result.serial_fps > 0 and result.stream_fps > 0
        assert result.bound_fps >= result.serial_fps * 0.5 and result.stream_identical
        assert 0 < result.verified_matches <= result.matches and result.frames_timed == 2 * size.frames_per_pass
        assert (
            len(result.stream_ratio_rounds) == len(result.stream_speedup_rounds) == len(result.serial_fps_rounds) == 2
        )
        assert 0 < result.stream_gain_ceiling < 1 and result.paced_late == 0
    ps, sparse, dpu = (size.placements[p] for p in ("ps", "ps-sparse", "ps-int8"))
    assert ps.matches == sparse.matches and sparse.cells_evaluated < 1.0 == ps.cells_evaluated
    assert dpu.softmax_ms > 0 and dpu.keypoints > 0  # the model's softmax runs on the PS, from the same heads
    table = format_tables(bench)
    assert "Streaming over 3 cells" in table
    rows = [line for line in table.splitlines() if line.startswith("| 80×60 (run 80×56)")]
    assert len(rows) == 4 and rows[0].count("|") == 2 + 4 * 3 + 1 and rows[1].count("|") == 16
    json.dumps(bench.to_dict())
    png = plot_softmax_bench(bench, tmp_path / "bench.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_paced_bench_replays_the_emulation_at_the_given_stage_time(models):
    bench = run_softmax_bench(
        [TUM[0].parent],
        "int8",
        models[SOURCE],
        sizes=[(60, 80)],
        placements=["ps", "dpu"],
        rounds=2,
        min_pass_s=0.0,
        min_frames=3,
        progress=False,
        pace="8",
    )
    size = bench.sizes[0]
    assert bench.pace == "8" and size.paced_ms == 8.0
    plain = run_softmax_bench(
        [TUM[0].parent],
        "int8",
        models[SOURCE],
        sizes=[(60, 80)],
        placements=["ps", "dpu"],
        rounds=2,
        min_pass_s=0.0,
        min_frames=3,
        progress=False,
    )
    for p, result in size.placements.items():
        assert result.paced_late == 0 and result.backend_ms >= 8.0  # every timed call replayed, held 8 ms
        assert result.stream_identical and result.matches == plain.sizes[0].placements[p].matches
    assert "paced 8.00 ms" in format_tables(bench) and "replayed at a paced stage time (8 ms)" in format_tables(bench)


def test_bench_refuses_bad_requests(models):
    with pytest.raises(ConfigError, match="placements"):
        run_softmax_bench([TUM[0].parent], "int8", models[SOURCE], placements=["gpu"])
    with pytest.raises(ConfigError, match="--model"):
        run_softmax_bench([TUM[0].parent], "int8", None)


def test_cli_bench_softmax(models, tmp_path, capsys):
    out = tmp_path / "bench.json"
    rc = main(
        [
            "bench",
            "softmax",
            "--frames",
            str(TUM[0].parent),
            "--model",
            str(models[SOURCE]),
            "--sizes",
            "32x40",
            "--placements",
            "ps",
            "dpu",
            "--rounds",
            "1",
            "--threads",
            "1",
            "--json",
            str(out),
            "--plot",
            str(tmp_path / "bench.png"),
        ]
    )
    assert rc == 0
    report = json.loads(out.read_text())
    assert report["threads"] == 1 and list(report["sizes"][0]["placements"]) == ["ps", "ps-int8"]
    assert out.with_suffix(".md").read_text().startswith("Softmax placement")
    assert os.path.getsize(tmp_path / "bench.png") > 0
    assert "stream / bound" in capsys.readouterr().out
    assert (
        main(
            ["bench", "softmax", "--frames", str(tmp_path / "none"), "--model", str(models[SOURCE]), "--sizes", "32x40"]
        )
        == 2
    )
