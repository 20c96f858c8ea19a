"""Compile a quantised ``*_int.xmodel`` with ``vai_c_xir`` for a board, and refuse a result pynq_dpu cannot run.

Arch files: ``<cache>/arch/<board>_vai<version>.json`` (e.g. ``kv260_vai2.5.json``), written from the board table
(overlays/boards.py) when a command needs one, each holding only ``{"fingerprint": "0x..."}``: an arch.json may be
just that, as DPU-PYNQ's ``host/arch_ultra96.json@v2.5.0`` is (docs/TOOLCHAIN.md, "vai_c_xir"). Generated, they
cannot drift from the table the inspector and the runtime check against; a file per board keeps the command line
naming the board.

``vai_c_xir`` exists only inside the Vitis AI docker image. Without it, ``compile_xmodel`` raises
CompilerNotFoundError with the docker commands to run by hand; with it, it runs the compiler (argument list, no
shell), then reads ``<out_dir>/<name>.xmodel`` and applies ``deployment_verdict``: a result that is not one DPU
subgraph with SuperPoint's two heads, or whose fingerprint the board's overlay would reject (VART aborts the whole
process on a mismatch), is refused with CompiledModelRejectedError.

Standard library plus this package's xmodel reader (numpy, protobuf) only.
"""

import json
import os
import re
import shlex
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional, Tuple

from ..core.artifacts import cache_dir
from ..core.errors import ConfigError, SuperPointDpuError, XModelError
from ..core.io import write_text_atomic
from ..core.pathlike import PathLike
from ..overlays.boards import B4096_FINGERPRINTS, get_board
from .inspect_xmodel import Verdict, deployment_verdict, fingerprint_hex
from .xmodel import XModel, read_xmodel

COMPILER = "vai_c_xir"
CONDA_ENV = "vitis-ai-pytorch"
# Docker Hub images of each release's tools: 2.5 ships one image with a conda env per framework; from 3.0 on
# there is one image per framework.
DOCKER_IMAGES = {
    "2.5": "xilinx/vitis-ai-cpu:2.5",
    "3.0": "xilinx/vitis-ai-pytorch-cpu:ubuntu2004-3.0.0.106",
    "3.5": "xilinx/vitis-ai-pytorch-cpu:ubuntu2004-3.5.0.306",
}
CONTAINER_ARCH_DIR = "/superpoint_dpu_arch"  # where the docker command mounts arch_dir(), read-only
DEFAULT_TIMEOUT_S = 1800.0
TAIL_LINES = 40
_NET_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*")


class CompileError(SuperPointDpuError):
    """Compiling with vai_c_xir failed, or its result cannot run on the board."""


class CompilerNotFoundError(CompileError):
    """``vai_c_xir`` is not on PATH: the message gives the docker commands that run it."""


class CompilerFailedError(CompileError):
    """``vai_c_xir`` exited non-zero, timed out, or wrote no model; ``output_tail`` holds its last lines."""

    def __init__(self, message: str, returncode: Optional[int], output_tail: str):
        super().__init__(message)
        self.returncode = returncode
        self.output_tail = output_tail


class CompiledModelRejectedError(CompileError):
    """The compiled xmodel would not run as SuperPoint on the board; ``verdict.problems`` say why."""

    def __init__(self, message: str, output_path: Path, verdict: Verdict):
        super().__init__(message)
        self.output_path = output_path
        self.verdict = verdict
        self.problems = list(verdict.problems)


@dataclass
class CompileResult:
    """What was (or, in a dry run, would be) run, where the model is, and the deployment verdict on it."""

    command: List[str]
    output_path: Path
    verdict: Optional[Verdict]  # None in a dry run
    stdout_tail: str
    dry_run: bool = False


def normalise_vai(vai: str) -> str:
    """ "2.5", "2.5.0" or "v2.5" -> "2.5"; ConfigError for a version without a known B4096 fingerprint."""
    text = str(vai).strip().lower().lstrip("v")
    if text.count(".") == 2 and text.endswith(".0"):
        text = text[:-2]
    if text not in B4096_FINGERPRINTS:
        raise ConfigError(
            f"unknown Vitis AI version {vai!r}; known versions: {', '.join(B4096_FINGERPRINTS)} "
            "(the prebuilt DPU-PYNQ overlays are from 2.5)"
        )
    return text


