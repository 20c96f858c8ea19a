"""The vai_c_xir wrapper: arch files, the exact command, the docker message, and the post-compile refusals.

vai_c_xir cannot run here, so a fake one (a script first on PATH) records its argv and "compiles" by copying a
chosen xmodel to <out_dir>/<name>.xmodel with meta.json and md5sum.txt beside it, as the real one writes them.
The copied files are real Vitis AI builds (data/xmodels) or a built SuperPoint look-alike.
"""

import json
import os
import stat
import sys
from pathlib import Path

import pytest
from xmodel_factory import FP_25, FP_30, write_superpoint_xmodel

from superpoint_dpu.compile import vai_c
from superpoint_dpu.compile.inspect_xmodel import BOARDS
from superpoint_dpu.compile.vai_c import (
    CompiledModelRejectedError,
    CompileError,
    CompilerFailedError,
    CompilerNotFoundError,
    arch_dir,
    arch_fingerprint,
    arch_path,
    compile_command,
    compile_xmodel,
    format_command,
)
from superpoint_dpu.core.errors import ConfigError, SuperPointDpuError, XModelError
from superpoint_dpu.overlays.boards import B4096_FINGERPRINTS

XMODELS = Path(__file__).parent.parent / "data" / "xmodels"
TF2_25 = XMODELS / "tf2_custom_op_vai25_kv260.xmodel"
TF2_30 = XMODELS / "tf2_custom_op_vai30_kv260.xmodel"
QUANTISED = XMODELS / "VoxelNet_int_vai30.xmodel"
BOARD_NAMES = ["kv260", "kr260", "zcu102", "zcu104"]

FAKE_VAI_C_XIR = """#!{python}
import hashlib, json, os, shutil, sys, time
sys.stdout.reconfigure(line_buffering=True)  # keep stdout and stderr in order in the merged pipe
argv = sys.argv[1:]
with open(os.environ["FAKE_VAI_C_RECORD"], "a") as f:
    f.write(json.dumps(argv) + "\\n")
print("**************************************************")
print("* VITIS_AI Compilation - Xilinx Inc. (fake)")
print("**************************************************")
for i in range(int(os.environ.get("FAKE_VAI_C_NOISE", "0"))):
    print("noise line", i)
time.sleep(float(os.environ.get("FAKE_VAI_C_SLEEP", "0")))
status = int(os.environ.get("FAKE_VAI_C_EXIT", "0"))
if status:
    print("[UNILOG][FATAL][XCOM_OPS_NOT_SUPPORTED] fake failure", file=sys.stderr)
    sys.exit(status)
source = os.environ.get("FAKE_VAI_C_SOURCE")
if source:
    out, name = argv[argv.index("-o") + 1], argv[argv.index("-n") + 1]
    os.makedirs(out, exist_ok=True)
    target = os.path.join(out, name + ".xmodel")
    shutil.copyfile(source, target)
    with open(os.path.join(out, "meta.json"), "w") as f:
        json.dump({{"target": "DPUCZDX8G_ISA1_B4096", "lib": "libvart-dpu-runner.so", "filename": name + ".xmodel",
                   "kernel": [name], "target_fingerprint": "fake"}}, f)
    with open(os.path.join(out, "md5sum.txt"), "w") as f:
        f.write(hashlib.md5(open(target, "rb").read()).hexdigest() + "\\n")
    print("[UNILOG][INFO] The compiled xmodel is saved to \\"" + target + "\\"")
"""


class FakeCompiler:
    """A fake vai_c_xir first on PATH; ``produce`` chooses what it writes, ``calls`` what it was given."""

    def __init__(self, tmp_path: Path, monkeypatch):
        self.bin = tmp_path / "bin"
        self.bin.mkdir()
        self.record = tmp_path / "vai_c_xir_calls.jsonl"
        self.monkeypatch = monkeypatch
        script = self.bin / "vai_c_xir"
        script.write_text(FAKE_VAI_C_XIR.format(python=sys.executable))
        script.chmod(script.stat().st_mode | stat.S_IXUSR | stat.S_IXGRP | stat.S_IXOTH)
        monkeypatch.setenv("PATH", f"{self.bin}{os.pathsep}{os.environ.get('PATH', '')}")
        monkeypatch.setenv("FAKE_VAI_C_RECORD", str(self.record))
        for name in ("FAKE_VAI_C_SOURCE", "FAKE_VAI_C_EXIT", "FAKE_VAI_C_SLEEP", "FAKE_VAI_C_NOISE"):
            monkeypatch.delenv(name, raising=False)

    def produce(self, xmodel: Path) -> None:
        self.monkeypatch.setenv("FAKE_VAI_C_SOURCE", str(xmodel))

    def fail(self, status: int = 1, noise: int = 0) -> None:
        self.monkeypatch.setenv("FAKE_VAI_C_EXIT", str(status))
        self.monkeypatch.setenv("FAKE_VAI_C_NOISE", str(noise))

    def calls(self):
        if not self.record.exists():
            return []
        return [json.loads(line) for line in self.record.read_text().splitlines()]


