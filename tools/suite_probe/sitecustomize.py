"""How much of a test-suite run the INT8 emulation takes, in every process of it (pytest, CLI subprocesses,
notebook kernels): a ``sitecustomize`` that Python loads at start-up wherever this folder is on PYTHONPATH.

It wraps ``EmulationBackend.__init__`` and ``.run`` when the module is first imported, adds up their seconds per
process (and per test, from PYTEST_CURRENT_TEST), and appends them to $EMU_PROBE_LOG at exit. With
$EMU_PROBE_ARITH=float, backends built without an explicit ``arithmetic`` take the float path, so that one suite
can be timed both ways (docs/EMULATION.md, "The test suite before and after")::

    PYTHONPATH=tools/suite_probe EMU_PROBE_LOG=/tmp/int.log python -m pytest -q
    PYTHONPATH=tools/suite_probe EMU_PROBE_LOG=/tmp/flt.log EMU_PROBE_ARITH=float python -m pytest -q
    python tools/suite_probe/sitecustomize.py /tmp/int.log /tmp/flt.log

Without $EMU_PROBE_LOG it does nothing. A measuring tool, not part of the package.
"""

import atexit
import importlib.abc
import importlib.util
import os
import sys
import time

MODULE = "superpoint_dpu.runtime.emulation"
LOG = os.environ.get("EMU_PROBE_LOG")
FORCE = os.environ.get("EMU_PROBE_ARITH")
TOTAL = {"builds": 0, "build": 0.0, "runs": 0, "run": 0.0}
PER_TEST = {}


def _patch(module):
    cls = module.EmulationBackend
    init, run = cls.__init__, cls.run

    def timed_init(self, *args, **kwargs):
        if FORCE and len(args) < 4 and "arithmetic" not in kwargs and kwargs.get("rounding", "dpu") == "dpu":
            kwargs["arithmetic"] = FORCE
        t0 = time.perf_counter()
        try:
            return init(self, *args, **kwargs)
        finally:
            TOTAL["build"] += time.perf_counter() - t0
            TOTAL["builds"] += 1

    def timed_run(self, *args, **kwargs):
        t0 = time.perf_counter()
        try:
            return run(self, *args, **kwargs)
        finally:
            spent = time.perf_counter() - t0
            TOTAL["run"] += spent
            TOTAL["runs"] += 1
            seen = PER_TEST.setdefault(os.environ.get("PYTEST_CURRENT_TEST", "-").split(" ")[0], [0, 0.0])
            seen[0] += 1
            seen[1] += spent

    cls.__init__, cls.run = timed_init, timed_run


class _Loader(importlib.abc.Loader):
    def __init__(self, inner):
        self.inner = inner

    def create_module(self, spec):
        return self.inner.create_module(spec)

    def exec_module(self, module):
        self.inner.exec_module(module)
        _patch(module)


class _Finder(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name != MODULE:
            return None
        sys.meta_path.remove(self)
        try:
            spec = importlib.util.find_spec(name)
        finally:
            sys.meta_path.insert(0, self)
        if spec is not None and spec.loader is not None:
            spec.loader = _Loader(spec.loader)
        return spec


def _write():
    if not (TOTAL["builds"] or TOTAL["runs"]):
        return
    lines = [f"{os.getpid()} {TOTAL['builds']} {TOTAL['build']:.3f} {TOTAL['runs']} {TOTAL['run']:.3f}"]
    lines += [f"  {n} {s:.3f} {test}" for test, (n, s) in sorted(PER_TEST.items(), key=lambda kv: -kv[1][1])]
    with open(LOG, "a") as handle:
        handle.write("\n".join(lines) + "\n")


def summary(path: str) -> str:
    """One line: processes, builds and their seconds, runs and their seconds, summed over a log."""
    rows = [line.split() for line in open(path) if line[:1].isdigit()]
    builds, build = sum(int(r[1]) for r in rows), sum(float(r[2]) for r in rows)
    runs, run = sum(int(r[3]) for r in rows), sum(float(r[4]) for r in rows)
    return f"{path}: {len(rows)} processes, {builds} builds {build:.1f} s, {runs} runs {run:.1f} s, {build + run:.1f} s"


if LOG and __name__ != "__main__":
    sys.meta_path.insert(0, _Finder())
    atexit.register(_write)

if __name__ == "__main__":
    for log in sys.argv[1:]:
        print(summary(log))
