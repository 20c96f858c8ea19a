"""DpuBackend on fake pynq_dpu / vart / xir modules (tests/fakes) that behave as docs/VITIS_AI_NOTES.md says."""
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from conftest import BOAT, DATA, INT8_SIZE
from superpoint_dpu.runtime.errors import BackendError, MissingDependencyError, XModelError
from superpoint_dpu.runtime.fixed_point import cpu_softmax
from superpoint_dpu.runtime.io import read_image
from superpoint_dpu.runtime.pipeline import SuperPoint
from superpoint_dpu.runtime.preprocess import fit_to_size, preprocess
from xmodel_factory import FP_30, write_superpoint_xmodel

FAKES = Path(__file__).parent / "fakes"
H, W = INT8_SIZE


@pytest.fixture
def fakes(monkeypatch, tmp_path):
    """The fake board modules on sys.path, a bitstream + .xclbin, board kv260; modules dropped afterwards."""
    monkeypatch.syspath_prepend(str(FAKES))
    for name in ("pynq_dpu", "vart", "xir"):
        monkeypatch.delitem(sys.modules, name, raising=False)
    for name in ("dpu.bit", "dpu.xclbin"):
        (tmp_path / name).write_bytes(b"")
    monkeypatch.setenv("SUPERPOINT_DPU_BITSTREAM", str(tmp_path / "dpu.bit"))
    monkeypatch.setenv("SUPERPOINT_DPU_BOARD", "kv260")
    import pynq_dpu
    import vart

    vart.created.clear()
    vart.dtypes_seen.clear()
    pynq_dpu.loaded.clear()
    yield pynq_dpu, vart
    for name in ("pynq_dpu", "vart", "xir"):
        sys.modules.pop(name, None)


@pytest.fixture
def emulation(int8_model):
    from superpoint_dpu.runtime.emulation import EmulationBackend

    return EmulationBackend(int8_model.model, softmax_in_model=True)


def _xmodel(tmp_path, emu, **options):
    """A compiled-xmodel look-alike with the emulation model's fix points; desc sorts before semi by name."""
    fix_points = {65: emu.outputs["semi"].fix_point, 256: emu.outputs["desc"].fix_point}
    options.setdefault("softmax_fix_point", 7)
    return write_superpoint_xmodel(tmp_path / "superpoint.xmodel", h=H, w=W, swap=True, fix_points=fix_points,
                                   input_fix_point=emu.input.fix_point, **options)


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
    dpu = DpuBackend(_xmodel(tmp_path, emulation), softmax_in_model=True)
    assert (dpu.input.shape, dpu.input.dtype, dpu.input.fix_point) == \
        (emulation.input.shape, emulation.input.dtype, emulation.input.fix_point)
    for role in ("semi", "desc"):
        assert (dpu.outputs[role].shape, dpu.outputs[role].fix_point) == \
            (emulation.outputs[role].shape, emulation.outputs[role].fix_point)
    placements = ("ps", "ps-sparse", "dpu")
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
    fixed = DpuBackend(_xmodel(tmp_path, emulation, softmax_fix_point=6), softmax_in_model=True)
    np.testing.assert_array_equal(fixed.run(x)["prob"], cpu_softmax(emulation.run(x)["semi"], semi_fp, 6))
    assert fixed.outputs["prob"].fix_point == 6
    floating = DpuBackend(_xmodel(tmp_path, emulation, softmax_fix_point=None), softmax_in_model=True)
    prob = floating.run(x)["prob"]
    assert prob.dtype == np.float32 and floating.outputs["prob"].fix_point is None
    np.testing.assert_allclose(prob.sum(-1), 1.0, atol=1e-5)
    bare = DpuBackend(_xmodel(tmp_path, emulation, softmax=False), softmax_in_model=True)
    assert "has no softmax" in bare.notes[-1] and "model-zoo recipe" in bare.notes[-1]
    np.testing.assert_array_equal(bare.run(x)["prob"], cpu_softmax(emulation.run(x)["semi"], semi_fp, 7))
    plain = DpuBackend(_xmodel(tmp_path, emulation))
    assert "prob" not in plain.run(x)


def test_wrong_fingerprint_is_refused_before_vart_sees_it(fakes, emulation, tmp_path):
    from superpoint_dpu.runtime.dpu import DpuBackend

    pynq_dpu, vart = fakes
    path = _xmodel(tmp_path, emulation, fingerprint=FP_30)
    with pytest.raises(XModelError, match=r"0x101000056010407.*Vitis AI 3\.0/3\.5.*abort"):
        DpuBackend(path)
    assert pynq_dpu.loaded == [] and vart.created == []
    with pytest.raises(vart.FakeAbort, match="CHECK fingerprint fail"):  # what the check prevents
        pynq_dpu.DpuOverlay(str(tmp_path / "dpu.bit")).load_model(str(path))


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
    vart.network = lambda x: seen.append(x.copy()) or {"head0_download": np.zeros((1, H // 8, W // 8, 256), np.int8),
                                                       "head1_download": np.zeros((1, H // 8, W // 8, 65), np.int8)}
    overlay = pynq_dpu.DpuOverlay(str(tmp_path / "dpu.bit"))
    overlay.load_model(str(write_superpoint_xmodel(tmp_path / "s.xmodel", h=H, w=W, swap=True, input_fix_point=7)))
    runner = overlay.runner
    outs = [np.zeros(t.dims, np.float32) for t in runner.get_output_tensors()]
    runner.wait(runner.execute_async([np.ones((1, H, W, 1), np.float32)], outs))
    assert int(seen[0].min()) == -128
    with pytest.raises(vart.FakeAbort, match="dtype"):
        runner.execute_async([np.ones((1, H, W, 1), np.int16)], outs)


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
    backend = make_backend("dpu", model=_xmodel(tmp_path, emulation), softmax_in_model=True)
    assert backend.name == "dpu" and "prob" in backend.outputs
    with pytest.raises(BackendError, match="needs --model"):
        make_backend("dpu")


def test_choose_backend_takes_the_dpu_on_a_board_and_the_emulation_elsewhere(fakes, emulation, tmp_path,
                                                                            monkeypatch, int8_model):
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