@pytest.fixture
def fake(tmp_path, monkeypatch):
    return FakeCompiler(tmp_path, monkeypatch)


@pytest.fixture
def no_compiler(tmp_path, monkeypatch):
    empty = tmp_path / "empty_bin"
    empty.mkdir()
    monkeypatch.setenv("PATH", str(empty))


@pytest.fixture(autouse=True)
def own_cache(monkeypatch, tmp_path):
    """The arch files are written into the artifact cache: a fresh one per test."""
    monkeypatch.setenv("SUPERPOINT_DPU_CACHE", str(tmp_path / "cache"))


# ---------------------------------------------------------------------------------------------------------------
# Arch files and the command


@pytest.mark.parametrize("vai", ["2.5", "3.0", "3.5"])
@pytest.mark.parametrize("board", BOARD_NAMES)
def test_arch_files_hold_the_fingerprint_of_their_version(board, vai):
    path = arch_path(board, vai)
    assert path == arch_dir() / f"{board}_vai{vai}.json"
    assert json.loads(path.read_text()) == {"fingerprint": f"0x{B4096_FINGERPRINTS[vai]:x}"}
    assert arch_fingerprint(path) == BOARDS[board].expected_fingerprint(vai)


def test_arch_files_are_written_from_the_board_table_and_repaired():
    for b in BOARD_NAMES:
        for v in B4096_FINGERPRINTS:
            arch_path(b, v)
    assert sorted(p.name for p in arch_dir().iterdir()) == sorted(
        f"{b}_vai{v}.json" for b in BOARD_NAMES for v in B4096_FINGERPRINTS
    )
    (arch_dir() / "kv260_vai2.5.json").write_text('{"fingerprint": "0x1"}')  # a stale or edited file
    assert arch_fingerprint(arch_path("kv260")) == BOARDS["kv260"].expected_fingerprint("2.5")
    assert arch_fingerprint(arch_path("kv260")) == 0x101000016010407
    assert (
        arch_fingerprint(arch_path("zcu104", "3.0")) == arch_fingerprint(arch_path("kr260", "3.5")) == 0x101000056010407
    )
    assert arch_path("KV260", "2.5.0") == arch_path("kv260", "2.5")


def test_unknown_board_version_or_name_is_refused():
    with pytest.raises(ConfigError, match="unknown board 'ultra97'"):
        arch_path("ultra97")
    with pytest.raises(ConfigError, match=r"Vitis AI version '1\.4'.*2\.5, 3\.0, 3\.5"):
        compile_command("m_int.xmodel", "kv260", "1.4")
    for bad in ("", "-rf", "a/b", "superpoint.xmodel"):
        with pytest.raises(ConfigError, match="net name"):
            compile_command("m_int.xmodel", "kv260", name=bad)


@pytest.mark.parametrize("board", BOARD_NAMES)
def test_compile_command_for_each_board(board):
    command = compile_command("quantized/SuperPoint_int.xmodel", board, "2.5", "build/compiled")
    arch = str(arch_dir() / f"{board}_vai2.5.json")
    assert command == [
        "vai_c_xir",
        "-x",
        "quantized/SuperPoint_int.xmodel",
        "-a",
        arch,
        "-o",
        "build/compiled",
        "-n",
        "superpoint",
    ]
    assert format_command(command) == (
        f"vai_c_xir -x quantized/SuperPoint_int.xmodel -a {arch} -o build/compiled -n superpoint"
    )
    print(format_command(command))


def test_format_command_quotes_what_a_shell_would_split():
    assert format_command(["vai_c_xir", "-x", "my model_int.xmodel"]) == "vai_c_xir -x 'my model_int.xmodel'"


# ---------------------------------------------------------------------------------------------------------------
# Before compiling: the input and the compiler


def test_dry_run_never_calls_the_compiler(fake, tmp_path):
    fake.produce(TF2_25)
    result = compile_xmodel(QUANTISED, "zcu102", "2.5", tmp_path / "out", "sp", dry_run=True)
    assert result.dry_run and result.verdict is None and result.stdout_tail == ""
    assert result.command == compile_command(QUANTISED, "zcu102", "2.5", tmp_path / "out", "sp")
    assert result.output_path == tmp_path / "out" / "sp.xmodel"
    assert fake.calls() == [] and not (tmp_path / "out").exists()


