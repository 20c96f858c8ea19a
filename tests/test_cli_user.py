"""What a new user hits (issue "What a new user hits"): one test per item that has a command line.

Every bad input ends in exit 2 and one line naming the flag or the file, before any work; no traceback."""

import ast
import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import BOAT, DATA, TUM, requires

from superpoint_dpu import __version__
from superpoint_dpu.cli import build_parser, main

ROOT = Path(__file__).resolve().parents[1]
XMODEL = DATA / "xmodels" / "tf2_custom_op_vai25_kv260.xmodel"
VOXELNET = DATA / "xmodels" / "VoxelNet_int_vai30.xmodel"


def _run(capsys, *argv, out=None):
    """(exit code, stderr) of the CLI, appending stdout to ``out`` if given; argparse exits through SystemExit."""
    try:
        code = main(list(map(str, argv)))
    except SystemExit as exc:
        code = exc.code
    captured = capsys.readouterr()
    if out is not None:
        out.append(captured.out)
    return code, captured.err.strip()


def _one_line_error(code, err, *words):
    lines = err.splitlines()
    assert code == 2 and "Traceback" not in err, err
    assert any(all(w in line for w in words) for line in lines), err


@pytest.mark.parametrize(
    "argv, words",
    [
        (["quantize", "--images", DATA, "--height", "-480", "--width", "640", "--out", "q.onnx"], ["--height", ">= 8"]),
        (["export", "--height", "-480", "--width", "640", "--out", "x.onnx"], ["--height", ">= 8"]),
        (["bench", "postprocess", "--height", "0"], ["--height", ">= 8"]),
        (["bench", "postprocess", "--height", "-480"], ["--height", ">= 8"]),
        (["detect", TUM[0], "--plot", "out.txt"], ["--plot", "out.txt"]),
        (["detect", DATA], ["is a folder, not a file"]),
        (["detect", TUM[0], "--max-keypoints", "-5"], ["--max-keypoints", ">= 0"]),
        (["detect", TUM[0], "--nms-radius", "-1"], ["--nms-radius", ">= 0"]),
        (["detect", TUM[0], "--threshold", "2"], ["--threshold", "between 0 and 1"]),
        (["detect", TUM[0], "/nonexistent.png"], ["/nonexistent.png", "does not exist"]),
        (["detect", TUM[0], "--json", "MISSING/out.json"], ["--json", "MISSING", "does not exist"]),
        (["match", TUM[0], TUM[1], "--homography", "/nonexistent"], ["--homography", "does not exist"]),
    ],
)
def test_bad_arguments_are_refused_before_any_work_naming_the_flag(capsys, tmp_path, argv, words):
    missing = tmp_path / "missing"
    argv = [str(a).replace("MISSING", str(missing)) for a in argv]
    code, err = _run(capsys, *argv)
    _one_line_error(code, err, *[w.replace("MISSING", str(missing)) for w in words])
    assert not missing.exists()  # never created silently


