"""The package's benchmarks keep running: each once with a tiny workload
(their figures are read by hand, not checked here)."""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys

import pytest

BENCH = pathlib.Path(__file__).resolve().parents[1] / "bench"


def build_dir() -> pathlib.Path:
    """The C++ build tree: $METAADAPT_BUILD, else the one $METAADAPT_SERVER
    (set by conftest.py) was built in: <build>/server/metaadapt-server."""
    if os.environ.get("METAADAPT_BUILD"):
        return pathlib.Path(os.environ["METAADAPT_BUILD"])
    return pathlib.Path(os.environ["METAADAPT_SERVER"]).resolve().parents[1]


def run(script: str, *args: str) -> str:
    result = subprocess.run([sys.executable, str(BENCH / script), *args], capture_output=True, text=True,
                            timeout=300, env=dict(os.environ))
    assert result.returncode == 0, result.stdout + result.stderr
    return result.stdout


def test_recorder_bench():
    build = build_dir()
    if not os.access(build / "tests/bench/recorder_rate", os.X_OK):
        pytest.fail(f"{build}/tests/bench/recorder_rate is missing (deploy/build.sh release)")
    out = run("recorder_bench.py", "--reps", "1", "--frames", "50", "--build", str(build))
    assert "ratio Python / C++:" in out


def test_gym_bench():
    sim_bench = build_dir() / "tests/bench/sim_bench"
    if not os.access(sim_bench, os.X_OK):
        pytest.fail(f"{sim_bench} is missing (deploy/build.sh release)")
    out = run("gym_bench.py", "--task", "classic", "--steps", "50", "--reps", "1", "--sim_bench", str(sim_bench))
    assert "metaadapt-sim is" in out and "faster" in out
