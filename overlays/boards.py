"""The boards superpoint-dpu supports, their prebuilt DPU overlays, and loading that overlay through pynq_dpu.

Facts (docs/TOOLCHAIN.md, "Fingerprints and the fingerprint check" and "pynq_dpu 2.5"): the DPU-PYNQ 2.5 overlays are
DPUCZDX8G B4096 with 1 core on KV260 and KR260
(300 MHz, DSP clock 600 MHz), B4096 with 2 cores on ZCU102 and ZCU104, and B1600 on Ultra96; none has the optional
softmax IP. vai_c_xir writes 0x101000016010407 for B4096 in Vitis AI 2.5 and 0x101000056010407 in 3.0/3.5. What is not
supported yet is None or empty here, never a guess: the ZCU10x and Ultra96 clocks, Ultra96's core count, and the
Ultra96 B1600 fingerprint (DPU-PYNQ's host/arch_ultra96.json@v2.5.0 has 0x101000016010404, but no arch file or
test here covers that board yet).

Bitstream: ``DpuOverlay("dpu.bit")`` looks in the working directory, then in pynq_dpu's package folder, where
``pip install pynq-dpu`` puts the board's ``dpu.bit`` and ``dpu.xclbin``. It derives the .xclbin name by
``basename.rstrip(".bit")``, a strip of the *characters* '.', 'b', 'i', 't': ``my_kit.bit`` needs ``my_k.xclbin``,
and copies it to /usr/lib under its own name, while ``load_model`` always points /etc/vart.conf at
/usr/lib/dpu.xclbin. So for a bitstream not named dpu.bit, ``xclbin_for_vart`` puts its .xclbin at
/usr/lib/dpu.xclbin before the model is loaded; pynq_dpu copies its own dpu.xclbin there again whenever
dpu.bit is downloaded, so nothing is lost.

Board-side module: standard library only at import; pynq_dpu is imported inside ``load_overlay``.
"""

import os
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Mapping, Optional, Tuple

from ..core.errors import ConfigError, MissingDependencyError, require
from ..core.pathlike import PathLike

BITSTREAM_ENV = "SUPERPOINT_DPU_BITSTREAM"  # a custom bitstream, used when load_overlay gets none
BOARD_ENV = "SUPERPOINT_DPU_BOARD"  # overrides board detection
PYNQ_BOARD_ENV = "BOARD"  # set by PYNQ images and Kria-PYNQ's /etc/profile.d/pynq_venv.sh ("KV260", "KR260")
DEVICE_TREE_MODEL = Path("/proc/device-tree/model")
DEFAULT_BITSTREAM = "dpu.bit"

# What vai_c_xir writes for DPUCZDX8G_ISA1_B4096, per Vitis AI version (3.x adds argmax, bit 30).
B4096_FINGERPRINTS = {"2.5": 0x101000016010407, "3.0": 0x101000056010407, "3.5": 0x101000056010407}
_UNKNOWN = "unknown here (not verified in the sources docs/TOOLCHAIN.md cites)"
VART_XCLBIN = "dpu.xclbin"  # the file /etc/vart.conf names after pynq_dpu's check_vart_config, in XCL_DST_PATH
XCL_DST_PATH = "/usr/lib"  # pynq_dpu/dpu.py@v2.5.0; read from pynq_dpu's module when it has one