def arch_dir() -> Path:
    """The folder of the generated arch files (in the artifact cache, core/artifacts.py)."""
    return cache_dir() / "arch"


def arch_path(board: str, vai: str = "2.5") -> Path:
    """The arch.json for ``board`` compiled by Vitis AI ``vai``, written from the board table if it is missing or
    differs, and read back to check it holds the fingerprint it should."""
    spec = get_board(board)
    version = normalise_vai(vai)
    expected = spec.expected_fingerprint(version)
    path = arch_dir() / f"{spec.name}_vai{version}.json"
    text = json.dumps({"fingerprint": fingerprint_hex(expected)}) + "\n"
    if not path.is_file() or path.read_text() != text:
        write_text_atomic(path, text)
    found = arch_fingerprint(path)
    if found != expected:
        raise ConfigError(
            f"arch file {path} holds fingerprint {fingerprint_hex(found)}, but {spec.dpu_label} compiled "
            f"by Vitis AI {version} has {fingerprint_hex(expected)}; delete the file"
        )
    return path


def arch_fingerprint(path: PathLike) -> int:
    """The ``fingerprint`` of an arch.json file, as an integer."""
    path = Path(path)
    try:
        value = json.loads(path.read_text())["fingerprint"]
        return int(value, 16) if isinstance(value, str) else int(value)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ConfigError(
            f'arch file {path} is not JSON with a "fingerprint" such as "0x101000016010407" '
            f"({type(exc).__name__}: {exc}); delete it (it is written again from the board table)"
        ) from None


def _check_name(name: str) -> str:
    if not _NET_NAME.fullmatch(name or "") or name.endswith(".xmodel"):
        raise ConfigError(
            f"net name {name!r} is not a plain file stem (letters, digits, '_', '.', '-', not "
            "starting with '-' and without '.xmodel'); vai_c_xir writes <out_dir>/<name>.xmodel, "
            "so give e.g. 'superpoint'"
        )
    return name


def compile_command(
    xmodel: PathLike, board: str = "kv260", vai: str = "2.5", out_dir: PathLike = "compiled", name: str = "superpoint"
) -> List[str]:
    """``vai_c_xir -x <xmodel> -a <arch.json> -o <out_dir> -n <name>`` as an argument list (never a shell line)."""
    return [
        COMPILER,
        "-x",
        str(Path(xmodel)),
        "-a",
        str(arch_path(board, vai)),
        "-o",
        str(Path(out_dir)),
        "-n",
        _check_name(name),
    ]


def format_command(command: List[str]) -> str:
    """The command as one line a POSIX shell would run unchanged."""
    return " ".join(shlex.quote(part) for part in command)


def output_path(out_dir: PathLike, name: str = "superpoint") -> Path:
    """Where vai_c_xir writes the compiled model."""
    return Path(out_dir) / f"{_check_name(name)}.xmodel"


