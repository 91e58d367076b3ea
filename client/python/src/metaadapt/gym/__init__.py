"""metaadapt.gym: Gymnasium's CarRacing-v3 as a simulator client (metaadapt-gym).

The same task file, task names, splits and seeds as metaadapt-sim
(client/sim/tasks.textproto), realised in CarRacing-v3 with discrete actions
and 96 x 96 frames:

  tasks       the task file: parsing, validation, mapping onto CarRacing
  env         GymTaskEnv: one task's colours, noise and seeds; true state
  expert      the privileged pure-pursuit expert
  supervisor  the override supervisor (expert takeovers, START / END events)
  rollout     the DAgger rollout loop and scripted drivers
  record      record-expert and trial against metaadapt-server
  cli         the metaadapt-gym command (python -m metaadapt.gym)
  bridge      metaadapt-gym serve, the experiment runner's simulator

It needs the package's `gym` extra (gymnasium[box2d]).
"""

try:
    import gymnasium as _gymnasium  # noqa: F401
except ImportError as e:  # an optional dependency: say which and how
    raise ImportError("metaadapt.gym needs Gymnasium's box2d environments: "
                      "pip install './client/python[gym]' (or -r client/python/requirements.txt)") from e

from metaadapt.gym.env import ACTION_NAMES, GYM_ACTION, NUM_ACTIONS, GymTaskEnv, TrueState, mix_seed
from metaadapt.gym.expert import Expert, ExpertOptions
from metaadapt.gym.rollout import Episode, EpisodeSummary, StepRecord, make_driver, run_episode
from metaadapt.gym.supervisor import OverrideEvent, Supervisor, SupervisorOptions
from metaadapt.gym.tasks import GymTask, TaskFileError, UnknownTaskError, find_task, load_task_file, load_tasks

__all__ = [
    "ACTION_NAMES",
    "GYM_ACTION",
    "NUM_ACTIONS",
    "Episode",
    "EpisodeSummary",
    "Expert",
    "ExpertOptions",
    "GymTask",
    "GymTaskEnv",
    "OverrideEvent",
    "StepRecord",
    "Supervisor",
    "SupervisorOptions",
    "TaskFileError",
    "TrueState",
    "UnknownTaskError",
    "find_task",
    "load_task_file",
    "load_tasks",
    "make_driver",
    "mix_seed",
    "run_episode",
]
