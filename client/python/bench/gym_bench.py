"""gym_bench: steps per second of Gymnasium CarRacing-v3 against metaadapt-sim.

Both on one core, in the same run, measuring the same thing: environment
steps with the 96 x 96 frame drawn every step (CarRacing-v3 with
render_mode="rgb_array", continuous=False, through GymTaskEnv, so the task's
observation noise is included on test tasks), the privileged expert
driving, episodes reset as they end.

  Gymnasium: for each task, `--reps` repetitions of `--steps` steps (after
  one warm-up repetition); per repetition the rate of env.step alone and of
  the whole loop with the expert's label.
  metaadapt-sim: tests/bench/sim_bench (the same loop in C++: env.Step with
  its render and 64 x 64 observation), run pinned to the same core with
  taskset, with --reps and 20 x --steps steps per repetition (it is ~50x
  faster; longer repetitions keep its timer noise down).

Printed: per task and overall, the medians over repetitions and the ratio
sim / gym.

  python client/python/bench/gym_bench.py [--tasks_file PATH]
      [--task classic --task night] [--steps 1000] [--reps 3]
      [--sim_bench build/release/tests/bench/sim_bench]
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[3]


def pin_to_one_core() -> int:
    """Pins this process to the CPU it runs on; returns that CPU."""
    cpu = os.sched_getaffinity(0)
    chosen = min(cpu)
    os.sched_setaffinity(0, {chosen})
    return chosen


def bench_gym(task, steps: int, reps: int) -> tuple[float, float]:
    """(median env.step/s, median loop/s) over reps of `steps` steps."""
    from metaadapt.gym.env import GymTaskEnv
    from metaadapt.gym.expert import Expert

    env = GymTaskEnv(task)
    seed = 0
    env_rates, loop_rates = [], []
    for rep in range(-1, reps):  # rep -1 warms up
        env.reset(seed)
        seed += 1
        expert = Expert(env.centreline)
        in_step = 0.0
        start = time.perf_counter()
        for _ in range(steps):
            if env.done:
                env.reset(seed)
                seed += 1
                expert = Expert(env.centreline)
            action = expert.label(env.true_state())
            t0 = time.perf_counter()
            env.step(action)
            in_step += time.perf_counter() - t0
        total = time.perf_counter() - start
        if rep >= 0:
            env_rates.append(steps / in_step)
            loop_rates.append(steps / total)
    env.close()
    return statistics.median(env_rates), statistics.median(loop_rates)


def bench_sim(binary: Path, cpu: int, tasks_file: Path, steps: int, reps: int) -> dict[str, tuple[float, float]]:
    """Per task (env.Step/s, with expert/s) from sim_bench pinned to `cpu`."""
    out = subprocess.run(
        ["taskset", "-c", str(cpu), str(binary), f"--steps={steps}", f"--reps={reps}", f"--tasks={tasks_file}"],
        check=True, capture_output=True, text=True).stdout
    rates = {}
    for line in out.splitlines():
        m = re.match(r"(\S+)\s+(train|test)\s+(\d+)\s+(\d+)\s+", line)
        if m:
            rates[m.group(1)] = (float(m.group(3)), float(m.group(4)))
    return rates


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks_file", default="", help="task file; default: the shipped one")
    parser.add_argument("--task", action="append", default=None, help="tasks to run (default: classic, night)")
    parser.add_argument("--steps", type=int, default=1000, help="Gymnasium steps per repetition")
    parser.add_argument("--reps", type=int, default=3)
    parser.add_argument("--sim_bench", default=str(REPO / "build/release/tests/bench/sim_bench"))
    args = parser.parse_args()

    from metaadapt.gym.tasks import default_tasks_path, find_task, load_task_file

    cpu = pin_to_one_core()
    tasks_file = Path(args.tasks_file) if args.tasks_file else default_tasks_path()
    tasks = [find_task(load_task_file(tasks_file), name) for name in (args.task or ["classic", "night"])]
    print(f"gym_bench: one core (CPU {cpu}), {args.steps} Gymnasium steps x {args.reps} reps per task, "
          f"expert driving, 96x96 frame drawn every step")

    sim_rates: dict[str, tuple[float, float]] = {}
    binary = Path(args.sim_bench)
    if binary.exists():
        sim_rates = bench_sim(binary, cpu, tasks_file, 20 * args.steps, args.reps)
    else:
        print(f"  {binary} not found (build the release preset): metaadapt-sim not measured")

    print(f"{'task':<16} {'split':<5} {'gym step/s':>11} {'gym loop/s':>11} {'sim step/s':>11} "
          f"{'sim loop/s':>11} {'sim/gym':>8}")
    gym_all, sim_all = [], []
    for task in tasks:
        gym_step, gym_loop = bench_gym(task, args.steps, args.reps)
        gym_all.append(gym_step)
        sim_step, sim_loop = sim_rates.get(task.name, (float("nan"), float("nan")))
        if task.name in sim_rates:
            sim_all.append(sim_step)
        print(f"{task.name:<16} {task.split:<5} {gym_step:11.0f} {gym_loop:11.0f} {sim_step:11.0f} "
              f"{sim_loop:11.0f} {sim_step / gym_step:7.1f}x", flush=True)
    gym_median = statistics.median(gym_all)
    line = f"median over tasks: Gymnasium CarRacing-v3 {gym_median:.0f} env steps/s"
    if sim_all:
        sim_median = statistics.median(sim_all)
        line += f", metaadapt-sim {sim_median:.0f} env steps/s: metaadapt-sim is {sim_median / gym_median:.1f}x faster"
    print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