def test_dry_run_works_without_the_compiler(no_compiler, tmp_path):
    result = compile_xmodel(QUANTISED, "kv260", out_dir=tmp_path / "out", dry_run=True)
    assert result.command[0] == "vai_c_xir" and result.command[4] == str(arch_dir() / "kv260_vai2.5.json")


def test_missing_compiler_gives_the_docker_commands(no_compiler, tmp_path, monkeypatch):
    (tmp_path / "quantized").mkdir()
    model = tmp_path / "quantized" / "SuperPoint_int.xmodel"
    model.write_bytes(QUANTISED.read_bytes())
    monkeypatch.chdir(tmp_path)
    with pytest.raises(CompilerNotFoundError) as info:
        compile_xmodel(Path("quantized/SuperPoint_int.xmodel"), "kv260", "2.5", "compiled")
    text = str(info.value)
    assert "vai_c_xir is not on PATH" in text and "Vitis AI docker" in text
    assert (
        f'docker run -it --rm -e UID=$(id -u) -e GID=$(id -g) -v "$PWD":/workspace '
        f"-v {arch_dir()}:/superpoint_dpu_arch:ro -w /workspace "
        "xilinx/vitis-ai-cpu:2.5 bash"
    ) in text
    assert "xilinx/vitis-ai-cpu:2.5 is the image of Vitis AI 2.5" in text
    assert "conda activate vitis-ai-pytorch" in text
    assert (
        "vai_c_xir -x quantized/SuperPoint_int.xmodel -a /superpoint_dpu_arch/kv260_vai2.5.json -o compiled "
        "-n superpoint"
    ) in text
    assert "superpoint-dpu inspect compiled/superpoint.xmodel --board kv260 --vai 2.5" in text
    assert isinstance(info.value, CompileError) and isinstance(info.value, SuperPointDpuError)


def test_docker_commands_mount_folders_outside_the_working_directory(tmp_path):
    text = vai_c.docker_instructions("/data/q/SuperPoint_int.xmodel", "zcu104", "3.5", "/results/zcu104", cwd=tmp_path)
    assert "-v /data/q:/data/q" in text and "-v /results/zcu104:/results/zcu104" in text
    assert "xilinx/vitis-ai-pytorch-cpu:ubuntu2004-3.5.0.306" in text
    assert (
        "vai_c_xir -x /data/q/SuperPoint_int.xmodel -a /superpoint_dpu_arch/zcu104_vai3.5.json "
        "-o /results/zcu104 -n superpoint"
    ) in text


def test_input_must_be_an_existing_quantised_xmodel(fake, tmp_path):
    with pytest.raises(ConfigError, match=r"xmodel .*missing_int\.xmodel does not exist"):
        compile_xmodel(tmp_path / "missing_int.xmodel", "kv260", out_dir=tmp_path / "out")
    onnx = tmp_path / "superpoint.onnx"
    onnx.write_bytes(b"\x08\x07")
    with pytest.raises(ConfigError, match=r"does not end in \.xmodel"):
        compile_xmodel(onnx, "kv260", out_dir=tmp_path / "out")
    junk = tmp_path / "junk_int.xmodel"
    junk.write_text("not a protobuf at all")
    with pytest.raises(XModelError, match="cannot compile: .*junk_int.xmodel"):
        compile_xmodel(junk, "kv260", out_dir=tmp_path / "out")
    with pytest.raises(XModelError, match=r"already compiled \(its root subgraph has children: USER, DPU, CPU"):
        compile_xmodel(TF2_25, "kv260", out_dir=tmp_path / "out")
    with pytest.raises(XModelError, match="already compiled"):
        compile_xmodel(TF2_25, "kv260", out_dir=tmp_path / "out", dry_run=True)
    assert fake.calls() == []


def test_output_must_not_overwrite_the_input(fake, tmp_path):
    model = tmp_path / "superpoint.xmodel"
    model.write_bytes(QUANTISED.read_bytes())
    with pytest.raises(ConfigError, match="would overwrite the input"):
        compile_xmodel(model, "kv260", out_dir=tmp_path, name="superpoint")
    assert fake.calls() == []


# ---------------------------------------------------------------------------------------------------------------
# Running the (fake) compiler


def test_a_failing_compiler_reports_its_output_tail(fake, tmp_path):
    fake.fail(status=1, noise=100)
    with pytest.raises(CompilerFailedError) as info:
        compile_xmodel(QUANTISED, "kv260", out_dir=tmp_path / "out")
    error = info.value
    assert error.returncode == 1 and "exited with status 1" in str(error)
    assert "[UNILOG][FATAL][XCOM_OPS_NOT_SUPPORTED] fake failure" in error.output_tail
    assert "noise line 99" in str(error) and "noise line 10\n" not in str(error) + "\n"
    assert len(error.output_tail.splitlines()) == vai_c.TAIL_LINES
    assert fake.calls() == [compile_command(QUANTISED, "kv260", out_dir=tmp_path / "out")[1:]]


