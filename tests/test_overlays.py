"""The board manifest, board detection, and load_overlay against a fake pynq_dpu.

pynq_dpu exists only on the board, so a stand-in module goes into sys.modules: its DpuOverlay records the
bitstream it is given, and its package folder is a temporary one holding dpu.bit and dpu.xclbin as
``pip install pynq-dpu`` leaves them.
"""

import sys
import types
from pathlib import Path

import pytest

from superpoint_dpu.compile.inspect_xmodel import BOARDS as COMPILE_BOARDS
from superpoint_dpu.core.errors import ConfigError, MissingDependencyError
from superpoint_dpu.overlays import boards
from superpoint_dpu.overlays.boards import (
    B4096_FINGERPRINTS,
    BITSTREAM_ENV,
    BOARD_ENV,
    BOARDS,
    PYNQ_BOARD_ENV,
    detect_board,
    get_board,
    load_overlay,
    locate_overlay,
    manifest,
    pynq_dpu_xclbin,
)


class FakeDpuOverlay:
    created = []

    def __init__(self, bitfile_name):
        self.bitfile_name = bitfile_name
        FakeDpuOverlay.created.append(bitfile_name)


@pytest.fixture
def clean_env(monkeypatch, tmp_path):
    """No board or bitstream from the environment, and no device tree."""
    for name in (BOARD_ENV, BITSTREAM_ENV, PYNQ_BOARD_ENV):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setattr(boards, "DEVICE_TREE_MODEL", tmp_path / "no_device_tree" / "model")
    return monkeypatch


def set_model(monkeypatch, tmp_path, text: bytes) -> None:
    path = tmp_path / "device-tree-model"
    path.write_bytes(text)
    monkeypatch.setattr(boards, "DEVICE_TREE_MODEL", path)


@pytest.fixture
def pynq_dpu(clean_env, tmp_path):
    """A fake pynq_dpu whose package folder holds the prebuilt dpu.bit and dpu.xclbin."""
    package = tmp_path / "site-packages" / "pynq_dpu"
    package.mkdir(parents=True)
    (package / "__init__.py").write_text("")
    (package / "dpu.bit").write_bytes(b"bit")
    (package / "dpu.xclbin").write_bytes(b"xclbin")
    module = types.ModuleType("pynq_dpu")
    module.__file__ = str(package / "__init__.py")
    module.DpuOverlay = FakeDpuOverlay
    FakeDpuOverlay.created = []
    clean_env.setitem(sys.modules, "pynq_dpu", module)
    return package


# ---------------------------------------------------------------------------------------------------------------
# The manifest


def test_the_manifest_states_what_the_notes_state():
    assert list(BOARDS) == ["kv260", "kr260", "zcu102", "zcu104", "ultra96"]
    for name in ("kv260", "kr260"):
        b = BOARDS[name]
        assert (b.size, b.cores, b.clock_mhz, b.dsp_clock_mhz) == ("B4096", 1, 300, 600)
    for name in ("zcu102", "zcu104"):
        assert (BOARDS[name].size, BOARDS[name].cores) == ("B4096", 2)
    ultra96 = BOARDS["ultra96"]
    assert ultra96.size == "B1600" and ultra96.cores is None and ultra96.target is None
    assert all(b.dpu == "DPUCZDX8G" and not b.softmax_ip for b in BOARDS.values())
    assert all(
        (b.overlay, b.overlay_vitis_ai, b.bitstream, b.xclbin) == ("DPU-PYNQ 2.5", "2.5", "dpu.bit", "dpu.xclbin")
        for b in BOARDS.values()
    )


def test_the_compile_side_uses_this_one_board_table():
    assert COMPILE_BOARDS is BOARDS
    for name in ("kv260", "kr260", "zcu102", "zcu104"):
        board = BOARDS[name]
        assert dict(board.fingerprints) == B4096_FINGERPRINTS
        assert board.expected_fingerprint() == 0x101000016010407
        assert board.expected_fingerprint("3.0") == board.expected_fingerprint("3.5") == 0x101000056010407
        assert board.target == board.dpu_label == "DPUCZDX8G_ISA1_B4096"
        assert board.versions_of(0x101000056010407) == ["3.0", "3.5"]


