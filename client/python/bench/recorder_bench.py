"""The Python Recorder's committed frames per second against the C++
Recorder's (tests/bench/recorder_rate), on the same server in the same run.

One metaadapt-server (127.0.0.1, port 0, a fresh SQLite file); each
repetition records one episode of `frames` raw RGB8 frames of 96 x 96 (a
CarRacing frame, as metaadapt-gym sends them) with each Recorder, in
alternating order, with both Recorders' default batching. The clock runs
from the first step added to the last ack (flush). The frames are made
before it starts. Prints each figure, the medians and the ratio.

    build/venv/bin/python client/python/bench/recorder_bench.py [--reps 5] [--frames 3000]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

import metaadapt
from metaadapt.testing import ServerProcess

REPO = pathlib.Path(__file__).resolve().parents[3]


def python_rate(client: metaadapt.Client, task: str, episode: str, frames: list[np.ndarray]) -> float:
    with client.recorder() as rec:
        t0 = time.perf_counter()
        rec.start_episode(task, episode_id=episode)
        for i, f in enumerate(frames):
            rec.add_step(episode, f, expert_action=i % 5, timestamp_ns=i)
        rec.end_episode(episode)
        rec.flush(300)
        seconds = time.perf_counter() - t0
    return len(frames) / seconds


def cpp_rate(binary: pathlib.Path, target: str, task: str, episode: str, count: int) -> float:
    out = subprocess.run([str(binary), f"--target={target}", f"--task={task}", f"--episode={episode}",
                          f"--frames={count}", "--width=96", "--height=96"],
                         check=True, capture_output=True, text=True, timeout=600).stdout
    result = json.loads(out.strip().splitlines()[-1])
    return result["frames"] / result["seconds"]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--frames", type=int, default=3000)
    parser.add_argument("--build", default=str(REPO / "build/release"), help="the C++ build tree")
    args = parser.parse_args()
    build = pathlib.Path(args.build)
    os.environ.setdefault("METAADAPT_SERVER", str(build / "server/metaadapt-server"))
    rate_binary = build / "tests/bench/recorder_rate"
    if not os.access(rate_binary, os.X_OK):
        sys.exit(f"recorder_bench: no {rate_binary} (cmake --build {build} --target recorder_rate)")
    rng = np.random.default_rng(1)
    # 16 distinct frames cycled, as recorder_rate does.
    pool = [rng.integers(0, 256, size=(96, 96, 3), dtype=np.uint8) for _ in range(16)]
    frames = [pool[i % len(pool)] for i in range(args.frames)]
    with tempfile.TemporaryDirectory() as folder, ServerProcess(folder) as server:
        client = metaadapt.Client(server.target)
        client.create_task("bench", split="train")
        py, cpp = [], []
        for rep in range(args.reps):
            order = ("cpp", "py") if rep % 2 == 0 else ("py", "cpp")
            for who in order:
                episode = f"{who}-{rep}"
                if who == "py":
                    py.append(python_rate(client, "bench", episode, frames))
                else:
                    cpp.append(cpp_rate(rate_binary, server.target, "bench", episode, args.frames))
            print(f"rep {rep}: C++ {cpp[-1]:.0f} frames/s, Python {py[-1]:.0f} frames/s", flush=True)
        stored = sum(e.step_count for e in client.list_episodes("bench"))
        client.close()
    if stored != 2 * args.reps * args.frames:
        sys.exit(f"recorder_bench: {stored} steps stored, expected {2 * args.reps * args.frames}")
    py_median, cpp_median = statistics.median(py), statistics.median(cpp)
    print(f"frames of 96x96 RGB8, {args.frames} per episode, {args.reps} reps, one server")
    print(f"C++ Recorder:    median {cpp_median:.0f} frames/s  ({', '.join(f'{r:.0f}' for r in cpp)})")
    print(f"Python Recorder: median {py_median:.0f} frames/s  ({', '.join(f'{r:.0f}' for r in py)})")
    print(f"ratio Python / C++: {py_median / cpp_median:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
