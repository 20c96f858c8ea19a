"""PacedBackend (runtime/paced.py): another backend's outputs replayed at a fixed stage time. numpy only."""

import numpy as np
import pytest

from superpoint_dpu.core.errors import ConfigError
from superpoint_dpu.evaluation.softmax_bench import PAPER_TABLE_II
from superpoint_dpu.runtime.paced import PacedBackend, paced_stage_s


def test_paced_backend_counts_misses_and_late_calls_and_keeps_outputs_read_only():
    calls = []

    class Inner:
        name = "inner"
        input, outputs, fixed_size, softmax = "in", {"semi": "s"}, (8, 8), None

        def run(self, x):
            calls.append(x.sum())
            return {"semi": x * 2}

    paced = PacedBackend(Inner(), 0.001)
    x = np.ones((1, 8, 8, 1), np.int8)
    first, second = paced.run(x), paced.run(x.copy())
    assert len(calls) == 1 and paced.misses == 1 and np.array_equal(first["semi"], second["semi"])
    with pytest.raises(ValueError):
        second["semi"][0, 0, 0, 0] = 5
    assert paced.name == "inner paced 1 ms" and paced.fixed_size == (8, 8)
    slow = PacedBackend(Inner(), 1e-9)
    slow.run(x)
    slow.run(x)
    assert slow.late >= 1
    assert paced_stage_s("paper", 128, 416, PAPER_TABLE_II) == pytest.approx(1 / 58.6)
    assert paced_stage_s("17", 1, 1, PAPER_TABLE_II) == pytest.approx(0.017)
    for bad, message in (("fast", "paper' or a stage time"), ("-3", "positive"), ("0", "positive")):
        with pytest.raises(ConfigError, match=message):
            paced_stage_s(bad, 128, 416, PAPER_TABLE_II)
    with pytest.raises(ConfigError, match="paper's sizes only"):
        paced_stage_s("paper", 100, 100, PAPER_TABLE_II)
    with pytest.raises(ConfigError, match="positive number of seconds"):
        PacedBackend(Inner(), 0)
