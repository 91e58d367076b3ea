"""metaadapt-gym: Gymnasium's CarRacing-v3 as a simulator client.

Subcommands, as metaadapt-sim's (client/sim/main.cc):
  list           tasks with their split and key parameters, and which of
                 their fields CarRacing cannot express
  render         a contact sheet PNG: one row per task, frames of the
                 expert driving as the agent sees them (noise included)
  rollout        local episodes of a driver under the override supervisor,
                 one summary line per episode, then totals
  record-expert  expert demonstrations recorded to --server
  trial          episodes driven by the server's policy through the
                 world-model agent, the expert labelling and overriding,
                 recorded to --server

Run as `metaadapt-gym ...` or `python -m metaadapt.gym ...`.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from typing import Sequence

import numpy as np

from metaadapt.gym.env import DEFAULT_MAX_STEPS, FRAME_SIZE, GymTaskEnv
from metaadapt.gym.expert import Expert
from metaadapt.gym.record import RecordOptions, ensure_server_task, record_expert, trial
from metaadapt.gym.rollout import DRIVERS, make_driver, run_episode
from metaadapt.gym.supervisor import Supervisor
from metaadapt.gym.tasks import GymTask, TaskFileError, UnknownTaskError, find_task, load_tasks

# "(auto)" cannot be a task name (tasks are [A-Za-z0-9._-]), and "" must
# stay expressible: it names the global policy (as metaadapt-sim).
AUTO_POLICY_TASK = "(auto)"


def _hex(rgb: tuple[int, int, int]) -> str:
    return "#%02x%02x%02x" % rgb


def format_task_list(tasks: Sequence[GymTask]) -> str:
    """The `list` output: one line per task, then what CarRacing ignores."""
    lines = [
        f"{'task':<16} {'split':<5} {'road':>7} {'grass':>7} {'patch':>7} {'bright':>6} "
        f"{'noise':>6} {'salt':>5} {'demo':>4} {'trial':>5}  description"
    ]
    for t in tasks:
        lines.append(
            f"{t.name:<16} {t.split:<5} {_hex(t.road_color):>7} {_hex(t.grass_color):>7} "
            f"{_hex(t.grass_patch_color):>7} {t.brightness:6.2f} {t.observation_noise_sigma:6.3f} "
            f"{t.salt:5d} {len(t.demonstration_seeds):4d} {len(t.trial_seeds):5d}  {t.description}"
        )
    lines.append("")
    lines.append("Colours are CarRacing's, brightness applied. Fields with no CarRacing counterpart, ignored:")
    for t in tasks:
        lines.append(f"  {t.name:<16} {', '.join(t.ignored_fields) or '(none)'}")
    return "\n".join(lines) + "\n"


def render_contact_sheet(tasks: Sequence[GymTask], frames_per_task: int, seed: int) -> np.ndarray:
    """One row per task: its name, split and noise, then frames_per_task
    96 x 96 frames of the expert driving (as the agent sees them, noise
    included), shown at 2x. H x W x 3 uint8 RGB."""
    import pygame

    if not 1 <= frames_per_task <= 16:
        raise ValueError("frames per task must be in [1, 16]")
    label_width, cell, gap, header = 170, 2 * FRAME_SIZE, 6, 26
    width = label_width + frames_per_task * (cell + gap)
    row_height = cell + gap
    sheet = np.full((header + len(tasks) * row_height, width, 3), 32, np.uint8)
    # Sample steps spread over the first ~10 s of an expert lap (after
    # CarRacing's 1 s zoom-in), as metaadapt-sim's sheet.
    sample_steps = [60 + f * 420 // frames_per_task for f in range(frames_per_task)]
    texts: list[tuple[str, int, int, int]] = [("task", 8, 6, 170), ("96x96 frames (expert driving), 2x", label_width, 6, 170)]
    for row, task in enumerate(tasks):
        y0 = header + row * row_height
        texts += [(task.name, 8, y0 + 20, 235), (task.split, 8, y0 + 44, 170)]
        if task.observation_noise_sigma > 0:
            texts.append((f"noise {task.observation_noise_sigma:.2f}", 8, y0 + 64, 170))
        env = GymTaskEnv(task)
        frame = env.reset(seed)
        assert env.centreline is not None
        expert = Expert(env.centreline)
        for f, target in enumerate(sample_steps):
            while env.steps < target and not env.done:
                frame, *_ = env.step(expert.label(env.true_state()))
            x0 = label_width + f * (cell + gap)
            sheet[y0 : y0 + cell, x0 : x0 + cell] = frame.repeat(2, axis=0).repeat(2, axis=1)
        env.close()
    pygame.font.init()
    font = pygame.font.Font(None, 22)
    surface = pygame.surfarray.make_surface(sheet.swapaxes(0, 1))
    for text, x, y, grey in texts:
        surface.blit(font.render(text, True, (grey, grey, grey)), (x, y))
    return pygame.surfarray.array3d(surface).swapaxes(0, 1).copy()


def write_png(path: str, image: np.ndarray) -> None:
    """Writes an H x W x 3 uint8 RGB image as PNG (pygame's encoder)."""
    import pygame

    pygame.image.save(pygame.surfarray.make_surface(image.swapaxes(0, 1)), path)


def _run_list(args: argparse.Namespace) -> int:
    sys.stdout.write(format_task_list(load_tasks(args.tasks)))
    return 0


def _run_render(args: argparse.Namespace) -> int:
    tasks = load_tasks(args.tasks)
    sheet = render_contact_sheet(tasks, args.frames, args.seed or 0)
    write_png(args.out, sheet)
    print(f"wrote {args.out}: {len(tasks)} tasks, {sheet.shape[1]}x{sheet.shape[0]} px")
    return 0


def _run_rollout(args: argparse.Namespace) -> int:
    if not args.task:
        raise ValueError("--task is required")
    if args.episodes < 1:
        raise ValueError("--episodes must be >= 1")
    task = find_task(load_tasks(args.tasks), args.task)
    seed = args.seed or 0
    driver = make_driver(args.driver, seed)
    env = GymTaskEnv(task, max_steps=args.max_steps)
    print(f"task {task.name} ({task.split}), driver {args.driver}, {args.episodes} episode(s) from seed "
          f"{seed}, supervisor {'on' if args.supervise else 'off'}")
    start = time.perf_counter()
    summaries = []
    for e in range(args.episodes):
        episode = run_episode(env, seed + e, driver, Supervisor() if args.supervise else None, keep_steps=False)
        summaries.append(episode.summary)
        print(f"episode {e} {episode.summary.format()}", flush=True)
    seconds = time.perf_counter() - start
    steps = sum(s.steps for s in summaries)
    n = len(summaries)
    print(f"total: {n} episodes, {steps} steps, mean tiles {100 * sum(s.tile_fraction for s in summaries) / n:.1f} %, "
          f"min tiles {100 * min(s.tile_fraction for s in summaries):.1f} %, "
          f"mean reward {sum(s.reward for s in summaries) / n:.1f}, overrides {sum(s.overrides for s in summaries)}, "
          f"agreement {100 * sum(s.agreements for s in summaries) / max(steps, 1):.1f} %, {steps / seconds:.0f} steps/s")
    env.close()
    return 0


def _connect(args: argparse.Namespace):  # -> metaadapt.Client
    """A metaadapt.Client for --server with the TLS and token flags."""
    from metaadapt import Client, TlsOptions

    if not args.server:
        raise ValueError("--server is required")
    tls = None
    if args.tls_ca or args.tls_cert or args.tls_key:
        tls = TlsOptions.from_files(args.tls_ca or None, args.tls_cert or None, args.tls_key or None)
    token = args.token or os.environ.get("METAADAPT_TOKEN") or None
    return Client(args.server, tls=tls, token=token)


def _record_options(args: argparse.Namespace, **overrides: object) -> RecordOptions:
    return RecordOptions(trial=args.trial, episode_prefix=args.episode_prefix, max_steps=args.max_steps,
                         **overrides)  # type: ignore[arg-type]


def _server_command(run):
    """Wraps a subcommand that talks to the server: the client's errors
    (metaadapt.errors, which name the field) become a message and status 1."""

    def wrapped(args: argparse.Namespace) -> int:
        from metaadapt.errors import MetaadaptError

        try:
            return run(args)
        except MetaadaptError as e:
            print(f"metaadapt-gym {args.command}: {e}", file=sys.stderr)
            return 1

    return wrapped


@_server_command
def _run_record_expert(args: argparse.Namespace) -> int:
    tasks = load_tasks(args.tasks)
    if args.task:
        chosen = [find_task(tasks, args.task)]
    elif args.split in ("train", "test"):
        chosen = [t for t in tasks if t.split == args.split]
    else:
        raise ValueError("record-expert needs --task or --split train|test")
    with _connect(args) as client:
        for task in chosen:
            ensure_server_task(client, task)
        with client.recorder() as recorder:
            episodes = record_expert(recorder, chosen, args.episodes, _record_options(args), seed=args.seed)
    print(f"committed {len(episodes)} expert episodes, {sum(e.summary.steps for e in episodes)} steps")
    return 0


@_server_command
def _run_trial(args: argparse.Namespace) -> int:
    if not args.task:
        raise ValueError("--task is required")
    task = find_task(load_tasks(args.tasks), args.task)
    with _connect(args) as client:
        ensure_server_task(client, task)
        policy_task = args.policy_task
        if policy_task == AUTO_POLICY_TASK:
            # The task's own policy if it has been adapted, else theta*.
            policy_task = task.name if client.list_policies(task.name) else ""
        agent = client.agent(policy_task, policy_version=args.policy_version)
        print(f"trial {args.trial} on {task.name}: policy {policy_task or '(global)'} v{agent.policy_version}, "
              f"world model v{agent.world_model_version}, state_dim {agent.state_dim}")
        with client.recorder() as recorder:
            episodes = trial(recorder, agent, task, args.episodes,
                             _record_options(args, policy_version=agent.policy_version),
                             policy_task=policy_task, seed=args.seed)
    print(f"committed {len(episodes)} trial episodes, {sum(e.summary.steps for e in episodes)} steps, "
          f"overrides {sum(e.summary.overrides for e in episodes)}")
    return 0


def _run_serve(args: argparse.Namespace) -> int:
    from metaadapt.gym.bridge import serve

    if not args.server:
        raise ValueError("--server is required")
    return serve(load_tasks(args.tasks), args.server, args.max_steps)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="metaadapt-gym", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)

    def command(name: str, help_text: str, run) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help_text)
        p.set_defaults(run=run)
        p.add_argument("--tasks", default="", help="task file (metaadapt.sim.TaskSet); default: the shipped one")
        p.add_argument("--max_steps", type=int, default=DEFAULT_MAX_STEPS,
                       help="episode length limit in steps (CarRacing-v3's: 1000)")
        return p

    command("list", "tasks with split and key parameters", _run_list)
    p = command("render", "contact sheet of sample frames of every task", _run_render)
    p.add_argument("--out", default="contact_sheet.png")
    p.add_argument("--frames", type=int, default=4, help="sample frames per task")
    p.add_argument("--seed", type=int, default=None)
    p = command("rollout", "local episodes under the override supervisor", _run_rollout)
    p.add_argument("--task", default="")
    p.add_argument("--episodes", type=int, default=1)
    p.add_argument("--seed", type=int, default=None, help="episode e uses seed + e (default 0)")
    p.add_argument("--driver", default="expert", choices=sorted(DRIVERS))
    p.add_argument("--supervise", action=argparse.BooleanOptionalAction, default=True,
                   help="let the expert take over in vulnerable states")
    for name, help_text, run in (("record-expert", "record the expert's demonstrations to the server",
                                  _run_record_expert),
                                 ("trial", "episodes driven by the server's policy, recorded", _run_trial)):
        p = command(name, help_text, run)
        p.add_argument("--server", default="", help="metaadapt-server host:port")
        p.add_argument("--task", default="")
        p.add_argument("--episodes", type=int, default=1, help="per task")
        p.add_argument("--seed", type=int, default=None,
                       help="episode e uses seed + e; default: the task's demonstration / trial seeds")
        p.add_argument("--trial", type=int, default=0, help="trial index of agent-driven episodes")
        p.add_argument("--episode_prefix", default="", help="prefix for episode ids (e.g. a run name)")
        p.add_argument("--token", default="", help="bearer token; default $METAADAPT_TOKEN")
        p.add_argument("--tls_ca", default="")
        p.add_argument("--tls_cert", default="")
        p.add_argument("--tls_key", default="")
        if name == "record-expert":
            p.add_argument("--split", default="", help="record every task of this split (train, test)")
        else:
            p.add_argument("--policy_task", default=AUTO_POLICY_TASK,
                           help='whose policy drives: a task\'s, or "" the global one; (auto): --task\'s own '
                                "if it has one, else the global one")
            p.add_argument("--policy_version", type=int, default=0, help="0: the latest")
    p = command("serve", "the experiment runner's bridge (client/sim/gym_simulator.h): JSON lines on "
                "stdin and stdout", _run_serve)
    p.add_argument("--server", default="", help="metaadapt-server host:port (token: $METAADAPT_TOKEN)")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of metaadapt-gym; returns the exit status."""
    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except (TaskFileError, UnknownTaskError, ValueError) as e:
        print(f"metaadapt-gym {args.command}: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
