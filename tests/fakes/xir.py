"""A fake of Xilinx's ``xir`` Python module (not on PyPI), built from the real sources (docs/TOOLCHAIN.md,
"xir and VART on the board"), backed by superpoint_dpu's own xmodel reader.

What it mirrors, and from where (Vitis-AI tag v2.5, ``VART`` = ``src/Vitis-AI-Runtime/VART``):

- ``Graph.deserialize(path)`` -> a Graph that owns its subgraphs; ``get_root_subgraph()``,
  ``Subgraph.is_leaf``, ``toposort_child_subgraph()``, ``has_attr``/``get_attr``, ``get_name``
  (``VART/xir/src/python``; used by ``pynq_dpu/dpu.py@v2.5.0`` and ``examples/VART/resnet50_mt_py/resnet50.py@v2.5``).
- A Subgraph object keeps its Graph alive (the binding returns subgraphs with ``reference_internal``, see
  docs/TOOLCHAIN.md), so here it holds the Graph. What does not keep it alive is a VART runner made from it
  (tests/fakes/vart.py): once no Python object holds the Graph, the runner points into freed memory.
- ``get_attr`` of a missing key is ``UNI_LOG_CHECK(... XIR_UNREGISTERED_ATTR)``, a fatal abort, not an
  exception (``VART/xir/src/xir/tensor/tensor_imp.cpp@v2.5`` l. 123-127; the subgraph's is the same check):
  ``FakeAbort``, a BaseException that no ``except Exception`` catches. Call ``has_attr`` first.
"""

from superpoint_dpu.compile.xmodel import read_xmodel


class FakeAbort(BaseException):
    """What would kill the Python process on a board (LOG(FATAL), CHECK, a segfault)."""


def _missing(kind: str, name: str, key: str):
    raise FakeAbort(f"[XIR_UNREGISTERED_ATTR] {kind} {name}: Attrs doesn't contain attribute {key} (process aborts)")


class Tensor:
    """An xir.Tensor: ``name``, ``dims`` (NHWC), ``dtype``, ``has_attr``/``get_attr``, ``get_data_size``."""

    def __init__(self, xtensor):
        self.name = xtensor.name
        self.dims = list(xtensor.shape)
        self.dtype = "xint8"
        self._attrs = {} if xtensor.fix_point is None else {"fix_point": xtensor.fix_point}

    def has_attr(self, key: str) -> bool:
        return key in self._attrs

    def get_attr(self, key: str):
        if key not in self._attrs:
            _missing("tensor", self.name, key)
        return self._attrs[key]

    def get_data_size(self) -> int:
        size = 1
        for d in self.dims:
            size *= int(d)
        return size


class Subgraph:
    def __init__(self, graph, node):
        self._graph = graph  # reference_internal: the Graph lives at least as long as this object
        self.node = node

    @property
    def is_leaf(self) -> bool:
        return not self.node.children

    def get_name(self) -> str:
        return self.node.name

    def get_graph(self):
        return self._graph

    def has_attr(self, key: str) -> bool:
        return key in self.node.attrs

    def get_attr(self, key: str):
        if key not in self.node.attrs:
            _missing("subgraph", self.node.name, key)
        return self.node.attrs[key]

    def toposort_child_subgraph(self):
        return [Subgraph(self._graph, child) for child in self.node.children]

    def get_input_tensors(self):
        return [Tensor(t) for t in self.node.inputs]

    def get_output_tensors(self):
        return [Tensor(t) for t in self.node.outputs]


class Graph:
    def __init__(self, model):
        self.model = model

    @staticmethod
    def deserialize(path: str) -> "Graph":
        return Graph(read_xmodel(path))

    def get_name(self) -> str:
        return self.model.graph_name

    def get_root_subgraph(self) -> Subgraph:
        return Subgraph(self, self.model.root)
