"""A backend that replays another backend's outputs at an accelerator's pace, for the streaming benchmark.

On the board the DPU computes on its own hardware: while it runs frame n+1, the ARM cores are free
for the post-processing of frame n. The INT8 emulation on a PC cannot show this, because it computes
on the same CPU cores as the post-processing and is 100-1000x slower than the DPU, so the
post-processing is a negligible share of a frame and streaming has almost nothing to hide.
``PacedBackend`` puts the board's stage-time ratio back: each input's outputs are computed once by the
wrapped backend (the benchmark runs every frame once before it times), and every later ``run``
returns them after holding the call for a fixed stage time, sleeping with the GIL released as a
thread waiting on a DPU job does. The
post-processing, the pipeline and the streaming code that run on these outputs are the real ones.

It follows the backend contract (core/contract.py) like every other backend, so it lives with them; ``bench
softmax --pace`` and the tests of placement ``auto`` use it, the pipeline does not know it is paced.
"""

import time
from typing import Dict, Tuple

import numpy as np

from ..core.errors import ConfigError


def _key(x: np.ndarray) -> Tuple[Tuple[int, ...], bytes]:
    return x.shape, x.tobytes()  # the bytes themselves: an exact match, never a hash collision


class PacedBackend:
    """``inner``'s outputs for inputs seen before, returned ``stage_s`` seconds after the call began.

    A call on an input not seen before computes it with ``inner`` first and counts as a ``miss``;
    a call whose lookup took longer than ``stage_s`` counts as ``late``. A benchmark whose timed
    passes have misses or late calls did not run at the asked pace (it reports them).
    """

    def __init__(self, inner, stage_s: float):
        if not isinstance(stage_s, (int, float)) or not stage_s > 0:
            raise ConfigError(f"the paced stage time must be a positive number of seconds, got {stage_s!r}")
        self.inner = inner
        self.stage_s = float(stage_s)
        self.name = f"{inner.name} paced {1e3 * self.stage_s:g} ms"
        self.input = inner.input
        self.outputs = inner.outputs
        self.fixed_size = inner.fixed_size
        self.softmax = inner.softmax
        self.misses = 0
        self.late = 0
        self._cache: Dict[Tuple[Tuple[int, ...], bytes], Dict[str, np.ndarray]] = {}

    def reset_counters(self) -> None:
        self.misses = self.late = 0

    def run(self, x: np.ndarray) -> Dict[str, np.ndarray]:
        t0 = time.perf_counter()
        key = _key(x)
        out = self._cache.get(key)
        if out is None:
            self.misses += 1
            out = {}
            for role, value in self.inner.run(x).items():
                value = np.array(value, copy=True)
                value.setflags(write=False)  # replayed many times: the post-processing must not change it
                out[role] = value
            self._cache[key] = out
        remaining = self.stage_s - (time.perf_counter() - t0)
        if remaining > 0:
            time.sleep(remaining)
        else:
            self.late += 1
        return dict(out)


def paced_stage_s(pace, height: int, width: int, paper_table) -> float:
    """The stage time in seconds for ``--pace``: a number of milliseconds, or ``"paper"`` for the
    paper's DPU-softmax frame time at this size (1 / its FPS, Table II), the closest published figure
    to the DPU's own stage time (at 416x128 it is 17.07 ms against 16.86 ms of DPU inference, Table III)."""
    if pace == "paper":
        row = paper_table.get((height, width))
        if row is None:
            sizes = ", ".join(f"{h}x{w}" for h, w in sorted(paper_table))
            raise ConfigError(
                f"--pace paper knows the paper's sizes only ({sizes}), not {height}x{width}; "
                f"give the stage time in milliseconds instead (--pace 17)"
            )
        return 1.0 / row[2]
    try:
        ms = float(pace)
    except (TypeError, ValueError):
        raise ConfigError(f"--pace takes 'paper' or a stage time in milliseconds, got {pace!r}") from None
    if not ms > 0:
        raise ConfigError(f"--pace must be a positive number of milliseconds, got {pace!r}")
    return ms / 1e3
