"""Compiled-model side: the xmodel reader and inspector, arch files, the vai_c_xir wrapper.

Names are resolved lazily (PEP 562) so importing one submodule does not import the rest.
"""

from ..core.lazy import lazy_getattr

_API = {
    "read_xmodel": "xmodel",
    "parse_xmodel": "xmodel",
    "XModel": "xmodel",
    "XSubgraph": "xmodel",
    "XOp": "xmodel",
    "XTensor": "xmodel",
    "BOARDS": "inspect_xmodel",
    "Verdict": "inspect_xmodel",
    "deployment_verdict": "inspect_xmodel",
    "format_summary": "inspect_xmodel",
    "to_json": "inspect_xmodel",
    "compile_command": "vai_c",
    "compile_xmodel": "vai_c",
    "arch_path": "vai_c",
}
__all__ = sorted(_API)

__getattr__ = lazy_getattr(__name__, _API)
