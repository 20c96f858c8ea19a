"""Placement ``auto``: the runtime times the first frames of a stream and picks the softmax placement.

While it probes (``PROBE_FRAMES`` frames of one size), every available placement post-processes each frame from
the same backend run, and the frame is reported with ``ps``. Then it decides from the medians:

- the streamed frame period of a placement is max(backend stage, its PS stage), since streaming overlaps the two
  (runtime/streaming.py); the backend stage includes the worker's preprocessing;
- ``ps-sparse`` (exact: the same keypoints as ``ps``) is taken when its period is within ``TOLERANCE`` of the
  fastest placement's, i.e. when the PS stage hides behind the backend or ps-sparse is the fastest anyway;
- otherwise the fastest placement whose mutual-nearest-neighbour matches between consecutive probe frames stay
  within ``TOLERANCE`` of ``ps``'s (a placement that changes the points is taken only if it keeps the matches).

A frame of another size starts a new probe. ``reason`` says what was chosen and why. Probed inside a stream, the
backend stage's time includes the worker's waits for the GIL while the PS stage holds it, which errs towards
``ps-sparse``, the exact choice.
"""

from dataclasses import dataclass, field
from statistics import median
from typing import Dict, List, Optional, Tuple

import numpy as np

from .matching import match_descriptors

PROBE_FRAMES = 5
TOLERANCE = 0.02


@dataclass
class _Sample:
    backend_s: float
    post_s: Dict[str, float]
    descriptors: Dict[str, Optional[np.ndarray]]


@dataclass
class AutoPlacement:
    """The probe-then-decide state of placement ``auto`` for one pipeline."""

    candidates: Tuple[str, ...]
    probe_frames: int = PROBE_FRAMES
    tolerance: float = TOLERANCE
    size: Optional[Tuple[int, int]] = None
    chosen: Optional[str] = None
    reason: str = ""
    _samples: List[_Sample] = field(default_factory=list)

    def placements(self, size: Tuple[int, int]) -> Tuple[str, ...]:
        """The placements to compute for a frame of ``size``: every candidate while probing, else the choice."""
        if size != self.size:
            self.size, self.chosen, self._samples = size, None, []
            self.reason = f"placement auto: probing {self.probe_frames} frames at {size[0]}x{size[1]}"
        return (self.chosen,) if self.chosen else self.candidates

    def record(self, backend_s: float, features) -> str:
        """Take one probed frame ({placement: Features}); the placement to report it with."""
        if self.chosen:
            return self.chosen
        post = {p: f.timings["softmax"] + f.timings["nms"] + f.timings["descriptors"] for p, f in features.items()}
        self._samples.append(_Sample(backend_s, post, {p: f.descriptors for p, f in features.items()}))
        if len(self._samples) >= self.probe_frames:
            self.chosen, self.reason = decide(self._samples, self.candidates, self.tolerance, self.size)
        return self.chosen or "ps"


def _matches_kept(samples: List[_Sample], placement: str) -> Optional[float]:
    """Matches between consecutive probe frames with ``placement``, as a fraction of ``ps``'s (None: unknown)."""
    ours = ref = 0
    for a, b in zip(samples, samples[1:]):
        if any(s.descriptors.get(p) is None for s in (a, b) for p in ("ps", placement)):
            return None
        ref += len(match_descriptors(a.descriptors["ps"], b.descriptors["ps"]))
        ours += len(match_descriptors(a.descriptors[placement], b.descriptors[placement]))
    return ours / ref if ref else None


def decide(
    samples: List[_Sample], candidates: Tuple[str, ...], tolerance: float, size: Tuple[int, int]
) -> Tuple[str, str]:
    """(placement, reason) from the probe samples (see the module docstring)."""
    backend = median(s.backend_s for s in samples)
    post = {p: median(s.post_s[p] for s in samples) for p in candidates}
    period = {p: max(backend, post[p]) for p in candidates}
    fastest = min(period.values())
    times = ", ".join(f"{p} {1e3 * post[p]:.2f} ms" for p in candidates)
    head = (
        f"placement auto at {size[0]}x{size[1]}, over {len(samples)} frames: backend stage "
        f"{1e3 * backend:.2f} ms, PS stage {times}"
    )
    if "ps-sparse" in period and period["ps-sparse"] <= fastest * (1.0 + tolerance):
        why = (
            "the PS stage hides behind the backend"
            if post["ps-sparse"] <= backend
            else f"its streamed period is within {100 * tolerance:g} % of the fastest placement's"
        )
        return "ps-sparse", f"{head}; chose ps-sparse (exact, the same points as ps): {why}"
    for p in sorted(candidates, key=lambda c: period[c]):
        kept = 1.0 if p in ("ps", "ps-sparse") else _matches_kept(samples, p)
        if kept is not None and kept >= 1.0 - tolerance:
            note = "exact" if p in ("ps", "ps-sparse") else f"keeps {100 * kept:.1f} % of ps's matches"
            return p, (
                f"{head}; chose {p}, the fastest streamed period ({1e3 * period[p]:.2f} ms) among the "
                f"placements within {100 * tolerance:g} % of ps's matches ({note})"
            )
    return "ps", f"{head}; chose ps: no faster placement keeps ps's matches"