def docker_instructions(
    xmodel: PathLike,
    board: str = "kv260",
    vai: str = "2.5",
    out_dir: PathLike = "compiled",
    name: str = "superpoint",
    cwd: Optional[PathLike] = None,
) -> str:
    """Shell lines that compile ``xmodel`` inside the Vitis AI ``vai`` docker image, run from ``cwd``.

    ``cwd`` is mounted at /workspace; files outside it are mounted at their own absolute paths, and the arch
    files read-only at CONTAINER_ARCH_DIR, so the command works without superpoint-dpu in the container. The
    image's interactive shell re-executes itself as vitis-ai-user through gosu, with the UID/GID passed in
    (docs/TOOLCHAIN.md, "The Vitis AI docker"): so the mounted folder must be writable by that user.
    """
    version = normalise_vai(vai)
    spec = get_board(board)
    arch = arch_path(spec.name, version)
    here = Path(cwd) if cwd is not None else Path.cwd()
    mounts: List[Tuple[str, str]] = [(str(arch.parent), CONTAINER_ARCH_DIR + ":ro")]
    model_in = _container_path(Path(xmodel), here, mounts, mount_self=False)
    out_in = _container_path(Path(out_dir), here, mounts, mount_self=True)
    volumes = " ".join(f"-v {shlex.quote(host)}:{shlex.quote(inside)}" for host, inside in mounts)
    command = [
        COMPILER,
        "-x",
        model_in,
        "-a",
        f"{CONTAINER_ARCH_DIR}/{arch.name}",
        "-o",
        out_in,
        "-n",
        _check_name(name),
    ]
    result = output_path(out_dir, name)
    return "\n".join(
        [
            f"  cd {shlex.quote(str(here))}",
            f'  docker run -it --rm -e UID=$(id -u) -e GID=$(id -g) -v "$PWD":/workspace {volumes} -w /workspace '
            f"{DOCKER_IMAGES[version]} bash    # {DOCKER_IMAGES[version]} is the image of Vitis AI {version}; the "
            f"shell runs as vitis-ai-user with your UID/GID, so the results are yours",
            f"  conda activate {CONDA_ENV}",
            f"  {format_command(command)}",
            f"then, outside the container: superpoint-dpu inspect {shlex.quote(str(result))} --board {spec.name} "
            f"--vai {version}",
        ]
    )


def _container_path(path: Path, cwd: Path, mounts: List[Tuple[str, str]], mount_self: bool) -> str:
    """``path`` as the container sees it: relative when under ``cwd``, else its absolute path, mounted as-is."""
    absolute = Path(os.path.abspath(path))
    try:
        return str(absolute.relative_to(Path(os.path.abspath(cwd)))) or "."
    except ValueError:
        folder = str(absolute if mount_self else absolute.parent)
        if all(host != folder for host, _ in mounts):
            mounts.append((folder, folder))
        return str(absolute)


def check_quantised_input(xmodel: PathLike) -> XModel:
    """Read ``xmodel`` and check it is what vai_c_xir takes: a quantised, not yet compiled, xmodel."""
    path = Path(xmodel)
    if not path.is_file():
        raise ConfigError(
            f"xmodel {path} does not exist (or is not a file); give the quantised *_int.xmodel that "
            "vai_q_pytorch's export_xmodel wrote"
        )
    if path.suffix != ".xmodel":
        raise ConfigError(
            f"{path} does not end in .xmodel; vai_c_xir takes the quantised *_int.xmodel that "
            "vai_q_pytorch's export_xmodel wrote"
        )
    try:
        model = read_xmodel(path)
    except XModelError as exc:
        raise XModelError(
            f"cannot compile: {exc}; give the quantised *_int.xmodel that vai_q_pytorch's export_xmodel wrote "
            "(`python quantize/vitis.py ptq` in the Vitis AI docker), copied again if it was damaged"
        ) from None
    if model.compiled:
        devices = ", ".join(s.device or "?" for s in model.subgraphs)
        raise XModelError(
            f"{path} is already compiled (its root subgraph has children: {devices}); vai_c_xir "
            "takes the quantised *_int.xmodel from vai_q_pytorch. Check this file with "
            f"`superpoint-dpu inspect {path}`, or compile the *_int.xmodel it was made from"
        )
    if not any(op.type == "fix" for op in model.ops.values()):
        raise XModelError(
            f"{path} has no fix ops, so it is not quantised; export it with vai_q_pytorch "
            "(quant_mode 'test', export_xmodel) and compile the *_int.xmodel it writes"
        )
    return model


