"""The package's benchmarks keep running: each once with a tiny workload
(their figures are read by hand, not checked here)."""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys

import pytest

BENCH = pathlib.Path(__file__).resolve().parents[1] / "bench"
REPO = pathlib.Path(__file__).resolve().parents[3]


def run(script: str, *args: str) -> str:
    result = subprocess.run([sys.executable, str(BENCH / script), *args], capture_output=True, text=True,
                            timeout=300, env=dict(os.environ))
    assert result.returncode == 0, result.stdout + result.stderr
    return result.stdout


def test_recorder_bench():
    if not os.access(REPO / "build/release/tests/bench/recorder_rate", os.X_OK):
        pytest.fail("build/release/tests/bench/recorder_rate is missing (deploy/build.sh release)")
    out = run("recorder_bench.py", "--reps", "1", "--frames", "50")
    assert "ratio Python / C++:" in out


def test_gym_bench():
    if not os.access(REPO / "build/release/tests/bench/sim_bench", os.X_OK):
        pytest.fail("build/release/tests/bench/sim_bench is missing (deploy/build.sh release)")
    out = run("gym_bench.py", "--task", "classic", "--steps", "50", "--reps", "1")
    assert "metaadapt-sim is" in out and "faster" in out
