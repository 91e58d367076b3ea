"""The experiment runner's protocol on Gymnasium's CarRacing: metaadapt-sim
experiment --simulator=gymnasium-car-racing runs the tiny configuration
(client/sim/experiments/tiny.textproto, the C++ simulator's integration
scale) through metaadapt-gym serve against a real server, and its
artifacts are checked as tests/sim/experiment_test.cc checks the C++
simulator's. About two minutes."""

from __future__ import annotations

import collections
import csv
import os
import pathlib
import subprocess
import sys

import pytest

import metaadapt
from metaadapt.testing import ServerProcess

REPO = pathlib.Path(__file__).resolve().parents[3]
SIM = REPO / "build/release/client/sim/metaadapt-sim"
GYM = pathlib.Path(sys.executable).parent / "metaadapt-gym"  # the venv's entry point
TINY = REPO / "client/sim/experiments/tiny.textproto"


def read_csv(path: pathlib.Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def run_experiment(server: ServerProcess, out: pathlib.Path, *extra: str) -> subprocess.CompletedProcess[str]:
    if not os.access(SIM, os.X_OK):
        pytest.fail(f"no {SIM} (deploy/build.sh release)")
    return subprocess.run([str(SIM), "experiment", f"--server={server.target}", f"--config={TINY}",
                           f"--results={out}", "--simulator=gymnasium-car-racing", *extra],
                          capture_output=True, text=True, timeout=900)


def test_the_tiny_protocol_runs_on_gymnasium_and_writes_every_artifact(tmp_path):
    with ServerProcess(tmp_path) as server:
        out = tmp_path / "results"
        run = run_experiment(server, out, f"--gym_command={GYM}")
        assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
        assert "done in" in run.stdout

        results_md = (out / "results.md").read_text()
        assert "simulator gymnasium-car-racing" in results_md
        assert "## Table I" in results_md

        # Every evaluation cell (seed, arm, trials) is an accuracy in [0, 1].
        results = read_csv(out / "results.csv")
        cells = set()
        for row in results:
            if row["table"] == "evaluation" and row["metric"] == "accuracy":
                assert 0.0 <= float(row["value"]) <= 1.0
                cells.add((row["seed"], row["task"], row["arm"], row["trials"]))
        for seed in ("1", "2"):
            for arm in ("dagger", "finetune", "weighted-paper"):
                for trials in ("0", "1", "2"):
                    assert (seed, "night", arm, trials) in cells

        # episodes.csv: each phase's episodes, as many as the config asks for
        # (2 seeds, 2 train tasks, 1 expert episode and 1 DAgger round each,
        # 3 arms of 2 trials, 2 evaluation episodes per point).
        episodes = read_csv(out / "episodes.csv")
        per_phase = collections.Counter(e["phase"] for e in episodes)
        assert per_phase["expert"] == 2 * 2
        assert per_phase["dagger"] == 2 * 2
        assert per_phase["test_frames"] == 2
        assert per_phase["trial"] == 2 * 3 * 2
        assert per_phase["evaluation"] == 2 * (1 + 3 * 2) * 2
        assert per_phase["self_trial"] == 2 * 2
        for e in episodes:
            assert 0 < int(e["steps"]) <= 120
            assert 0.0 <= float(e["progress"]) <= 1.0

        # The recorded episodes are on the server, whole, with CarRacing's
        # 96 x 96 frames; the trials carry the supervisor's override events.
        with metaadapt.Client(server.target) as client:
            recorded = [e for e in episodes if e["episode_id"]]
            assert recorded and any(int(e["overrides"]) > 0 for e in recorded)
            for e in recorded:
                stored = client.get_episode(e["episode_id"], include_overrides=True)
                assert stored.episode.step_count == int(e["steps"])
                # Each takeover is a START and its END (at the episode's end
                # if the expert still drove).
                assert len(stored.overrides) == 2 * int(e["overrides"]), e
            first = next(client.read_steps(recorded[0]["episode_id"], limit=1))
            assert (first.observation.image.width, first.observation.image.height) == (96, 96)
            labels = client.get_task("tiny.s1.classic").labels
            assert labels["simulator"].startswith("gymnasium")

        # weights.csv: P after each trial of the weighted arm sums to 1.
        mass: dict[str, float] = collections.defaultdict(float)
        for row in read_csv(out / "weights.csv"):
            mass[row["trial"]] += float(row["P"])
        assert len(mass) == 2 and all(abs(m - 1.0) < 1e-3 for m in mass.values())
        # The plots (experiment_plots.py) are PNGs.
        pngs = list(out.glob("*.png"))
        assert pngs and all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)


def test_a_missing_bridge_is_named(tmp_path):
    with ServerProcess(tmp_path) as server:
        run = run_experiment(server, tmp_path / "results", f"--gym_command={tmp_path}/no-such-gym")
    assert run.returncode != 0
    assert "metaadapt-gym" in run.stderr + run.stdout and "no-such-gym" in run.stderr + run.stdout


def test_an_unknown_simulator_is_named(tmp_path):
    with ServerProcess(tmp_path) as server:
        run = run_experiment(server, tmp_path / "results", "--simulator=atari")
    assert run.returncode != 0
    assert "simulator: 'atari' is not known" in run.stderr + run.stdout
