"""DpuBackend on fake pynq_dpu / vart / xir modules (tests/fakes), built from the real sources (docs/TOOLCHAIN.md)."""

import gc
import importlib.util
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from conftest import BOAT, DATA, INT8_SIZE, GoldenInt8Backend
from xmodel_factory import FP_30, write_superpoint_xmodel

from superpoint_dpu.core.errors import BackendError, MissingDependencyError, XModelError
from superpoint_dpu.core.fixed_point import cpu_softmax
from superpoint_dpu.core.io import read_image
from superpoint_dpu.runtime.pipeline import SuperPoint
from superpoint_dpu.runtime.preprocess import fit_to_size, preprocess

H, W = INT8_SIZE


@pytest.fixture
def emulation(request, real_outputs):
    """The int8 backend the fake DPU reproduces: the real INT8 emulation where the host extras are installed, else
    the golden heads (numpy only), so that these tests also run in the board's environment."""
    if all(importlib.util.find_spec(m) for m in ("torch", "onnxruntime", "quark")):
        from superpoint_dpu.runtime.emulation import EmulationBackend

        return EmulationBackend(request.getfixturevalue("int8_model").model)
    return GoldenInt8Backend(real_outputs, INT8_SIZE)


def _xmodel(tmp_path, emu, **options):
    """A compiled-xmodel look-alike with the emulation model's fix points; desc sorts before semi by name."""
    fix_points = {65: emu.outputs["semi"].fix_point, 256: emu.outputs["desc"].fix_point}
    options.setdefault("softmax_fix_point", 7)
    return write_superpoint_xmodel(
        tmp_path / "superpoint.xmodel",
        h=H,
        w=W,
        swap=True,
        fix_points=fix_points,
        input_fix_point=emu.input.fix_point,
        **options,
    )


def _dpu_runs(vart, emu):
    """The fake DPU computes what the emulation computes (head0 = desc, head1 = semi, as swap=True names them)."""

    def network(x):
        out = emu.run(x)
        return {"head0_download": out["desc"], "head1_download": out["semi"]}

    vart.network = network


def _image(name="1.png"):
    return fit_to_size(read_image(BOAT / name), H, W)[0]


def _x(emu, name="1.png"):
    """The int8 network input of a boat image, as the pipeline makes it."""
    return SuperPoint(emu).encode(preprocess(_image(name)).image)


def test_dpu_backend_gives_the_emulation_features_for_every_placement(fakes, emulation, tmp_path):
    from superpoint_dpu.runtime.dpu import DpuBackend

    pynq_dpu, vart = fakes
    _dpu_runs(vart, emulation)
    dpu = DpuBackend(_xmodel(tmp_path, emulation))
    assert (dpu.input.shape, dpu.input.dtype, dpu.input.fix_point) == (
        emulation.input.shape,
        emulation.input.dtype,
        emulation.input.fix_point,
    )
    for role in ("semi", "desc"):
        assert (dpu.outputs[role].shape, dpu.outputs[role].fix_point) == (
            emulation.outputs[role].shape,
            emulation.outputs[role].fix_point,
        )
    placements = ("ps", "ps-sparse", "ps-int8", "dpu")  # dpu: the alias of ps-int8
    for name in ("1.png", "2.png"):
        ours = SuperPoint(dpu).detect_placements(_image(name), placements)
        ref = SuperPoint(emulation).detect_placements(_image(name), placements)
        for p in placements:
            assert len(ours[p]) > 50
            np.testing.assert_array_equal(ours[p].keypoints, ref[p].keypoints)
            np.testing.assert_array_equal(ours[p].scores, ref[p].scores)
            np.testing.assert_array_equal(ours[p].descriptors, ref[p].descriptors)
    assert set(vart.dtypes_seen) == {"int8"}
    assert "CPU subgraph 'subgraph_cpu'" in dpu.notes[-1] and "fix point 7" in dpu.notes[-1]