@dataclass(frozen=True)
class BoardOverlay:
    """One board's prebuilt DPU-PYNQ overlay: DPU configuration, the fingerprints xmodels carry, its files."""

    name: str  # lower case, as the CLI and compile/ spell it
    title: str
    dpu: str  # DPU family
    size: str  # "B4096": peak ops per cycle
    cores: Optional[int]  # None: not recorded here
    clock_mhz: Optional[int]
    dsp_clock_mhz: Optional[int]
    fingerprints: Mapping[str, int] = field(hash=False)  # Vitis AI version -> what its vai_c_xir writes; {}: unknown
    model_strings: Tuple[str, ...] = ()  # lower-case substrings of /proc/device-tree/model that identify the board
    overlay: str = "DPU-PYNQ 2.5"
    overlay_vitis_ai: str = "2.5"
    bitstream: str = DEFAULT_BITSTREAM
    softmax_ip: bool = False

    @property
    def target(self) -> Optional[str]:
        """The DPU name in compiled xmodels (``dpu_name``), where known."""
        return f"{self.dpu}_ISA1_{self.size}" if self.size == "B4096" else None

    @property
    def xclbin(self) -> str:
        """The .xclbin pynq_dpu loads next to the bitstream."""
        return pynq_dpu_xclbin(self.bitstream).name

    def expected_fingerprint(self, vitis_ai: Optional[str] = None) -> int:
        """The fingerprint an xmodel needs on an overlay of ``vitis_ai`` (by default the prebuilt one's)."""
        version = vitis_ai or self.overlay_vitis_ai
        if not self.fingerprints:
            raise ConfigError(
                f"the {self.dpu} {self.size} fingerprint of {self.title} is {_UNKNOWN}; check a "
                f"compiled xmodel with `superpoint-dpu inspect` against the board's own overlay"
            )
        if version not in self.fingerprints:
            raise ConfigError(
                f"no known {self.dpu} {self.size} fingerprint for Vitis AI {version!r}; known "
                f"versions: {', '.join(self.fingerprints)}"
            )
        return self.fingerprints[version]

    def versions_of(self, fingerprint: int) -> List[str]:
        """The Vitis AI versions whose compiler writes ``fingerprint`` for this board's DPU."""
        return [v for v, fp in self.fingerprints.items() if fp == fingerprint]

    @property
    def dpu_label(self) -> str:
        """The DPU's full name where known ("DPUCZDX8G_ISA1_B4096"), else family and size."""
        return self.target or f"{self.dpu} {self.size}"

    @property
    def fingerprint_text(self) -> Dict[str, str]:
        """Version -> hex fingerprint, or a single "unknown here" entry."""
        if not self.fingerprints:
            return {"any": _UNKNOWN}
        return {v: f"0x{fp:x}" for v, fp in self.fingerprints.items()}


BOARDS: Dict[str, BoardOverlay] = {
    "kv260": BoardOverlay("kv260", "Kria KV260", "DPUCZDX8G", "B4096", 1, 300, 600, B4096_FINGERPRINTS, ("kv260",)),
    "kr260": BoardOverlay("kr260", "Kria KR260", "DPUCZDX8G", "B4096", 1, 300, 600, B4096_FINGERPRINTS, ("kr260",)),
    "zcu102": BoardOverlay("zcu102", "ZCU102", "DPUCZDX8G", "B4096", 2, None, None, B4096_FINGERPRINTS, ("zcu102",)),
    "zcu104": BoardOverlay("zcu104", "ZCU104", "DPUCZDX8G", "B4096", 2, None, None, B4096_FINGERPRINTS, ("zcu104",)),
    "ultra96": BoardOverlay("ultra96", "Ultra96", "DPUCZDX8G", "B1600", None, None, None, {}, ("ultra96",)),
}
_ALIASES = {"ultra96v1": "ultra96", "ultra96v2": "ultra96"}


def get_board(name: str) -> BoardOverlay:
    """The board called ``name`` ("KV260", "kv260", "Ultra96-V2", ...); ConfigError listing the known ones."""
    key = "".join(c for c in str(name).lower() if c.isalnum())
    board = BOARDS.get(_ALIASES.get(key, key))
    if board is None:
        raise ConfigError(f"unknown board {name!r}; supported boards: {', '.join(BOARDS)}")
    return board


def board_from_model_string(model: str) -> Optional[BoardOverlay]:
    """The board a /proc/device-tree/model string names, or None when it names none or several."""
    text = model.replace("\x00", " ").lower()
    found = [b for b in BOARDS.values() if any(s in text for s in b.model_strings)]
    return found[0] if len(found) == 1 else None


