"""tools/suite_probe: the emulation's seconds in every process of a suite run, and the float switch."""

import os
import subprocess
import sys
from pathlib import Path

from conftest import INT8_SIZE

PROBE = Path(__file__).resolve().parents[1] / "tools" / "suite_probe"

SCRIPT = f"""
import numpy as np
from superpoint_dpu.runtime.emulation import EmulationBackend
backend = EmulationBackend(MODEL)
for _ in range(3):
    backend.run(np.zeros((1, {INT8_SIZE[0]}, {INT8_SIZE[1]}, 1), np.int8))
explicit = EmulationBackend(MODEL, arithmetic="integer")
print(backend.arithmetic, explicit.arithmetic)
"""


def _run(int8_model, log, **env):
    settings = {**os.environ, "EMU_PROBE_LOG": str(log), **env}
    settings["PYTHONPATH"] = os.pathsep.join(filter(None, [str(PROBE), os.environ.get("PYTHONPATH")]))
    script = SCRIPT.replace("MODEL", repr(str(int8_model.model)))
    done = subprocess.run([sys.executable, "-c", script], env=settings, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    return done.stdout.split()


def test_the_probe_counts_builds_and_runs_and_can_force_the_float_path(int8_model, tmp_path):
    log = tmp_path / "probe.log"
    assert _run(int8_model, log) == ["integer", "integer"]
    assert _run(int8_model, log, EMU_PROBE_ARITH="float") == ["float", "integer"]  # an explicit choice stays
    rows = [line.split() for line in log.read_text().splitlines() if line[:1].isdigit()]
    assert [(r[1], r[3]) for r in rows] == [("2", "3"), ("2", "3")]
    assert all(float(r[2]) > 0 and float(r[4]) > 0 for r in rows)
    summary = subprocess.run(
        [sys.executable, str(PROBE / "sitecustomize.py"), str(log)], capture_output=True, text=True, check=True
    ).stdout
    assert "2 processes, 4 builds" in summary and "6 runs" in summary


def test_without_a_log_the_probe_does_nothing(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(PROBE)}
    env.pop("EMU_PROBE_LOG", None)
    code = "import sys; print(any(type(f).__name__ == '_Finder' for f in sys.meta_path))"
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "False"