def test_version(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0 and capsys.readouterr().out.strip() == f"superpoint-dpu {__version__}"


def test_inspect_into_a_closed_pipe_exits_quietly():
    cli = [sys.executable, "-m", "superpoint_dpu.cli", "inspect", str(XMODEL), "--json"]
    for _ in range(5):
        proc = subprocess.run(" ".join(cli) + " | head -n 1", shell=True, capture_output=True, text=True)
        assert proc.stdout.strip() and "Traceback" not in proc.stderr and "BrokenPipe" not in proc.stderr, proc.stderr


def test_the_dpu_backend_on_a_pc_says_it_needs_a_board_and_checks_the_file_first(capsys, tmp_path, monkeypatch):
    monkeypatch.delenv("SUPERPOINT_DPU_BOARD", raising=False)
    monkeypatch.delenv("BOARD", raising=False)
    code, err = _run(capsys, "detect", TUM[0], "--backend", "dpu", "--model", XMODEL)
    _one_line_error(code, err, "runs only on a board", "--backend int8")
    assert "board=..." not in err.split("(Python: board=...)")[0]
    broken = tmp_path / "broken.xmodel"
    broken.write_bytes(os.urandom(300))
    code, err = _run(capsys, "detect", TUM[0], "--backend", "dpu", "--model", broken)
    _one_line_error(code, err, "is not a readable xmodel")


@requires("torch")
@pytest.mark.parametrize(
    "content, words",
    [(b"hello\n", "it is a text file"), (os.urandom(2000), "an ONNX model"), (None, "it is a PNG image")],
)
def test_files_that_are_not_weights_are_named_for_what_they_are(capsys, tmp_path, content, words):
    path = BOAT / "1.png" if content is None else tmp_path / ("tiny.onnx" if len(content) > 100 else "text.png")
    if content is not None:
        path.write_bytes(content)
    code, err = _run(capsys, "weights", "--weights", path)
    _one_line_error(code, err, words)
    assert "weights_only" not in err and "KeyError" not in err


def test_every_install_hint_names_the_extra_that_has_the_package(root=ROOT):
    tomllib = pytest.importorskip("tomllib")
    extras = tomllib.loads((root / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    names = {
        e: {r.split(">")[0].split("=")[0].split(";")[0].split("[")[0].strip() for r in reqs}
        for e, reqs in extras.items()
    }
    distribution = {"quark": "amd-quark", "pynq_dpu": "pynq-dpu"}
    board_runtime = {"vart", "xir"}  # the Vitis AI runtime of the board image, next to pynq-dpu
    calls = []
    for path in root.glob("*/**/*.py"):
        if ".venv" in path.parts or "build" in path.parts or "tests" in path.parts:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "require" and len(node.args) == 2:
                module, extra = (a.value for a in node.args)
                calls.append((path.name, module, extra))
    assert len(calls) >= 10
    for where, module, extra in calls:
        top = module.split(".")[0]
        wanted = (
            "board"
            if top in board_runtime
            else next(e for e, n in extras.items() if distribution.get(top, top) in names[e])
        )
        assert extra == wanted, f"{where}: require({module!r}, {extra!r}) but pyproject has it in [{wanted}]"


def test_every_python_package_of_the_tree_is_in_the_wheel(root=ROOT):
    """Each folder with an ``__init__.py`` is a package that setuptools installs; a missing one (as quantize/qat
    was) imports in the editable checkout and fails in every installed wheel."""
    tomllib = pytest.importorskip("tomllib")
    setup = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]
    folders = {folder: package for package, folder in setup["package-dir"].items()}
    found = set()
    for init in root.glob("*/**/__init__.py"):
        relative = init.parent.relative_to(root)
        if relative.parts[0] in ("tests", "build", ".venv", "tools") or relative.parts[0] not in folders:
            continue
        found.add(".".join([folders[relative.parts[0]], *relative.parts[1:]]))
    assert "superpoint_dpu.quantize.qat" in found
    assert found <= set(setup["packages"]), sorted(found - set(setup["packages"]))


def test_the_parser_builds_without_the_host_extras():
    """The board has no torch or Brevitas: building the parser (every command's help and choices) must not need
    them."""
    code = (
        "import sys\nfor m in ('torch', 'brevitas', 'onnx', 'onnxruntime', 'quark'): sys.modules[m] = None\n"
        "from superpoint_dpu.cli import build_parser\nbuild_parser()"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr


def test_board_lists_in_the_help_are_the_board_table(capsys):
    from superpoint_dpu.overlays.boards import BOARDS

    for command in ("inspect", "compile"):
        with pytest.raises(SystemExit):
            main([command, "--help"])
        text = " ".join(capsys.readouterr().out.split())
        assert ", ".join(BOARDS) in text, text


def test_hints_point_to_superpoint_dpu_compile(capsys, tmp_path):
    code = main(["inspect", str(VOXELNET)])
    out = capsys.readouterr().out
    assert code == 1 and "superpoint-dpu compile --xmodel VoxelNet_int_vai30.xmodel" in out and "arch.json" not in out
    junk = tmp_path / "junk_int.xmodel"
    junk.write_bytes(os.urandom(300))
    code, err = _run(capsys, "compile", "--xmodel", junk, "--out", tmp_path / "c", "--dry-run")
    _one_line_error(code, err, "is not a readable xmodel", "export_xmodel")
    assert "vai_c_xir's output folder" not in err


def test_every_option_has_help_with_its_default(capsys):
    def walk(parser, path):
        for action in parser._actions:
            if hasattr(action, "choices") and isinstance(action.choices, dict):
                for name, child in action.choices.items():
                    yield from walk(child, path + [name])
            elif action.option_strings and action.dest not in ("help", "version"):
                yield path, action, parser

    missing = []
    for path, action, parser in walk(build_parser(), []):
        if not action.help:
            missing.append(f"{' '.join(path)} {action.option_strings[0]}")
        elif action.default not in (None, False) and "default" not in parser.formatter_class("x")._get_help_string(
            action
        ):
            missing.append(f"{' '.join(path)} {action.option_strings[0]} (no default shown)")
    assert not missing, missing


@requires("torch")
def test_bench_postprocess_writes_nothing_unless_asked(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["bench", "postprocess", "--height", "64", "--width", "64", "--repeats", "1", "--rounds", "1"]) == 0
    assert list(tmp_path.iterdir()) == []


def test_written_files_respect_the_umask(tmp_path):
    from superpoint_dpu.core.io import write_json_atomic

    old = os.umask(0o022)
    try:
        mode = stat.S_IMODE(write_json_atomic(tmp_path / "r.json", {"a": 1}).stat().st_mode)
    finally:
        os.umask(old)
    assert mode == 0o644, oct(mode)


@requires("torch")
def test_detect_checks_every_image_before_running(capsys, tmp_path):
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not an image")
    printed = []
    code, err = _run(capsys, "detect", TUM[0], bad, out=printed)
    _one_line_error(code, err, "bad.png")
    assert "keypoints" not in printed[0]  # the good image was not run first


def test_inspect_exit_codes_follow_one_rule_and_are_documented(capsys, tmp_path):
    with pytest.raises(SystemExit):
        main(["inspect", "--help"])
    assert "exit status: 0 when the model is deployable" in " ".join(capsys.readouterr().out.split())
    assert main(["inspect", str(VOXELNET)]) == 1  # the default board, kv260: not deployable
    assert main(["inspect", str(VOXELNET), "--board", "zcu104"]) == 1
    junk = tmp_path / "junk.xmodel"
    junk.write_bytes(b"junk")
    assert _run(capsys, "inspect", junk)[0] == 2


def test_demo_help_says_what_the_demo_runs(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "FP32 (torch, onnx) and the INT8 emulation with every placement" in text and "whole FP32" not in text


def test_notebook_02_runs_the_small_sizes_off_the_board_and_says_so(monkeypatch):
    from superpoint_dpu.evaluation.notebooks import ALL_SIZES_ENV, bench_plan, settings

    class Choice:
        kind, backend, fixed_size = "int8", None, (480, 640)

    monkeypatch.delenv(ALL_SIZES_ENV, raising=False)
    plan, note = bench_plan(Choice(), settings())
    assert max(h * w for h, w in plan["sizes"]) <= 240 * 320 and "not run here: 480x640, 376x1241" in note
    monkeypatch.setenv(ALL_SIZES_ENV, "1")
    assert len(bench_plan(Choice(), settings())[0]["sizes"]) == 6


@requires("torch", "onnx", "onnxruntime")
def test_detect_int8_without_a_model_uses_the_shipped_default_and_says_which(capsys, tmp_path):
    import cv2

    small = tmp_path / "small.png"
    cv2.imwrite(str(small), cv2.resize(cv2.imread(str(TUM[0])), (160, 120)))
    assert main(["detect", str(small), "--backend", "int8"]) == 0
    out = capsys.readouterr().out
    assert "INT8 model: " in out and "-as-120x160.onnx (the shipped QAT model" in out and "keypoints (int8" in out


@requires("torch")
def test_detect_with_placement_auto_says_what_it_chose(capsys):
    assert main(["detect", *map(str, TUM), *map(str, TUM[:2]), "--softmax", "auto"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert "softmax ps)" in out[0] and "softmax ps-sparse)" in out[-2]  # probing reports ps, then the choice
    assert out[-1].startswith("placement auto at 480x640, over 5 frames") and "chose ps-sparse" in out[-1]
