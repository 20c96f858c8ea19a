"""The Vitis AI docker path (quantize/vitis.py) against a fake vai_q_pytorch that enforces the documented call order."""

import json
import math
import os
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

pytest.importorskip("torch", reason="needs the host or dev extras")
import torch

from superpoint_dpu.core.errors import ModelError
from superpoint_dpu.quantize import vitis
from superpoint_dpu.quantize.calibration import list_images

ROOT = Path(__file__).resolve().parents[1]
FAKES = ROOT / "tests" / "fakes"
TUM_DIR = ROOT / "data" / "tum_fr2_desk"
VOXELNET = ROOT / "data" / "xmodels" / "VoxelNet_int_vai30.xmodel"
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
    from superpoint_dpu.core.io import read_image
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

    with pytest.raises(
        ValueError, match="called multiple times"
    ):  # MagicLeap's layout calls one ReLU and one max-pool module 10x
        nndct.QatProcessor(MagicLeapSuperPoint().eval(), (x,), bitwidth=8, device=CPU).trainable_model()


def test_ptq_runs_on_the_2_5_api_calib_then_test_and_checks_the_written_xmodel(nndct, tmp_path, weights_path):
    """torch_quantizer@v2.5 has no ``target``: passing one is a TypeError in the 2.5 docker."""
    report = vitis.run("ptq", [TUM_DIR], *SIZE, tmp_path, weights=weights_path, progress=False)
    assert _calls(nndct) == [
        "Inspector",
        "inspect",
        "torch_quantizer",
        "export_quant_config",
        "torch_quantizer",
        "export_xmodel",
    ]
    quantizers = [d for name, d in nndct.CALLS if name == "torch_quantizer"]
    assert [q["quant_mode"] for q in quantizers] == ["calib", "test"]
    for q in quantizers:
        assert (q["module"], q["device"], q["bitwidth"], q["batch"]) == ("DeployableSuperPoint", "cpu", 8, 1)
        assert q["output_dir"] == str(tmp_path)
    assert nndct.CALLS[0][1]["target"] == KV260_VAI25
    forwards = _forwards(nndct, "quant_model")
    assert [f["batch"] for f in forwards] == [1] * (N_IMAGES + 1)  # the calibration images, then the test pass
    assert report.steps == ["inspect", "calib", "test"] and len(report.calibration_images) == N_IMAGES
    assert report.quantizer_api == "2.5 (torch_quantizer without target; the Inspector takes the fingerprint)"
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


def test_the_3x_api_gets_the_target_and_an_unknown_api_is_refused(nndct, tmp_path, weights_path, monkeypatch):
    """3.0 added ``target`` to torch_quantizer: it is passed there; an API that is neither is refused clearly."""
    import pytorch_nndct.apis as apis

    class Quantizer30(apis.torch_quantizer):
        def __init__(
            self,
            quant_mode,
            module,
            input_args=None,
            state_dict_file=None,
            output_dir="quantize_result",
            bitwidth=None,
            mix_bit=False,
            device=torch.device("cuda"),
            lstm=False,
            app_deploy="CV",
            qat_proc=False,
            custom_quant_ops=None,
            quant_config_file=None,
            target=None,
        ):
            nndct.record("target", target=target)
            super().__init__(quant_mode, module, input_args, state_dict_file, output_dir, bitwidth, mix_bit, device)

    monkeypatch.setattr(apis, "torch_quantizer", Quantizer30)
    report = vitis.run("ptq", [TUM_DIR], *SIZE, tmp_path, weights=weights_path, inspect=False, progress=False)
    assert [d["target"] for name, d in nndct.CALLS if name == "target"] == [KV260_VAI25] * 2
    assert report.quantizer_api.startswith("3.x") and Path(report.xmodel).is_file()

    class Unknown(apis.torch_quantizer):
        def __init__(self, quant_mode, module, input_args=None, output_dir="quantize_result", device=None):
            super().__init__(quant_mode, module, input_args, output_dir=output_dir, device=device)

    monkeypatch.setattr(apis, "torch_quantizer", Unknown)
    with pytest.raises(vitis.VitisQuantizeError, match="this pytorch_nndct's torch_quantizer takes"):
        vitis.run("ptq", [TUM_DIR], *SIZE, tmp_path / "u", weights=weights_path, inspect=False, progress=False)


