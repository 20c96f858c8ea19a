"""Read-only index of an ONNX graph: its constant values, the producer and the consumers of each tensor. One index
for the quantisers (quantize/) and the integer emulation (runtime/integer_graph.py); onnx imports on first use."""

from typing import Dict, List, Tuple

import numpy as np


def constant_values(model) -> Dict[str, np.ndarray]:
    """The value of every initializer and every Constant node's output ("value" attribute), by tensor name."""
    from onnx import numpy_helper

    values = {t.name: numpy_helper.to_array(t) for t in model.graph.initializer}
    for node in model.graph.node:
        if node.op_type == "Constant":
            for attr in node.attribute:
                if attr.name == "value":
                    values[node.output[0]] = numpy_helper.to_array(attr.t)
    return values


def graph_index(model) -> Tuple[Dict[str, np.ndarray], Dict[str, object], Dict[str, List[object]]]:
    """(constant values, producer of each tensor, consumers of each tensor) of an ONNX graph."""
    producers = {o: n for n in model.graph.node for o in n.output}
    consumers: Dict[str, list] = {}
    for node in model.graph.node:
        for name in node.input:
            consumers.setdefault(name, []).append(node)
    return constant_values(model), producers, consumers
