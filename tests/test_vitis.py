"""The Vitis AI docker path (quantize/vitis.py) against a fake vai_q_pytorch that enforces the documented call order."""
import json
import math
import os
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest
import torch

from superpoint_dpu.quantize import vitis
from superpoint_dpu.quantize.calibration import list_images
from superpoint_dpu.runtime.errors import ModelError

ROOT = Path(__file__).resolve().parents[1]
FAKES = ROOT / "tests" / "fakes"
TUM_DIR = ROOT / "tests" / "data" / "tum_fr2_desk"
VOXELNET = ROOT / "tests" / "data" / "xmodels" / "VoxelNet_int_vai30.xmodel"
SIZE = (32, 40)
N_IMAGES = len(list_images(TUM_DIR))
KV260_VAI25 = "0x101000016010407"
CPU = torch.device("cpu")


@pytest.fixture(autouse=True)
def one_thread():
    """One torch thread: these tests run tiny models on a shared machine, where more threads only wait."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _drop_nndct_modules():
    for name in [n for n in sys.modules if n == "pytorch_nndct" or n.startswith("pytorch_nndct.")]:
        del sys.modules[name]


@pytest.fixture
def nndct(monkeypatch):
    """The fake pytorch_nndct (tests/fakes), importable for this test only, with an empty call record."""
    monkeypatch.syspath_prepend(str(FAKES))
    _drop_nndct_modules()
    import pytorch_nndct

    pytorch_nndct.reset()
    yield pytorch_nndct
    _drop_nndct_modules()


def _calls(nndct):
    """The recorded calls without the forward passes."""
    return [name for name in nndct.names() if not name.endswith(".forward")]


def _forwards(nndct, label):
    return [d for name, d in nndct.CALLS if name == label + ".forward"]


def _probe():
    from superpoint_dpu.runtime.io import read_image
    from superpoint_dpu.runtime.preprocess import fit_to_size, preprocess

    return preprocess(fit_to_size(read_image(sorted(TUM_DIR.glob("*.png"))[0]), *SIZE)[0]).image


def test_the_quantiser_sees_the_deployable_form_with_each_module_used_once(nndct, weights_path):
    image = _probe()
    prepared = vitis.prepare(weights_path, probe=image)
    model = prepared.model
    assert type(model).__name__ == "DeployableSuperPoint"
    assert max(prepared.max_relative_difference.values()) < 1e-5
    x = torch.from_numpy(image)[None, None]
    nndct.QatProcessor(model, (x,), bitwidth=8, device=CPU).trainable_model()
    from superpoint_dpu.models.superpoint import MagicLeapSuperPoint

    with pytest.raises(ValueError, match="called multiple times"):  # MagicLeap's layout calls one ReLU and one max-pool module 10x
        nndct.QatProcessor(MagicLeapSuperPoint().eval(), (x,), bitwidth=8, device=CPU).trainable_model()


def test_ptq_runs_calib_then_test_and_checks_the_written_xmodel(nndct, tmp_path, weights_path):
    report = vitis.run("ptq", [TUM_DIR], *SIZE, tmp_path, weights=weights_path, progress=False)
    assert _calls(nndct) == ["Inspector", "inspect", "torch_quantizer", "export_quant_config", "torch_quantizer",
                             "export_xmodel"]
    quantizers = [d for name, d in nndct.CALLS if name == "torch_quantizer"]
    assert [q["quant_mode"] for q in quantizers] == ["calib", "test"]
    for q in quantizers:
        assert (q["module"], q["target"], q["device"], q["bitwidth"], q["batch"]) == (
            "DeployableSuperPoint", KV260_VAI25, "cpu", 8, 1)
        assert q["output_dir"] == str(tmp_path)
    assert nndct.CALLS[0][1]["target"] == KV260_VAI25
    forwards = _forwards(nndct, "quant_model")
    assert [f["batch"] for f in forwards] == [1] * (N_IMAGES + 1)  # the calibration images, then the test pass
    assert report.steps == ["inspect", "calib", "test"] and len(report.calibration_images) == N_IMAGES
    xmodel = tmp_path / "DeployableSuperPoint_int.xmodel"
    assert report.xmodel == str(xmodel) and xmodel.read_bytes() == VOXELNET.read_bytes()
    summary = report.xmodel_summary
    assert (summary["graph"], summary["fix_ops"]) == ("VoxelNet", 70)
    assert summary["inputs"][0]["shape"] == [1, 12000, 100, 4] and summary["inputs"][0]["fix_point"] == 6
    assert sorted(t["fix_point"] for t in summary["outputs"]) == [3, 4, 6]
    command = report.compile_command
    assert command[:2] == ["vai_c_xir", "-x"] and command[command.index("-a") + 1].endswith("kv260_vai2.5.json")
    assert command[command.index("-o") + 1] == str(tmp_path / "compiled")
    saved = json.loads((tmp_path / vitis.REPORT).read_text())
    assert saved["xmodel"] == report.xmodel and saved["target"] == KV260_VAI25
    assert saved["weights"]["sha256"] == report.weights["sha256"]
    text = vitis.format_report(report)
    assert "70 fix ops" in text and "vai_c_xir -x" in text


def test_fast_finetune_and_the_two_steps_in_separate_runs(nndct, tmp_path, weights_path):
    args = ("ptq", [TUM_DIR], SIZE[0], SIZE[1], tmp_path)
    with pytest.raises(vitis.VitisQuantizeError, match="calib step first"):
        vitis.run(*args, weights=weights_path, step="test", progress=False)
    assert "torch_quantizer" not in nndct.names()
    first = vitis.run(*args, weights=weights_path, step="calib", fast_finetune=True, inspect=False, progress=False)
    assert _calls(nndct) == ["torch_quantizer", "fast_finetune", "export_quant_config"]
    assert len(_forwards(nndct, "quant_model")) == 3 * N_IMAGES  # two finetune sweeps, then calibration
    assert first.xmodel is None and (tmp_path / vitis.QUANT_INFO).is_file()
    assert "run the test step next" in vitis.format_report(first)
    nndct.reset()
    second = vitis.run(*args, weights=weights_path, step="test", fast_finetune=True, progress=False)
    assert _calls(nndct) == ["torch_quantizer", "load_ft_param", "export_xmodel"]
    assert second.steps == ["test"] and Path(second.xmodel).is_file()


def test_qat_runs_the_qat_processor_flow(nndct, tmp_path, weights_path):
    report = vitis.run("qat", [TUM_DIR], *SIZE, tmp_path, weights=weights_path, epochs=2, inspect=False,
                       progress=False)
    assert _calls(nndct) == ["QatProcessor", "trainable_model", "to_deployable", "deployable_model", "export_xmodel"]
    training = _forwards(nndct, "trainable_model")
    assert len(training) == 2 * N_IMAGES and all(f["training"] for f in training)
    assert dict(nndct.CALLS)["deployable_model"]["used_for_xmodel"] is True
    assert [f["batch"] for f in _forwards(nndct, "deployable_model")] == [1]
    assert len(report.qat_losses) == 2 and all(math.isfinite(v) and v >= 0 for v in report.qat_losses)
    assert report.xmodel_summary["fix_ops"] == 70
    with pytest.raises(vitis.ConfigError, match="step"):
        vitis.run("qat", [TUM_DIR], *SIZE, tmp_path, weights=weights_path, step="calib", progress=False)


def test_distillation_pulls_a_perturbed_student_back_to_the_teacher(weights_path):
    import copy

    from superpoint_dpu.quantize.calibration import load_calibration_set

    teacher = vitis.prepare(weights_path).model
    student = copy.deepcopy(teacher)
    torch.manual_seed(0)
    with torch.no_grad():
        for p in student.parameters():
            p.mul_(1 + 0.05 * torch.randn_like(p))
    images = load_calibration_set([TUM_DIR], *SIZE, progress=False).images
    losses = vitis.distill(student, teacher, images, epochs=4, lr=1e-3, progress=False)
    assert len(losses) == 4 and losses[-1] < 0.7 * losses[0]
    with pytest.raises(vitis.ConfigError, match="epochs"):
        vitis.distill(student, teacher, images, epochs=0)


def test_the_fake_refuses_a_wrong_call_order(nndct, tmp_path):
    from pytorch_nndct.apis import Inspector, torch_quantizer

    model = torch.nn.Sequential(torch.nn.Conv2d(1, 4, 3, padding=1), torch.nn.ReLU())
    x = torch.rand(1, 1, 16, 16)
    out = str(tmp_path)
    with pytest.raises(RuntimeError, match="does not exist"):
        torch_quantizer("test", model, (x,), output_dir=out, device=CPU)
    if not torch.cuda.is_available():
        with pytest.raises(RuntimeError, match="CUDA"):
            torch_quantizer("calib", model, (x,), output_dir=out)
    with pytest.raises(ValueError, match="target"):
        Inspector("kv260")
    calib = torch_quantizer("calib", model, (x,), output_dir=out, device=CPU)
    with pytest.raises(RuntimeError, match="FORWARD"):
        calib.export_quant_config()
    calib.quant_model(x)
    with pytest.raises(RuntimeError, match="'test' only"):
        calib.export_xmodel(out)
    with pytest.raises(RuntimeError, match="before the calibration"):
        calib.fast_finetune(lambda: None, ())
    calib.export_quant_config()
    test = torch_quantizer("test", model, (x,), output_dir=out, device=CPU)
    with pytest.raises(RuntimeError, match="batch size 1"):
        test.export_xmodel(out)
    test.quant_model(torch.rand(2, 1, 16, 16))
    with pytest.raises(RuntimeError, match="batch size 1"):
        test.export_xmodel(out)
    with pytest.raises(RuntimeError, match="fast_finetune"):
        test.load_ft_param()
    test.quant_model(x)
    test.export_xmodel(out)
    assert (tmp_path / "Sequential_int.xmodel").read_bytes() == VOXELNET.read_bytes()
    qat = nndct.QatProcessor(model, (x,), bitwidth=8, device=CPU)
    with pytest.raises(RuntimeError, match="trainable_model"):
        qat.to_deployable(model, out)
    trainable = qat.trainable_model()
    with pytest.raises(RuntimeError, match="untrained"):
        qat.to_deployable(trainable, out)
    trainable.train()(x)
    qat.to_deployable(trainable, out)
    qat.deployable_model(out)(x)
    with pytest.raises(ValueError, match="cpu mode"):
        qat.export_xmodel(out)


def test_outside_the_docker_the_error_says_how_to_get_there(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "pytorch_nndct", None)  # not importable, whatever is installed
    with pytest.raises(vitis.VaiQuantizerNotFoundError, match="xilinx/vitis-ai-cpu:2.5"):
        vitis.run("ptq", [TUM_DIR], *SIZE, tmp_path / "out")
    assert not (tmp_path / "out").exists()
    assert vitis.main(["ptq", "--images", str(TUM_DIR), "--size", "32x40", "--out", str(tmp_path / "out")]) == 2
    assert "vitis.py: error: pytorch_nndct (vai_q_pytorch) cannot be imported" in capsys.readouterr().err
    with pytest.raises(ModelError, match="multiples of 8"):
        vitis.run("ptq", [TUM_DIR], 60, 80, tmp_path / "out")
    with pytest.raises(vitis.ConfigError, match="unknown board"):
        vitis.board_target("ultra96x")
    assert vitis.board_target() == "0x101000016010407"  # lower-case 0x, or the Inspector takes it for a name


_SCRIPT = """
import json, runpy, sys
sys.argv = ["quantize/vitis.py"] + sys.argv[1:]
try:
    runpy.run_path(sys.argv[0], run_name="__main__")
    code = 0
