"""A fake of ``pynq_dpu`` 2.5 (DPU-PYNQ) that behaves as docs/VITIS_AI_NOTES.md describes.

``DpuOverlay(bitfile)`` needs the bitstream and the .xclbin that pynq_dpu derives from its name
(``basename.rstrip(".bit")``); it "programs" a DPU whose fingerprint is ``FINGERPRINT`` (the KV260 DPU-PYNQ 2.5
overlay's unless a test changes it). ``load_model`` requires the .xmodel extension, takes the root's DPU children,
asserts there is exactly one (a bare AssertionError), silently drops CPU subgraphs, and creates ``runner``.
"""
import os

import vart
import xir

FINGERPRINT = 0x101000016010407
loaded = []  # xmodels load_model was called with, for tests


class DpuOverlay:
    def __init__(self, bitfile_name: str, download: bool = True):
        if not os.path.isfile(bitfile_name):
            bitfile_name = os.path.join(os.path.dirname(__file__), bitfile_name)
        base = os.path.basename(bitfile_name).rstrip(".bit")
        xclbin = os.path.join(os.path.dirname(bitfile_name), base + ".xclbin")
        if not os.path.isfile(bitfile_name) or not os.path.isfile(xclbin):
            raise IOError(f"{bitfile_name} or {xclbin} does not exist")
        self.bitfile_name = bitfile_name
        self.runner = None
        vart.overlay_fingerprint = FINGERPRINT

    def load_model(self, model: str) -> None:
        if not model.endswith(".xmodel"):
            raise RuntimeError("Currently only supporting .xmodel files.")
        loaded.append(model)
        root = xir.Graph.deserialize(model).get_root_subgraph()
        children = [] if root.is_leaf else root.toposort_child_subgraph()
        subgraphs = [c for c in children if c.has_attr("device") and c.get_attr("device").upper() == "DPU"]
        assert len(subgraphs) == 1
        self.runner = vart.Runner.create_runner(subgraphs[0], "run")