def test_dpu_softmax_follows_the_xmodel_and_says_what_ran(fakes, emulation, tmp_path):
    from superpoint_dpu.runtime.dpu import DpuBackend

    _, vart = fakes
    _dpu_runs(vart, emulation)
    x = _x(emulation)
    semi_fp = emulation.outputs["semi"].fix_point
    semi = emulation.run(x)["semi"]
    fixed = DpuBackend(_xmodel(tmp_path, emulation, softmax_fix_point=6))
    assert set(fixed.run(x)) == {"semi", "desc"}  # the backend returns the raw heads only, for every placement
    np.testing.assert_array_equal(fixed.softmax(fixed.run(x)["semi"]), cpu_softmax(semi, semi_fp, 6))
    assert fixed.softmax.fix_point_out == 6
    floating = DpuBackend(_xmodel(tmp_path, emulation, softmax_fix_point=None))
    prob = floating.softmax(floating.run(x)["semi"])
    assert prob.dtype == np.float32 and floating.softmax.fix_point_out is None
    np.testing.assert_allclose(prob.sum(-1), 1.0, atol=1e-5)
    bare = DpuBackend(_xmodel(tmp_path, emulation, softmax=False))
    assert "has no softmax" in bare.notes[-1] and "model-zoo recipe" in bare.notes[-1]
    np.testing.assert_array_equal(bare.softmax(semi), cpu_softmax(semi, semi_fp, 7))
    for sp in (SuperPoint(fixed, softmax="ps-int8"), SuperPoint(floating, softmax="ps-int8")):
        feats = sp.detect(_image())
        assert len(feats) > 50 and feats.softmax == "ps-int8"


def test_wrong_fingerprint_is_refused_before_vart_sees_it(fakes, emulation, tmp_path):
    """VART checks the fingerprint when the first job runs (dpu_runner_base_imp.cpp@v2.5), after a load_model
    that succeeded: on a board the first frame kills the kernel. We refuse before load_model."""
    from superpoint_dpu.runtime.dpu import DpuBackend

    pynq_dpu, vart = fakes
    path = _xmodel(tmp_path, emulation, fingerprint=FP_30)
    with pytest.raises(XModelError, match=r"0x101000056010407.*Vitis AI 3\.0/3\.5.*abort"):
        DpuBackend(path)
    assert pynq_dpu.loaded == [] and vart.created == []
    overlay = pynq_dpu.DpuOverlay(str(tmp_path / "dpu.bit"))
    overlay.load_model(str(path))  # what the check prevents: this succeeds ...
    runner = overlay.runner
    ins = [np.zeros(t.dims, np.int8) for t in runner.get_input_tensors()]
    outs = [np.zeros(t.dims, np.int8) for t in runner.get_output_tensors()]
    with pytest.raises(vart.FakeAbort, match="fingerprint check failure"):  # ... and the first frame aborts
        runner.execute_async(ins, outs)


def test_extra_runners_keep_their_graph_alive(fakes, emulation, tmp_path):
    """A runner keeps a raw pointer to its subgraph (dpu_kernel.cpp@v2.5): the xir.Graph must outlive it."""
    from superpoint_dpu.runtime.dpu import DpuBackend

    _, vart = fakes
    _dpu_runs(vart, emulation)
    dpu = DpuBackend(_xmodel(tmp_path, emulation), threads=2)
    gc.collect()
    x = _x(emulation)
    for _ in range(3):  # the slots come round: both runners run
        np.testing.assert_array_equal(dpu.run(x)["semi"], emulation.run(x)["semi"])
    assert sorted(r.calls for r in vart.created) == [1, 2]


