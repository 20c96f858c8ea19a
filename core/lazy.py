"""PEP 562 lazy exports for package __init__ files: a name is imported from its module on first use,
so importing one submodule (on the board, in the Vitis AI docker) pulls in nothing else."""

import importlib


def lazy_getattr(package: str, api: dict):
    """A module-level ``__getattr__`` resolving ``api`` ({name: submodule relative to package})."""

    def __getattr__(name):
        if name in api:
            return getattr(importlib.import_module("." + api[name], package), name)
        raise AttributeError("module {!r} has no attribute {!r}".format(package, name))

    return __getattr__
