"""A fake of ``pynq_dpu`` 2.5 (DPU-PYNQ), built from ``pynq_dpu/dpu.py@v2.5.0`` (docs/TOOLCHAIN.md, "pynq_dpu 2.5").

What it mirrors:

- ``DpuOverlay(bitfile_name, dtbo=None, download=True, ignore_version=False, device=None)``: the bitstream is
  looked up as given, then in the package folder; neither -> ``FileNotFoundError("Cannot find ...")``.
- ``download()`` programs the PL and ``copy_xclbin()``: the .xclbin is the bitstream's folder plus
  ``basename.rstrip(".bit") + ".xclbin"`` (a strip of the characters '.', 'b', 'i', 't'); missing ->
  ``ValueError("File ... does not exist.")``; it is copied with ``cp -f`` into XCL_DST_PATH (/usr/lib) under
  its own name.
- ``load_model(model)``: ``check_vart_config()`` reads /etc/vart.conf (FileNotFoundError when absent) and
  always rewrites it to ``firmware: /usr/lib/dpu.xclbin``, so a bitstream not named dpu.bit runs with the old
  /usr/lib/dpu.xclbin; then the model as given, else in the overlay's folder (``ValueError``); then the
  ``.xmodel`` extension (``RuntimeError``); keeps ``self.graph``; a bare ``assert`` of exactly one DPU
  subgraph (CPU subgraphs are dropped); ``self.runner = vart.Runner.create_runner(subgraph, "run")``.

The board's files live under $FAKE_BOARD_ROOT (default: a fresh temporary folder per process): ``usr/lib`` and
``etc/vart.conf``, which starts out naming ``usr/lib/dpu.xclbin``. A fake bitstream whose text holds
``fingerprint=0x...`` programs a DPU of that fingerprint; any other programs FINGERPRINT.
"""

import os
import re
import shutil
import tempfile

import vart
import xir

__version__ = "2.5.0"
FINGERPRINT = 0x101000016010407  # DPUCZDX8G_ISA1_B4096 of the DPU-PYNQ 2.5 overlays
MODULE_PATH = os.path.dirname(os.path.realpath(__file__))
OVERLAY_PATH = MODULE_PATH
BOARD_ROOT = os.environ.get("FAKE_BOARD_ROOT") or tempfile.mkdtemp(prefix="fake-board-")
XCL_DST_PATH = os.path.join(BOARD_ROOT, "usr", "lib")
VART_CONF = os.path.join(BOARD_ROOT, "etc", "vart.conf")
loaded = []  # xmodels load_model was called with, for tests

os.makedirs(XCL_DST_PATH, exist_ok=True)
os.makedirs(os.path.dirname(VART_CONF), exist_ok=True)
if not os.path.isfile(VART_CONF):
    with open(VART_CONF, "w") as f:
        f.write("firmware: " + os.path.join(XCL_DST_PATH, "dpu.xclbin"))
vart.programmed["vart_conf"] = VART_CONF


def check_vart_config():
    with open(VART_CONF) as txt:
        previous = txt.readline()
        if os.path.join(XCL_DST_PATH, "dpu.xclbin") not in previous:
            print("/etc/vart.conf file was modified, replacing contents.")
    with open(VART_CONF, "w") as txt:
        txt.write("firmware: " + os.path.join(XCL_DST_PATH, "dpu.xclbin"))


def _fingerprint_of(bitstream: str) -> int:
    with open(bitstream, "rb") as f:
        found = re.search(rb"fingerprint=(0x[0-9a-fA-F]+)", f.read())
    return int(found.group(1), 16) if found else FINGERPRINT


class DpuOverlay:
    def __init__(self, bitfile_name, dtbo=None, download=True, ignore_version=False, device=None):
        if os.path.isfile(bitfile_name):
            abs_bitfile_name = bitfile_name
        elif os.path.isfile(os.path.join(OVERLAY_PATH, bitfile_name)):
            abs_bitfile_name = os.path.join(OVERLAY_PATH, bitfile_name)
        else:
            raise FileNotFoundError("Cannot find {}.".format(bitfile_name))
        self.bitfile_name = abs_bitfile_name
        self.overlay_dirname = os.path.dirname(self.bitfile_name)
        self.overlay_basename = os.path.basename(self.bitfile_name)
        self.runner = None
        self.graph = None
        if download:
            self.download()

    def download(self):
        vart.programmed.update(bitstream=self.bitfile_name, fingerprint=_fingerprint_of(self.bitfile_name))
        self.copy_xclbin()

    def copy_xclbin(self):
        abs_xclbin = self.overlay_dirname + "/" + self.overlay_basename.rstrip(".bit") + ".xclbin"
        if not os.path.isfile(abs_xclbin):
            raise ValueError("File {} does not exist.".format(abs_xclbin))
        if not os.path.isdir(XCL_DST_PATH):
            raise ValueError("Folder {} does not exist.".format(XCL_DST_PATH))
        shutil.copy(abs_xclbin, XCL_DST_PATH)
        vart.programmed["xclbin"] = abs_xclbin

    def load_model(self, model):
        check_vart_config()
        if os.path.isfile(model):
            abs_model = model
        elif os.path.isfile(self.overlay_dirname + "/" + model):
            abs_model = self.overlay_dirname + "/" + model
        else:
            raise ValueError("File {} does not exist.".format(model))
        if not os.path.isdir(XCL_DST_PATH):
            raise ValueError("Folder {} does not exist.".format(XCL_DST_PATH))
        if not model.endswith(".xmodel"):
            raise RuntimeError("Currently only xmodel files can be loaded.")
        loaded.append(model)
        self.graph = xir.Graph.deserialize(abs_model)
        root = self.graph.get_root_subgraph()
        children = [] if root.is_leaf else root.toposort_child_subgraph()
        subgraphs = [c for c in children if c.has_attr("device") and c.get_attr("device").upper() == "DPU"]
        assert len(subgraphs) == 1
        self.runner = vart.Runner.create_runner(subgraphs[0], "run")
