"""A fake of Xilinx's ``xir`` Python module (not on PyPI), enough for pynq_dpu and VART fakes.

Backed by superpoint_dpu's own xmodel reader. Behaves as docs/VITIS_AI_NOTES.md describes: a Graph whose root
subgraph has USER/DPU/CPU children with a ``device`` attribute.
"""
from superpoint_dpu.compile.xmodel import read_xmodel


class Subgraph:
    def __init__(self, model, node):
        self.model, self.node = model, node

    @property
    def is_leaf(self) -> bool:
        return not self.node.children

    def get_name(self) -> str:
        return self.node.name

    def has_attr(self, key: str) -> bool:
        return key in self.node.attrs

    def get_attr(self, key: str):
        if key not in self.node.attrs:
            raise RuntimeError(f"[XIR_UNREGISTERED_ATTR] subgraph {self.node.name} has no attribute {key}")
        return self.node.attrs[key]

    def toposort_child_subgraph(self):
        return [Subgraph(self.model, child) for child in self.node.children]


class Graph:
    def __init__(self, model):
        self.model = model

    @staticmethod
    def deserialize(path: str) -> "Graph":
        return Graph(read_xmodel(path))

    def get_root_subgraph(self) -> Subgraph:
        return Subgraph(self.model, self.model.root)