def test_a_second_model_on_the_same_overlay_leaves_the_first_running(fakes, emulation, tmp_path):
    """load_model replaces overlay.graph; the first backend holds its own Graph, so its runners stay valid."""
    from superpoint_dpu.runtime.dpu import DpuBackend

    pynq_dpu, vart = fakes
    _dpu_runs(vart, emulation)
    overlay = pynq_dpu.DpuOverlay(str(tmp_path / "dpu.bit"))
    first = DpuBackend(_xmodel(tmp_path, emulation), overlay=overlay)
    other = tmp_path / "other"
    other.mkdir()
    second = DpuBackend(_xmodel(other, emulation), overlay=overlay)
    gc.collect()
    x = _x(emulation)
    np.testing.assert_array_equal(first.run(x)["desc"], second.run(x)["desc"])


def test_a_tensor_without_fix_point_is_an_error_not_an_abort(fakes, emulation, tmp_path, monkeypatch):
    """get_attr of a missing key is a fatal abort (tensor_imp.cpp@v2.5): the backend asks has_attr first."""
    from superpoint_dpu.runtime.dpu import DpuBackend

    _, vart = fakes
    original = vart.Runner.get_output_tensors

    def without_fix_point(self):
        tensors = original(self)
        tensors[0]._attrs.pop("fix_point", None)
        return tensors

    monkeypatch.setattr(vart.Runner, "get_output_tensors", without_fix_point)
    with pytest.raises(BackendError, match="no fix_point attribute"):
        DpuBackend(_xmodel(tmp_path, emulation))