def detect_board() -> BoardOverlay:
    """$SUPERPOINT_DPU_BOARD, else the device tree's model string, else PYNQ's $BOARD; ConfigError otherwise."""
    override = os.environ.get(BOARD_ENV)
    if override:
        return get_board(override)
    model = _read_model_string()
    if model:
        board = board_from_model_string(model)
        if board is not None:
            return board
    pynq_board = os.environ.get(PYNQ_BOARD_ENV)
    if pynq_board:
        try:
            return get_board(pynq_board)
        except ConfigError:
            raise ConfigError(
                f"${PYNQ_BOARD_ENV} is {pynq_board!r}, which is not a supported board "
                f"({', '.join(BOARDS)}); set ${BOARD_ENV} to the board's name (Python: board=...)"
            ) from None
    seen = f"{DEVICE_TREE_MODEL} reads {model.strip(chr(0) + ' ')!r}" if model else f"{DEVICE_TREE_MODEL} is absent"
    raise ConfigError(
        f"cannot tell which board this is: {seen} and ${PYNQ_BOARD_ENV} is not set; set ${BOARD_ENV} to one of "
        f"{', '.join(BOARDS)} (Python: board=...)"
    )


def _read_model_string() -> str:
    try:
        return DEVICE_TREE_MODEL.read_bytes().decode("utf-8", errors="replace")
    except OSError:
        return ""


def pynq_dpu_xclbin(bitstream: PathLike) -> Path:
    """The .xclbin pynq_dpu 2.5 loads with ``bitstream``: same folder, ``basename.rstrip(".bit") + ".xclbin"``."""
    path = Path(bitstream)
    return path.parent / (path.name.rstrip(".bit") + ".xclbin")


@dataclass(frozen=True)
class OverlayFiles:
    """The board, and the bitstream and .xclbin load_overlay hands to pynq_dpu (found where ``source`` says)."""

    board: BoardOverlay
    bitstream: Path
    xclbin: Path
    source: str


def locate_overlay(
    board: Optional[str] = None, bitstream: Optional[PathLike] = None, pynq_dpu_dir: Optional[PathLike] = None
) -> OverlayFiles:
    """Find the bitstream (``bitstream``, else $SUPERPOINT_DPU_BITSTREAM, else ``pynq_dpu_dir``/dpu.bit) and
    its .xclbin, and check both exist; ``board`` defaults to the detected one."""
    spec = get_board(board) if board else detect_board()
    env = os.environ.get(BITSTREAM_ENV)
    if bitstream is not None:
        path, source = _resolve(Path(bitstream), pynq_dpu_dir), "the bitstream argument"
    elif env:
        path, source = _resolve(Path(env), pynq_dpu_dir), f"${BITSTREAM_ENV}"
    elif pynq_dpu_dir is not None:
        path, source = Path(pynq_dpu_dir) / spec.bitstream, "pynq_dpu's package folder"
    else:
        raise ConfigError(
            f"no bitstream: pass bitstream=..., set ${BITSTREAM_ENV}, or install the {spec.title} "
            f"overlay with `pip install pynq-dpu==2.5 --no-build-isolation` (it puts "
            f"{spec.bitstream} in pynq_dpu's package folder)"
        )
    if not path.is_file():
        raise ConfigError(
            f"bitstream {path} (from {source}) does not exist; reinstall the {spec.overlay} overlay "
            f"(`pip install pynq-dpu==2.5 --no-build-isolation` in the PYNQ venv), or point "
            f"${BITSTREAM_ENV} or bitstream=... at a .bit file"
        )
    if path.suffix != ".bit":
        raise ConfigError(
            f"bitstream {path} (from {source}) does not end in .bit; pynq_dpu's DpuOverlay takes the "
            ".bit file and finds the .xclbin next to it"
        )
    xclbin = pynq_dpu_xclbin(path)
    if not xclbin.is_file():
        naive = path.with_suffix(".xclbin")
        if naive != xclbin and naive.is_file():
            hint = (
                f"{naive.name} exists, but pynq_dpu strips the characters '.', 'b', 'i', 't' from the end of "
                f"{path.name!r} and so looks for {xclbin.name!r}: copy {naive.name} to {xclbin.name}, or "
                "rename both so the name before '.bit' does not end in one of those characters"
            )
        else:
            hint = f"put the .xclbin built with this bitstream there, named {xclbin.name}"
        raise ConfigError(
            f"bitstream {path} (from {source}) has no {xclbin} next to it, which pynq_dpu's DpuOverlay needs: {hint}"
        )
    return OverlayFiles(spec, path, xclbin, source)