def test_a_compiler_that_writes_nothing_is_a_failure(fake, tmp_path):
    with pytest.raises(CompilerFailedError, match=r"exited with status 0 but wrote no .*superpoint\.xmodel"):
        compile_xmodel(QUANTISED, "kv260", out_dir=tmp_path / "out")


def test_a_stale_output_is_not_taken_for_a_new_one(fake, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    write_superpoint_xmodel(out / "superpoint.xmodel")
    with pytest.raises(CompilerFailedError, match="did not rewrite"):
        compile_xmodel(QUANTISED, "kv260", out_dir=out)


def test_a_compiler_that_hangs_is_stopped(fake, tmp_path, monkeypatch):
    monkeypatch.setenv("FAKE_VAI_C_SLEEP", "30")
    with pytest.raises(CompilerFailedError, match=r"did not finish within 0\.5 s") as info:
        compile_xmodel(QUANTISED, "kv260", out_dir=tmp_path / "out", timeout_s=0.5)
    assert info.value.returncode is None


def test_a_3_0_build_for_the_2_5_overlay_is_refused_for_its_fingerprint(fake, tmp_path):
    fake.produce(TF2_30)
    with pytest.raises(CompiledModelRejectedError) as info:
        compile_xmodel(QUANTISED, "kv260", "2.5", tmp_path / "out")
    error = info.value
    assert error.verdict.fingerprint_ok is False and error.verdict.vitis_ai == "3.0/3.5"
    assert "fingerprint 0x101000056010407, written by Vitis AI 3.0/3.5" in str(error)
    assert "expects 0x101000016010407" in str(error) and "CHECK fingerprint fail" in str(error)
    assert error.output_path == tmp_path / "out" / "superpoint.xmodel" and error.output_path.is_file()
    assert error.problems == error.verdict.problems


def test_a_superpoint_built_by_3_0_is_refused_only_for_its_fingerprint(fake, tmp_path):
    fake.produce(write_superpoint_xmodel(tmp_path / "built.xmodel", fingerprint=FP_30))
    with pytest.raises(CompiledModelRejectedError) as info:
        compile_xmodel(QUANTISED, "kr260", "2.5", tmp_path / "out")
    assert len(info.value.problems) == 1 and "0x101000056010407" in info.value.problems[0]
    assert info.value.verdict.semi is not None and info.value.verdict.desc is not None


def test_the_tf2_build_is_refused_as_not_superpoint_shaped(fake, tmp_path):
    fake.produce(TF2_25)
    with pytest.raises(CompiledModelRejectedError) as info:
        compile_xmodel(QUANTISED, "kv260", "2.5", tmp_path / "out")
    error, text = info.value, str(info.value)
    assert error.verdict.fingerprint_ok is True
    assert "2 DPU subgraphs" in text and "exactly one" in text
    assert "outputs with 65 channels (semi)" in text and "outputs with 256 channels (desc)" in text
    assert "superpoint-dpu inspect" in text


@pytest.mark.parametrize(
    "board,vai,fingerprint", [("kv260", "2.5", FP_25), ("zcu104", "3.5", FP_30), ("zcu102", "3.0", FP_30)]
)
def test_a_superpoint_shaped_result_is_accepted(fake, tmp_path, board, vai, fingerprint):
    fake.produce(write_superpoint_xmodel(tmp_path / "built.xmodel", fingerprint=fingerprint))
    out = tmp_path / "compiled" / board
    result = compile_xmodel(QUANTISED, board, vai, out, "sp_net")
    assert not result.dry_run and result.verdict.ok and result.verdict.fingerprint_ok
    assert result.output_path == out / "sp_net.xmodel" and result.output_path.is_file()
    assert (out / "meta.json").is_file() and (out / "md5sum.txt").is_file()
    assert result.verdict.semi.shape == (1, 60, 80, 65) and result.verdict.desc.shape == (1, 60, 80, 256)
    assert result.command == [
        "vai_c_xir",
        "-x",
        str(QUANTISED),
        "-a",
        str(arch_dir() / f"{board}_vai{vai}.json"),
        "-o",
        str(out),
        "-n",
        "sp_net",
    ]
    assert fake.calls() == [result.command[1:]]
    assert "The compiled xmodel is saved to" in result.stdout_tail and "VITIS_AI Compilation" in result.stdout_tail


def test_the_module_imports_nothing_heavy():
    from conftest import heavy_imports

    assert (
        heavy_imports(["superpoint_dpu.compile.vai_c"], ("cv2", "torch", "onnx", "onnxruntime", "pynq", "pynq_dpu"))
        == []
    )