def test_one_runner_is_never_entered_twice(fakes, emulation, tmp_path):
    """Two execute_async on one runner abort (dpu_runner_ddr.cpp@v2.5 CHECK(my_input_.empty())); jobs are (1, 0)."""
    from superpoint_dpu.runtime.dpu import DpuBackend

    pynq_dpu, vart = fakes
    overlay = pynq_dpu.DpuOverlay(str(tmp_path / "dpu.bit"))
    overlay.load_model(str(_xmodel(tmp_path, emulation)))
    runner = overlay.runner
    ins = [np.zeros(t.dims, np.int8) for t in runner.get_input_tensors()]
    outs = [np.zeros(t.dims, np.int8) for t in runner.get_output_tensors()]
    assert runner.execute_async(ins, outs) == (1, 0) == runner.execute_async(ins, outs)
    runner._busy.acquire()  # a job in flight
    with pytest.raises(vart.FakeAbort, match="my_input_.empty"):
        runner.execute_async(ins, outs)
    runner._busy.release()
    dpu = DpuBackend(_xmodel(tmp_path, emulation), overlay=overlay)
    x = _x(emulation)
    errors = []

    def work():
        try:
            dpu.run(x)
        except BaseException as exc:  # a FakeAbort would be a dead process on the board
            errors.append(exc)

    threads = [threading.Thread(target=work) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []


def test_a_custom_bitstream_runs_with_its_own_xclbin(fakes, emulation, tmp_path, monkeypatch):
    """pynq_dpu copies my_dpu.xclbin to /usr/lib/my_dpu.xclbin, but /etc/vart.conf always names
    /usr/lib/dpu.xclbin (dpu.py@v2.5.0): the backend puts the custom one there before load_model."""
    from superpoint_dpu.runtime.dpu import DpuBackend

    pynq_dpu, vart = fakes
    _dpu_runs(vart, emulation)
    custom = tmp_path / "custom"
    custom.mkdir()
    (custom / "my_dpu.bit").write_bytes(b"custom bitstream")
    (custom / "my_dpu.xclbin").write_bytes(b"custom xclbin")
    Path(pynq_dpu.XCL_DST_PATH, "dpu.xclbin").write_bytes(b"the xclbin of the last dpu.bit")
    monkeypatch.setenv("SUPERPOINT_DPU_BITSTREAM", str(custom / "my_dpu.bit"))
    dpu = DpuBackend(_xmodel(tmp_path, emulation))
    x = _x(emulation)
    np.testing.assert_array_equal(dpu.run(x)["semi"], emulation.run(x)["semi"])
    assert Path(pynq_dpu.XCL_DST_PATH, "dpu.xclbin").read_bytes() == b"custom xclbin"
    assert any("my_dpu.xclbin" in note and "/etc/vart.conf" in note for note in dpu.notes)


def test_the_fake_overlay_follows_dpu_py(fakes, tmp_path, monkeypatch):
    pynq_dpu, _ = fakes
    with pytest.raises(FileNotFoundError, match="Cannot find"):
        pynq_dpu.DpuOverlay(str(tmp_path / "missing.bit"))
    (tmp_path / "my_kit.bit").write_bytes(b"")
    (tmp_path / "my_kit.xclbin").write_bytes(b"")
    with pytest.raises(ValueError, match="my_k.xclbin does not exist"):  # rstrip(".bit") strips characters
        pynq_dpu.DpuOverlay(str(tmp_path / "my_kit.bit"))
    overlay = pynq_dpu.DpuOverlay(str(tmp_path / "dpu.bit"))
    with pytest.raises(ValueError, match="does not exist"):
        overlay.load_model("nowhere.xmodel")
    (tmp_path / "model.onnx").write_bytes(b"")
    with pytest.raises(RuntimeError, match="only xmodel"):
        overlay.load_model(str(tmp_path / "model.onnx"))
    assert Path(pynq_dpu.VART_CONF).read_text() == "firmware: " + str(Path(pynq_dpu.XCL_DST_PATH) / "dpu.xclbin")


def test_several_dpu_subgraphs_and_other_models_are_refused(fakes, tmp_path):
    from superpoint_dpu.runtime.dpu import DpuBackend

    pynq_dpu, _ = fakes
    with pytest.raises(XModelError, match="DPU subgraphs.*exactly one"):
        DpuBackend(DATA / "xmodels" / "pointpillars_custom_op_vai30_kv260.xmodel")
    with pytest.raises(XModelError, match="quantised, not compiled"):
        DpuBackend(DATA / "xmodels" / "VoxelNet_int_vai30.xmodel")
    with pytest.raises(XModelError, match="65 channels"):
        DpuBackend(write_superpoint_xmodel(tmp_path / "odd.xmodel", h=H, w=W, heads=(64, 256)))
    onnx_like = tmp_path / "model.onnx"
    onnx_like.write_bytes(b"\x08\x07")
    with pytest.raises(XModelError, match="does not end in .xmodel"):
        DpuBackend(onnx_like)
    assert pynq_dpu.loaded == []


def test_buffers_are_int8_exact_and_reused_and_inputs_are_checked(fakes, emulation, tmp_path):
    from superpoint_dpu.runtime.dpu import DpuBackend

    _, vart = fakes
    dpu = DpuBackend(_xmodel(tmp_path, emulation))
    x = _x(emulation)
    first = dpu.run(x)
    second = dpu.run(x)
    np.testing.assert_array_equal(first["semi"], second["semi"])
    assert first["semi"] is not second["semi"]  # copies: the runner's buffers are reused
    assert first["semi"].shape == (1, H // 8, W // 8, 65) and first["desc"].shape == (1, H // 8, W // 8, 256)
    assert vart.created[0].calls == 2 and set(vart.dtypes_seen) == {"int8"}
    with pytest.raises(BackendError, match="int8 NHWC"):
        dpu.run(x.astype(np.float32))
    with pytest.raises(BackendError, match=f"takes {H}x{W}"):
        dpu.run(np.zeros((1, H + 8, W, 1), np.int8))


def test_float32_buffers_would_truncate_and_overflow(fakes, emulation, tmp_path):
    """Why the backend quantises on the host: VART's float32 path maps pixel 1.0 at fix point 7 to -128."""
    pynq_dpu, vart = fakes
    seen = []
    vart.network = lambda x: (
        seen.append(x.copy())
        or {
            "head0_download": np.zeros((1, H // 8, W // 8, 256), np.int8),
            "head1_download": np.zeros((1, H // 8, W // 8, 65), np.int8),
        }
    )
    overlay = pynq_dpu.DpuOverlay(str(tmp_path / "dpu.bit"))
    overlay.load_model(str(write_superpoint_xmodel(tmp_path / "s.xmodel", h=H, w=W, swap=True, input_fix_point=7)))
    runner = overlay.runner
    outs = [np.zeros(t.dims, np.float32) for t in runner.get_output_tensors()]
    runner.wait(runner.execute_async([np.ones((1, H, W, 1), np.float32)], outs))
    assert int(seen[0].min()) == -128
    runner.execute_async([np.ones((1, H, W, 1), np.int16)], outs)  # int16 is XINT too (runner_py_module.cpp@v2.5)
    with pytest.raises(vart.FakeAbort, match="unsupported data type"):
        runner.execute_async([np.ones((1, H, W, 1), np.float64)], outs)


def test_one_runner_per_thread(fakes, emulation, tmp_path):
    from superpoint_dpu.runtime.dpu import DpuBackend

    _, vart = fakes
    _dpu_runs(vart, emulation)
    dpu = DpuBackend(_xmodel(tmp_path, emulation), threads=3)
    assert len(vart.created) == 3
    images = [_x(emulation, n) for n in ("1.png", "2.png")] * 3
    results = [None] * len(images)

    def work(i):
        results[i] = dpu.run(images[i])

    threads = [threading.Thread(target=work, args=(i,)) for i in range(len(images))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for x, out in zip(images, results):
        np.testing.assert_array_equal(out["semi"], emulation.run(x)["semi"])
    assert sum(r.calls for r in vart.created) == len(images)
    with pytest.raises(BackendError, match="threads must be a positive integer"):
        DpuBackend(_xmodel(tmp_path, emulation), threads=0)


def test_without_pynq_dpu_the_error_says_what_to_do(monkeypatch, emulation, tmp_path):
    from superpoint_dpu.runtime.dpu import DpuBackend

    monkeypatch.setenv("SUPERPOINT_DPU_BOARD", "kv260")
    monkeypatch.setitem(sys.modules, "pynq_dpu", None)
    with pytest.raises(MissingDependencyError, match="pynq-dpu==2.5 --no-build-isolation"):
        DpuBackend(_xmodel(tmp_path, emulation))


def test_dpu_backend_by_name(fakes, emulation, tmp_path):
    from superpoint_dpu.runtime.backends import make_backend

    _, vart = fakes
    _dpu_runs(vart, emulation)
    backend = make_backend("dpu", model=_xmodel(tmp_path, emulation))
    assert backend.name == "dpu" and backend.softmax is not None and set(backend.outputs) == {"semi", "desc"}
    with pytest.raises(BackendError, match="needs --model"):
        make_backend("dpu")


def test_choose_backend_takes_the_dpu_on_a_board_and_the_emulation_elsewhere(
    fakes, emulation, tmp_path, monkeypatch, int8_model
):
    from superpoint_dpu.runtime.choose import choose_backend

    monkeypatch.setenv("FAKE_VART_INT8_MODEL", str(int8_model.model))
    on_board = choose_backend(xmodel=_xmodel(tmp_path, emulation))
    assert on_board.kind == "dpu" and "DPU on the kv260" in on_board.reason
    ref = SuperPoint(emulation).detect(_image())
    got = SuperPoint(on_board.backend).detect(_image())
    np.testing.assert_array_equal(got.keypoints, ref.keypoints)
    with pytest.raises(XModelError, match="fingerprint"):
        choose_backend(xmodel=_xmodel(tmp_path, emulation, fingerprint=FP_30))
    with pytest.raises(Exception, match="does not exist"):
        choose_backend(xmodel=tmp_path / "missing.xmodel")
    monkeypatch.setitem(sys.modules, "pynq_dpu", None)
    monkeypatch.setattr("importlib.util.find_spec", lambda name: None)
    off_board = choose_backend(int8_model=int8_model.model)
    assert off_board.kind == "int8" and "pynq_dpu is not installed" in off_board.reason