def test_the_b1600_fingerprint_is_unknown_rather_than_invented():
    with pytest.raises(ConfigError, match="B1600 fingerprint of Ultra96 is unknown here"):
        BOARDS["ultra96"].expected_fingerprint()
    with pytest.raises(ConfigError, match=r"Vitis AI '1\.4'"):
        BOARDS["kv260"].expected_fingerprint("1.4")
    rows = {row["board"]: row for row in manifest()}
    assert rows["ultra96"]["fingerprints"] == {
        "any": "unknown here (not verified in the sources docs/TOOLCHAIN.md cites)"
    }
    assert rows["kv260"]["fingerprints"] == {
        "2.5": "0x101000016010407",
        "3.0": "0x101000056010407",
        "3.5": "0x101000056010407",
    }


def test_board_names():
    assert get_board("KV260") is BOARDS["kv260"] and get_board("Ultra96-V2") is BOARDS["ultra96"]
    with pytest.raises(ConfigError, match="unknown board 'pynq-z2'; supported boards: kv260, kr260"):
        get_board("pynq-z2")


@pytest.mark.parametrize(
    "bitstream,xclbin",
    [
        ("dpu.bit", "dpu.xclbin"),
        ("my_kit.bit", "my_k.xclbin"),
        ("/o/superpoint.bit", "/o/superpoin.xclbin"),
        ("/o/kv260_b4096.bit", "/o/kv260_b4096.xclbin"),
        ("/o/habit.bit", "/o/ha.xclbin"),
    ],
)
def test_the_xclbin_name_follows_pynq_dpus_character_strip(bitstream, xclbin):
    assert pynq_dpu_xclbin(bitstream) == Path(xclbin)


# ---------------------------------------------------------------------------------------------------------------
# Board detection


@pytest.mark.parametrize(
    "model,board",
    [
        (b"Xilinx Kria KV260 Starter Kit\x00", "kv260"),
        (b"ZynqMP KR260 revB\x00", "kr260"),
        (b"ZynqMP ZCU104 RevC\x00", "zcu104"),
        (b"ZynqMP ZCU102 Rev1.0\x00", "zcu102"),
        (b"Avnet Ultra96-V2 Rev1\x00", "ultra96"),
    ],
)
def test_the_board_is_detected_from_the_device_tree(clean_env, tmp_path, model, board):
    set_model(clean_env, tmp_path, model)
    assert detect_board() is BOARDS[board]


def test_the_environment_overrides_and_completes_the_device_tree(clean_env, tmp_path):
    set_model(clean_env, tmp_path, b"Xilinx Kria KV260 Starter Kit\x00")
    clean_env.setenv(BOARD_ENV, "zcu104")
    assert detect_board() is BOARDS["zcu104"]
    clean_env.delenv(BOARD_ENV)
    set_model(clean_env, tmp_path, b"ZynqMP SMK-K26 Rev1/B/A\x00")
    clean_env.setenv(PYNQ_BOARD_ENV, "KR260")
    assert detect_board() is BOARDS["kr260"]


def test_an_unknown_board_is_refused_with_what_was_seen(clean_env, tmp_path):
    set_model(clean_env, tmp_path, b"ZynqMP SMK-K26 Rev1/B/A\x00")
    with pytest.raises(
        ConfigError, match=r"reads 'ZynqMP SMK-K26 Rev1/B/A' and \$BOARD is not set; set \$SUPERPOINT_DPU_BOARD"
    ):
        detect_board()
    clean_env.setenv(PYNQ_BOARD_ENV, "Pynq-Z2")
    with pytest.raises(ConfigError, match=r"\$BOARD is 'Pynq-Z2', which is not a supported board"):
        detect_board()


def test_no_device_tree_and_no_environment(clean_env):
    with pytest.raises(ConfigError, match=r"model is absent and \$BOARD is not set.*SUPERPOINT_DPU_BOARD"):
        detect_board()


# ---------------------------------------------------------------------------------------------------------------
# load_overlay with a fake pynq_dpu


def test_the_prebuilt_overlay_is_loaded_from_pynq_dpus_folder(pynq_dpu, tmp_path, clean_env):
    set_model(clean_env, tmp_path, b"Xilinx Kria KV260 Starter Kit\x00")
    overlay = load_overlay()
    assert isinstance(overlay, FakeDpuOverlay)
    assert FakeDpuOverlay.created == [str(pynq_dpu / "dpu.bit")]