def compile_xmodel(
    xmodel: PathLike,
    board: str = "kv260",
    vai: str = "2.5",
    out_dir: PathLike = "compiled",
    name: str = "superpoint",
    dry_run: bool = False,
    timeout_s: float = DEFAULT_TIMEOUT_S,
) -> CompileResult:
    """Compile ``xmodel`` for ``board``'s overlay of Vitis AI ``vai``; return the accepted result.

    Dry run: check the input and return the command without running anything. Otherwise raise
    CompilerNotFoundError (no vai_c_xir: the docker commands to use), CompilerFailedError (non-zero exit, timeout,
    no output) or CompiledModelRejectedError (the compiled model would not run as SuperPoint on the board).
    """
    version = normalise_vai(vai)
    command = compile_command(xmodel, board, version, out_dir, name)
    result_path = output_path(out_dir, name)
    check_quantised_input(xmodel)
    if os.path.abspath(result_path) == os.path.abspath(xmodel):
        raise ConfigError(
            f"the output {result_path} would overwrite the input {xmodel}; choose another out_dir or name"
        )
    if dry_run:
        return CompileResult(command, result_path, None, "", dry_run=True)
    executable = shutil.which(COMPILER)
    if executable is None:
        raise _not_found(xmodel, board, version, out_dir, name)
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    before = _stat(result_path)
    output, returncode = _run([executable] + command[1:], timeout_s)
    tail = _tail(output)
    if returncode != 0:
        raise CompilerFailedError(
            f"{format_command(command)} exited with status {returncode}; the last lines of "
            f"its output:\n{tail}\nFix what it reports (an op the DPU cannot run, a wrong "
            "arch file or Vitis AI version) and compile again",
            returncode,
            tail,
        )
    after = _stat(result_path)
    if after is None or after == before:
        what = "wrote no" if after is None else "did not rewrite"
        raise CompilerFailedError(
            f"{COMPILER} exited with status 0 but {what} {result_path}; the last lines of its "
            f"output:\n{tail}\nCheck the -o/-n arguments and the free disk space",
            0,
            tail,
        )
    try:
        model = read_xmodel(result_path)
    except XModelError as exc:
        raise CompilerFailedError(
            f"{COMPILER} exited with status 0 but its output is unusable: {exc}", 0, tail
        ) from None
    verdict = deployment_verdict(model, board, version)
    if not verdict.ok:
        problems = "\n".join(f"  - {p}" for p in verdict.problems)
        raise CompiledModelRejectedError(
            f"{COMPILER} compiled {result_path}, but pynq_dpu on {verdict.board} (overlay of Vitis AI "
            f"{verdict.overlay_vitis_ai}, fingerprint {fingerprint_hex(verdict.expected_fingerprint)}) cannot run "
            f"it as SuperPoint:\n{problems}\nThe file is left in place; `superpoint-dpu inspect {result_path} "
            f"--board {verdict.board} --vai {verdict.overlay_vitis_ai}` shows it in full",
            result_path,
            verdict,
        )
    return CompileResult(command, result_path, verdict, tail)


def _not_found(xmodel: PathLike, board: str, vai: str, out_dir: PathLike, name: str) -> CompilerNotFoundError:
    return CompilerNotFoundError(
        f"{COMPILER} is not on PATH: it exists only inside the Vitis AI docker image, not on this machine. To "
        f"compile {xmodel} for {get_board(board).name} with Vitis AI {vai}, run:\n"
        f"{docker_instructions(xmodel, board, vai, out_dir, name)}"
    )


def _run(argv: List[str], timeout_s: float) -> Tuple[str, int]:
    """Run ``argv`` with stderr merged into stdout; (output, exit status)."""
    try:
        proc = subprocess.run(
            argv,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            text=True,
            errors="replace",
            timeout=timeout_s,
            check=False,
        )
    except subprocess.TimeoutExpired as exc:
        output = exc.output or ""
        if isinstance(output, bytes):
            output = output.decode(errors="replace")
        tail = _tail(output)
        raise CompilerFailedError(
            f"{format_command(argv)} did not finish within {timeout_s:g} s and was stopped; "
            f"the last lines of its output:\n{tail}\nGive it more time (timeout_s)",
            None,
            tail,
        ) from None
    except OSError as exc:
        raise CompilerFailedError(
            f"cannot start {argv[0]}: {exc.strerror or exc}; check that it is an executable "
            "vai_c_xir inside the Vitis AI docker",
            None,
            "",
        ) from None
    return proc.stdout or "", proc.returncode


def _tail(text: str, lines: int = TAIL_LINES) -> str:
    return "\n".join(text.rstrip().splitlines()[-lines:])


def _stat(path: Path) -> Optional[Tuple[int, int, int]]:
    try:
        st = path.stat()
    except OSError:
        return None
    return st.st_ino, st.st_size, st.st_mtime_ns