except SystemExit as exc:
    code = exc.code
files = sorted(m.__file__ for n, m in list(sys.modules.items())
               if (n == "superpoint_dpu" or n.startswith("superpoint_dpu.")) and getattr(m, "__file__", None))
print(json.dumps({"code": code, "files": files}))
"""


def test_the_script_runs_from_a_checkout_without_the_package_and_loads_only_py37_code(tmp_path, weights_path):
    """As in the docker: no superpoint-dpu installed (``-S``: no site, so no editable install), only the checkout."""
    path = os.pathsep.join([str(FAKES), sysconfig.get_paths()["purelib"]])
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=path)
    out = tmp_path / "build"
    argv = ["ptq", "--images", str(TUM_DIR), "--size", "32x40", "--out", str(out), "--weights", str(weights_path)]
    proc = subprocess.run([sys.executable, "-S", "-c", _SCRIPT] + argv, cwd=str(ROOT), env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["code"] == 0, proc.stderr[-3000:]
    assert (out / "DeployableSuperPoint_int.xmodel").is_file() and "vai_c_xir -x" in proc.stdout
    files = [Path(f).resolve() for f in result["files"]]
    assert all(ROOT in f.parents for f in files), files
    assert ROOT / "quantize" / "calibration.py" in files and ROOT / "models" / "deployable.py" in files
    vermin = Path(sys.executable).parent / "vermin"
    cmd = [str(vermin), "--target=3.7-", "--violations", "--no-tips", "--eval-annotations",
           str(ROOT / "quantize" / "vitis.py")] + [str(f) for f in files]
    check = subprocess.run(cmd, capture_output=True, text=True)
    assert check.returncode == 0, check.stdout + check.stderr