def _resolve(path: Path, pynq_dpu_dir: Optional[PathLike]) -> Path:
    """As DpuOverlay does: the path as given (absolute or from the working directory), else in pynq_dpu's folder."""
    if path.is_file() or path.is_absolute() or pynq_dpu_dir is None:
        return path.absolute()
    inside = Path(pynq_dpu_dir) / path
    return inside if inside.is_file() else path.absolute()


def load_overlay(board: Optional[str] = None, bitstream: Optional[PathLike] = None):
    """Program the DPU overlay and return ``pynq_dpu.DpuOverlay``; see locate_overlay for how files are found.

    Raises MissingDependencyError without pynq_dpu (the ``board`` extra, only on the board) and ConfigError for
    an unknown or undetectable board or a missing bitstream or .xclbin.
    """
    if board:
        get_board(board)
    pynq_dpu = _import_pynq_dpu()
    module_file = getattr(pynq_dpu, "__file__", None)
    files = locate_overlay(board, bitstream, Path(module_file).parent if module_file else None)
    try:
        return pynq_dpu.DpuOverlay(str(files.bitstream))
    except (FileNotFoundError, ValueError) as exc:  # dpu.py@v2.5.0: no .bit, no .xclbin, no /usr/lib
        raise ConfigError(
            f"pynq_dpu could not program {files.bitstream} ({exc}); reinstall the {files.board.overlay}"
            f" overlay or point ${BITSTREAM_ENV} at a .bit with its .xclbin"
        ) from exc


def xclbin_for_vart(overlay) -> Optional[str]:
    """Make VART use the .xclbin of the bitstream ``overlay`` programmed; a note saying so, or None for dpu.bit.

    pynq_dpu copies ``<stem>.xclbin`` to /usr/lib under its own name, but its ``load_model`` always points
    /etc/vart.conf at /usr/lib/dpu.xclbin (dpu.py@v2.5.0), so a custom bitstream would run with the xclbin of the
    last dpu.bit. The custom one is copied there (atomically) before the model is loaded.
    """
    bitfile = getattr(overlay, "bitfile_name", None)
    if not bitfile:
        return None
    xclbin = pynq_dpu_xclbin(bitfile)
    if xclbin.name == VART_XCLBIN:
        return None
    module = sys.modules.get(type(overlay).__module__)
    target = Path(getattr(module, "XCL_DST_PATH", XCL_DST_PATH)) / VART_XCLBIN
    tmp = target.with_name(f".{VART_XCLBIN}.{os.getpid()}.tmp")
    try:
        shutil.copyfile(str(xclbin), str(tmp))
        os.replace(str(tmp), str(target))
    except OSError as exc:
        raise ConfigError(
            f"cannot put {xclbin.name} at {target} ({exc}), where /etc/vart.conf sends VART: run as "
            f"root (Jupyter on Kria-PYNQ does), or name the bitstream dpu.bit and its .xclbin "
            f"dpu.xclbin in a folder of their own"
        ) from exc
    return (
        f"custom bitstream {Path(bitfile).name}: its {xclbin.name} copied to {target}, the file /etc/vart.conf "
        f"names (pynq_dpu always points it there)"
    )


def _import_pynq_dpu():
    try:
        return require("pynq_dpu", "board")
    except MissingDependencyError as exc:
        raise MissingDependencyError(
            f"{exc}. On the board, inside the PYNQ venv (/usr/local/share/pynq-venv) that is "
            "`pip install pynq-dpu==2.5 --no-build-isolation`; pynq_dpu needs vart and a DPU, so on a PC use the "
            "emulation backend instead"
        ) from exc.__cause__


def manifest() -> List[dict]:
    """The board table as JSON-serialisable rows (fingerprints as hex, unknown values as None)."""
    return [
        {
            "board": b.name,
            "title": b.title,
            "dpu": b.dpu,
            "size": b.size,
            "target": b.target,
            "cores": b.cores,
            "clock_mhz": b.clock_mhz,
            "dsp_clock_mhz": b.dsp_clock_mhz,
            "fingerprints": b.fingerprint_text,
            "overlay": b.overlay,
            "overlay_vitis_ai": b.overlay_vitis_ai,
            "bitstream": b.bitstream,
            "xclbin": b.xclbin,
            "softmax_ip": b.softmax_ip,
        }
        for b in BOARDS.values()
    ]