def test_the_inspector_report_is_named_after_the_dpu(nndct, tmp_path, weights_path):
    """hardware/inspector.py@v2.5 writes inspect_<DPU name>.txt, even when it was given the fingerprint."""
    report = vitis.run("ptq", [TUM_DIR], *SIZE, tmp_path, weights=weights_path, step="inspect", progress=False)
    assert report.inspect_report == str(tmp_path / "inspect" / "inspect_DPUCZDX8G_ISA1_B4096.txt")
    assert Path(report.inspect_report).is_file() and report.steps == ["inspect"]
    assert "Inspector report: " + report.inspect_report in vitis.format_report(report)


def test_cuda_without_cuda_falls_back_to_the_cpu_as_vai_q_pytorch_does(nndct, tmp_path, weights_path, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    report = vitis.run(
        "ptq", [TUM_DIR], *SIZE, tmp_path, weights=weights_path, device="cuda", inspect=False, progress=False
    )
    assert report.device == "cpu" and "CUDA is not available" in report.notes[0]
    assert {d["device"] for name, d in nndct.CALLS if name == "torch_quantizer"} == {"cpu"}


def test_fast_finetune_and_the_two_steps_in_separate_runs(nndct, tmp_path, weights_path):
    args = ("ptq", [TUM_DIR], SIZE[0], SIZE[1], tmp_path)
    with pytest.raises(vitis.VitisQuantizeError, match="calib step first"):
        vitis.run(*args, weights=weights_path, step="test", progress=False)
    assert "torch_quantizer" not in nndct.names()
    first = vitis.run(*args, weights=weights_path, step="calib", fast_finetune=True, progress=False)
    assert _calls(nndct) == ["torch_quantizer", "fast_finetune", "export_quant_config"]
    assert len(_forwards(nndct, "quant_model")) == 3 * N_IMAGES  # two finetune sweeps, then calibration
    assert first.xmodel is None and (tmp_path / vitis.QUANT_INFO).is_file() and (tmp_path / "param.pth").is_file()
    assert "run the test step next" in vitis.format_report(first)
    nndct.reset()
    second = vitis.run(*args, weights=weights_path, step="test", fast_finetune=True, progress=False)
    assert _calls(nndct) == ["torch_quantizer", "load_ft_param", "export_xmodel"]
    assert second.steps == ["calib", "test"] and Path(second.xmodel).is_file()


@pytest.mark.parametrize("broken", ["no param.pth", "fast_finetuned absent", "fast_finetuned false"])
def test_a_test_pass_that_would_exit_2_in_load_ft_param_is_refused_first(nndct, tmp_path, weights_path, broken):
    """load_param@v2.5 calls exit(2) (a SystemExit) or raises KeyError; we refuse before and say what to run."""
    args = ("ptq", [TUM_DIR], SIZE[0], SIZE[1], tmp_path)
    vitis.run(*args, weights=weights_path, step="calib", fast_finetune=True, inspect=False, progress=False)
    info = json.loads((tmp_path / vitis.QUANT_INFO).read_text())
    if broken == "no param.pth":
        (tmp_path / "param.pth").unlink()
    else:
        if broken == "fast_finetuned absent":
            del info["fast_finetuned"]
        else:
            info["fast_finetuned"] = False
        (tmp_path / vitis.QUANT_INFO).write_text(json.dumps(info))
    nndct.reset()
    with pytest.raises(vitis.VitisQuantizeError, match="--fast-finetune"):
        vitis.run(*args, weights=weights_path, step="test", fast_finetune=True, progress=False)
    assert "load_ft_param" not in nndct.names()


def test_an_exit_inside_vai_q_pytorch_becomes_our_error(nndct, tmp_path, weights_path, monkeypatch):
    import pytorch_nndct.apis as apis

    def exits(self):
        raise SystemExit(2)

    monkeypatch.setattr(apis.torch_quantizer, "export_quant_config", exits)
    with pytest.raises(vitis.VitisQuantizeError, match="exit code 2"):
        vitis.run("ptq", [TUM_DIR], *SIZE, tmp_path, weights=weights_path, step="calib", inspect=False, progress=False)


def test_qat_runs_the_qat_processor_flow_with_a_bare_tensor(nndct, tmp_path, weights_path, monkeypatch):
    """deployable_model(dir, used_for_xmodel=True)@v2.5 calls self._inputs.to(cpu): the inputs are one tensor."""
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "out"
    report = vitis.run("qat", [TUM_DIR], *SIZE, out, weights=weights_path, epochs=2, inspect=False, progress=False)
    assert _calls(nndct) == [
        "QatProcessor",
        "trainable_model",
        "to_deployable",
        "QatProcessor",
        "deployable_model",
        "export_xmodel",
    ]
    training = _forwards(nndct, "trainable_model")
    assert len(training) == 2 * N_IMAGES and all(f["training"] for f in training)
    assert dict(nndct.CALLS)["deployable_model"]["used_for_xmodel"] is True
    assert [f["batch"] for f in _forwards(nndct, "deployable_model")] == [1]
    assert report.steps == ["train", "deploy"] and (out / "deployable.pth").is_file()
    assert len(report.qat_losses) == 2 and all(math.isfinite(v) and v >= 0 for v in report.qat_losses)
    assert report.xmodel_summary["fix_ops"] == 70
    assert (tmp_path / ".qat").is_dir()  # the QatProcessor's scratch folder, in the working directory
    with pytest.raises(vitis.ConfigError, match="step"):
        vitis.run("qat", [TUM_DIR], *SIZE, out, weights=weights_path, step="calib", progress=False)
    with pytest.raises(vitis.VitisQuantizeError, match="train step first"):
        vitis.run("qat", [TUM_DIR], *SIZE, tmp_path / "fresh", weights=weights_path, step="deploy", progress=False)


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


def test_the_fake_behaves_as_the_2_5_source(nndct, tmp_path, capsys):
    """The fake's own rules, each from the file@v2.5 its docstring names."""
    import inspect as pyinspect

    from pytorch_nndct.apis import (
        INSPECT_PARAMETERS,
        QAT_PROCESSOR_PARAMETERS,
        TORCH_QUANTIZER_PARAMETERS,
        Inspector,
        torch_quantizer,
    )

    assert tuple(pyinspect.signature(torch_quantizer).parameters) == TORCH_QUANTIZER_PARAMETERS
    assert tuple(pyinspect.signature(Inspector.inspect).parameters)[1:] == INSPECT_PARAMETERS
    qat = pyinspect.signature(nndct.QatProcessor).parameters
    assert tuple(qat) == QAT_PROCESSOR_PARAMETERS and qat["bitwidth"].default is pyinspect.Parameter.empty
    model = torch.nn.Sequential(torch.nn.Conv2d(1, 4, 3, padding=1), torch.nn.ReLU())
    x = torch.rand(1, 1, 16, 16)
    out = str(tmp_path)
    with pytest.raises(TypeError, match="target"):
        torch_quantizer("calib", model, (x,), output_dir=out, device=CPU, target=KV260_VAI25)
    with pytest.raises(TypeError, match="input_args"):
        torch_quantizer("calib", model, {"x": x}, output_dir=out, device=CPU)
    with pytest.raises(SystemExit) as exited:
        torch_quantizer("test", model, (x,), output_dir=out, device=CPU)
    assert exited.value.code == 2
    if not torch.cuda.is_available():
        fallback = torch_quantizer("calib", model, (x,), output_dir=out)
        assert fallback.processor.device == CPU and "change device to CPU" in capsys.readouterr().err
    calib = torch_quantizer("calib", model, (x,), output_dir=out, device=CPU)
    calib.export_xmodel(out)  # calib mode: writes nothing, raises nothing
    assert not (tmp_path / "Sequential_int.xmodel").exists()
    calib.quant_model(x)
    calib.export_quant_config()
    test = torch_quantizer("test", model, (x,), output_dir=out, device=CPU)
    test.export_xmodel(out)  # no forward yet: logged, nothing written
    assert not (tmp_path / "Sequential_int.xmodel").exists()
    with pytest.raises(SystemExit):
        test.load_ft_param()
    test.quant_model(x)
    test.export_xmodel(out)
    assert (tmp_path / "Sequential_int.xmodel").read_bytes() == VOXELNET.read_bytes()
    inspector = Inspector(KV260_VAI25)
    inspector.inspect(model, (x,), device=CPU, output_dir=str(tmp_path / "i"))
    assert (tmp_path / "i" / "inspect_DPUCZDX8G_ISA1_B4096.txt").is_file()
    with pytest.raises(ValueError):
        Inspector("kv260")


def test_the_fake_qat_processor_needs_a_tensor_and_the_call_order(nndct, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    model = torch.nn.Sequential(torch.nn.Conv2d(1, 4, 3, padding=1), torch.nn.ReLU())
    x = torch.rand(1, 1, 16, 16)
    out = str(tmp_path / "q")
    as_tuple = nndct.QatProcessor(model, (x,), bitwidth=8, device=CPU)
    as_tuple.to_deployable(as_tuple.trainable_model(), out)
    with pytest.raises(AttributeError, match="to"):
        as_tuple.deployable_model(out, used_for_xmodel=True)
    qat = nndct.QatProcessor(model, x, bitwidth=8, device=CPU)
    assert (tmp_path / ".qat").is_dir()
    with pytest.raises(RuntimeError, match="trainable_model"):
        qat.to_deployable(model, out)
    with pytest.raises(RuntimeError, match="deployable_model"):
        qat.export_xmodel(out)
    trainable = qat.trainable_model()
    trainable.train()(x)
    qat.to_deployable(trainable, out)
    qat.deployable_model(out)(x)
    qat.deployable_model(out, used_for_xmodel=True)(x)
    qat.export_xmodel(out)
    assert (Path(out) / "Sequential_int.xmodel").is_file()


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
sys.argv = sys.argv[1:]  # the script, then its arguments
try:
    runpy.run_path(sys.argv[0], run_name="__main__")
    code = 0
except SystemExit as exc:
    code = exc.code
files = sorted(m.__file__ for n, m in list(sys.modules.items())
               if (n == "superpoint_dpu" or n.startswith("superpoint_dpu.")) and getattr(m, "__file__", None))
print(json.dumps({"code": code, "files": files}))
"""


def _script(argv, tmp_path, env=None):
    """Run quantize/vitis.py as in the docker: no superpoint-dpu installed (``-S``: no site, so no editable
    install), only the checkout and the fake pytorch_nndct."""
    path = os.pathsep.join([str(FAKES), sysconfig.get_paths()["purelib"]])
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=path, **(env or {}))
    proc = subprocess.run(
        [sys.executable, "-S", "-c", _SCRIPT] + argv,
        cwd=str(tmp_path),
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["code"] == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc, result


def test_each_step_runs_from_a_checkout_and_loads_only_py37_code(tmp_path, weights_path):
    """What runs in the docker, step by step as the command line runs it, is Python 3.7 code (vermin)."""
    out = tmp_path / "build"
    base = ["--images", str(TUM_DIR), "--size", "32x40", "--out", str(out), "--weights", str(weights_path)]
    files = set()
    for mode, step in (("ptq", "inspect"), ("ptq", "calib"), ("ptq", "test"), ("qat", "train"), ("qat", "deploy")):
        where = out / mode
        argv = [mode] + base[:-4] + ["--out", str(where), "--weights", str(weights_path), "--step", step]
        proc, result = _script([str(ROOT / "quantize" / "vitis.py")] + argv, tmp_path)
        files |= {Path(f).resolve() for f in result["files"]}
        if step in ("test", "deploy"):
            assert (where / "DeployableSuperPoint_int.xmodel").is_file() and "vai_c_xir -x" in proc.stdout
    assert all(ROOT in f.parents for f in files), files
    assert ROOT / "quantize" / "calibration.py" in files and ROOT / "models" / "deployable.py" in files
    vermin = Path(sys.executable).parent / "vermin"
    cmd = [
        str(vermin),
        "--target=3.7-",
        "--violations",
        "--no-tips",
        "--eval-annotations",
        str(ROOT / "quantize" / "vitis.py"),
    ] + [str(f) for f in sorted(files)]
    check = subprocess.run(cmd, capture_output=True, text=True)
    assert check.returncode == 0, check.stdout + check.stderr


def test_the_command_line_runs_every_step_in_its_own_process(tmp_path, weights_path):
    """As Xilinx's examples do: one quantizer per process (vai_q_pytorch keeps it in a process-wide GLOBAL_MAP)."""
    log = tmp_path / "calls.jsonl"
    out = tmp_path / "build"
    argv = [
        str(ROOT / "quantize" / "vitis.py"),
        "ptq",
        "--images",
        str(TUM_DIR),
        "--size",
        "32x40",
        "--out",
        str(out),
        "--weights",
        str(weights_path),
    ]
    proc, _ = _script(argv, tmp_path, env={"FAKE_NNDCT_LOG": str(log)})
    calls = [json.loads(line) for line in log.read_text().splitlines()]
    steps = {c["call"]: c["pid"] for c in calls if c["call"] in ("inspect", "export_quant_config", "export_xmodel")}
    assert len(set(steps.values())) == 3 and os.getpid() not in steps.values(), calls
    report = json.loads((out / vitis.REPORT).read_text())
    assert report["steps"] == ["inspect", "calib", "test"] and Path(report["xmodel"]).is_file()
    assert "step inspect" in proc.stdout and "step test" in proc.stdout