def test_a_named_board_needs_no_detection(pynq_dpu):
    load_overlay("kr260")
    assert FakeDpuOverlay.created == [str(pynq_dpu / "dpu.bit")]
    files = locate_overlay("kr260", pynq_dpu_dir=pynq_dpu)
    assert (files.board.name, files.xclbin, files.source) == (
        "kr260",
        pynq_dpu / "dpu.xclbin",
        "pynq_dpu's package folder",
    )


def test_a_custom_bitstream_from_the_argument_or_the_environment(pynq_dpu, tmp_path, clean_env):
    custom = tmp_path / "custom"
    custom.mkdir()
    (custom / "softmax.bit").write_bytes(b"bit")
    (custom / "softmax.xclbin").write_bytes(b"xclbin")
    load_overlay("zcu104", custom / "softmax.bit")
    clean_env.setenv(BITSTREAM_ENV, str(custom / "softmax.bit"))
    load_overlay("zcu104")
    assert FakeDpuOverlay.created == [str(custom / "softmax.bit")] * 2
    assert locate_overlay("zcu104").source == "$SUPERPOINT_DPU_BITSTREAM"


def test_a_relative_name_is_looked_up_like_dpu_overlay_does(pynq_dpu, tmp_path, clean_env):
    clean_env.chdir(tmp_path)
    load_overlay("kv260", "dpu.bit")
    (tmp_path / "dpu.bit").write_bytes(b"local")
    (tmp_path / "dpu.xclbin").write_bytes(b"local")
    load_overlay("kv260", "dpu.bit")
    assert FakeDpuOverlay.created == [str(pynq_dpu / "dpu.bit"), str(tmp_path / "dpu.bit")]


def test_the_xclbin_quirk_is_explained(pynq_dpu, tmp_path):
    (tmp_path / "my_kit.bit").write_bytes(b"bit")
    (tmp_path / "my_kit.xclbin").write_bytes(b"xclbin")
    with pytest.raises(ConfigError, match=r"looks for 'my_k\.xclbin': copy my_kit\.xclbin to my_k\.xclbin"):
        load_overlay("kv260", tmp_path / "my_kit.bit")
    (tmp_path / "my_k.xclbin").write_bytes(b"xclbin")
    load_overlay("kv260", tmp_path / "my_kit.bit")
    assert FakeDpuOverlay.created == [str(tmp_path / "my_kit.bit")]


def test_missing_files_are_refused_before_pynq_dpu_sees_them(pynq_dpu, tmp_path):
    with pytest.raises(ConfigError, match=r"bitstream .*nowhere\.bit \(from the bitstream argument\) does not exist"):
        load_overlay("kv260", tmp_path / "nowhere.bit")
    (pynq_dpu / "dpu.xclbin").unlink()
    with pytest.raises(ConfigError, match=r"has no .*dpu\.xclbin next to it.*named dpu\.xclbin"):
        load_overlay("kv260")
    (tmp_path / "overlay.xsa").write_bytes(b"xsa")
    with pytest.raises(ConfigError, match=r"does not end in \.bit"):
        load_overlay("kv260", tmp_path / "overlay.xsa")
    assert FakeDpuOverlay.created == []


def test_an_unknown_board_is_refused_before_importing_pynq_dpu(clean_env):
    clean_env.setitem(sys.modules, "pynq_dpu", None)
    with pytest.raises(ConfigError, match="unknown board 'kv26'"):
        load_overlay("kv26")


def test_without_pynq_dpu_the_error_names_the_board_extra(clean_env):
    clean_env.setitem(sys.modules, "pynq_dpu", None)  # makes `import pynq_dpu` raise ImportError
    with pytest.raises(MissingDependencyError) as info:
        load_overlay()
    text = str(info.value)
    assert "superpoint-dpu[board]" in text and "pip install pynq-dpu==2.5 --no-build-isolation" in text
    assert isinstance(info.value, ImportError)


def test_the_board_modules_import_only_the_standard_library():
    from conftest import heavy_imports

    assert (
        heavy_imports(
            ["superpoint_dpu.overlays.boards"], ("numpy", "cv2", "google.protobuf", "torch", "pynq", "pynq_dpu")
        )
        == []
    )
