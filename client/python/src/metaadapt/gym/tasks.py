"""Tasks of the Gymnasium CarRacing client, read from metaadapt-sim's task file.

The task file is the C++ simulator's (client/sim/sim_config.proto, message
metaadapt.sim.TaskSet; shipped set client/sim/tasks.textproto), so the same
task names, splits and seeds drive both simulators and their data meet under
the same server tasks. Validation follows client/sim/tasks.cc: names unique
and 1 to 128 characters of [A-Za-z0-9._-], split set, colours "#rrggbb",
brightness in [0.05, 2], observation_noise_sigma in [0, 0.5]; errors name the
task and the field.

What maps onto CarRacing-v3, and how (car_racing.py draws the playfield
`bg_color`, then a checkerboard of `grass_color` squares over it, then the
road tiles in `road_color` plus a per-tile shade of 0 to +5.1, then the car):

  theme.road         -> road_color
  theme.grass        -> bg_color     (the playfield's base, i.e. the grass)
  theme.grass_patch  -> grass_color  (the checker patches over it)
  theme.car          -> the hull's colour
  theme.brightness   -> multiplies every colour above (clipped to 8 bits)
  observation_noise_sigma -> Gaussian noise on every 96 x 96 frame (env.py)
  seeds              -> salt mixed with each episode seed (env.py)

CarRacing's `bg_color` is what most of the frame shows, grass between the
patches, so it takes theme.grass; theme.background is the sim's colour
outside the playfield, which CarRacing leaves unpainted (black) and the car
never sees. An unset colour takes CarRacing's default (road 102,102,102;
grass 102,204,102; patches 102,230,102; car 204,0,0), as an unset colour in
the sim takes its classic default.

No counterpart in CarRacing, and so ignored (listed per task in
`GymTask.ignored_fields` and printed by `metaadapt-gym list`):
theme.background, theme.kerb, theme.kerb_alt (CarRacing's kerbs are always
red and white), theme.edge_line, theme.texture_noise, theme.headlights
(a headlight task is drawn uniformly at its ambient `brightness`), every
physics.* field (CarRacing has one car) and every track.* field (one track
generator). Their values are not validated here either; metaadapt-sim does.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import os
import re
from pathlib import Path
from typing import Sequence

from google.protobuf import text_format

from metaadapt.gym import sim_config_pb2

# CarRacing-v3's own colours (car_racing.py _init_colors, car_dynamics.py Car).
DEFAULT_ROAD = (102, 102, 102)
DEFAULT_GRASS = (102, 204, 102)
DEFAULT_GRASS_PATCH = (102, 230, 102)
DEFAULT_CAR = (204, 0, 0)
# car_racing.py adds up to 0.01 * 2 * 255 = 5.1 to the road colour for its
# tile shading and pygame rejects channels above 255, so the road is capped.
ROAD_CHANNEL_MAX = 249

# Environment variable naming the task file, as metaadapt-sim honours it.
TASKS_ENV_VAR = "METAADAPT_SIM_TASKS"

_NAME_RE = re.compile(r"[A-Za-z0-9._-]{1,128}")
_COLOUR_RE = re.compile(r"#?([0-9A-Fa-f]{6})")

Rgb = tuple[int, int, int]


class TaskFileError(ValueError):
    """A task file that cannot be read, parsed or validated."""


class UnknownTaskError(LookupError):
    """A task name that the task file does not define."""


@dataclasses.dataclass(frozen=True)
class GymTask:
    """One task as CarRacing realises it.

    Colours are the final 8-bit RGB values handed to the environment, with
    brightness already applied.
    """

    name: str
    split: str  # "train" or "test"
    description: str
    road_color: Rgb
    grass_color: Rgb  # CarRacing's bg_color: the playfield's grass
    grass_patch_color: Rgb  # CarRacing's grass_color: the checker patches
    car_color: Rgb
    brightness: float
    # Standard deviation of the per-pixel noise, fraction of full scale.
    observation_noise_sigma: float
    salt: int
    demonstration_seeds: tuple[int, ...]
    trial_seeds: tuple[int, ...]
    # Fields set in the file that CarRacing cannot express (see module doc).
    ignored_fields: tuple[str, ...]
    config: sim_config_pb2.TaskConfig = dataclasses.field(repr=False, compare=False)


def parse_colour(text: str) -> Rgb:
    """Parses "#rrggbb" (the '#' optional) into an RGB triple."""
    match = _COLOUR_RE.fullmatch(text)
    if match is None:
        raise ValueError(f'colour "{text}" is not #rrggbb')
    hex_digits = match.group(1)
    return tuple(int(hex_digits[k : k + 2], 16) for k in (0, 2, 4))  # type: ignore[return-value]


def _scaled(rgb: Rgb, brightness: float, channel_max: int = 255) -> Rgb:
    return tuple(min(channel_max, max(0, round(c * brightness))) for c in rgb)  # type: ignore[return-value]


def _ignored_fields(config: sim_config_pb2.TaskConfig) -> tuple[str, ...]:
    """The fields set in `config` that have no CarRacing counterpart."""
    theme = config.theme
    ignored = [
        f"theme.{field}"
        for field in ("background", "kerb", "kerb_alt", "edge_line")
        if getattr(theme, field)
    ]
    if theme.texture_noise != 0.0:
        ignored.append("theme.texture_noise")
    if theme.headlights:
        ignored.append("theme.headlights")
    for message_name in ("physics", "track"):
        message = getattr(config, message_name)
        ignored.extend(f"{message_name}.{field.name}" for field, _ in message.ListFields())
    return tuple(ignored)


def resolve_task(config: sim_config_pb2.TaskConfig) -> GymTask:
    """Validates one TaskConfig and maps it onto CarRacing's parameters.

    Raises TaskFileError naming the task and the offending field.
    """
    name = config.name

    def error(field: str, what: str) -> TaskFileError:
        return TaskFileError(f'task "{name}": {field} {what}')

    if _NAME_RE.fullmatch(name) is None:
        raise error("name", "must be 1 to 128 characters of [A-Za-z0-9._-]")
    if config.split == sim_config_pb2.SPLIT_TRAIN:
        split = "train"
    elif config.split == sim_config_pb2.SPLIT_TEST:
        split = "test"
    else:
        raise error("split", "must be SPLIT_TRAIN or SPLIT_TEST")

    theme = config.theme
    colours: dict[str, Rgb] = {}
    # Every colour field is checked, the ignored ones too, as metaadapt-sim
    # does, so that a file valid for one simulator is valid for the other.
    for field in ("road", "grass", "grass_patch", "background", "kerb", "kerb_alt", "edge_line", "car"):
        text = getattr(theme, field)
        if not text:
            continue
        try:
            colours[field] = parse_colour(text)
        except ValueError as e:
            raise error(f"theme.{field}", str(e)) from None
    brightness = 1.0
    if theme.HasField("brightness"):
        if not 0.05 <= theme.brightness <= 2.0:
            raise error("theme.brightness", "must be in [0.05, 2]")
        brightness = theme.brightness
    sigma = config.observation_noise_sigma
    if not 0.0 <= sigma <= 0.5:
        raise error("observation_noise_sigma", "must be in [0, 0.5]")

    return GymTask(
        name=name,
        split=split,
        description=config.description,
        road_color=_scaled(colours.get("road", DEFAULT_ROAD), brightness, ROAD_CHANNEL_MAX),
        grass_color=_scaled(colours.get("grass", DEFAULT_GRASS), brightness),
        grass_patch_color=_scaled(colours.get("grass_patch", DEFAULT_GRASS_PATCH), brightness),
        car_color=_scaled(colours.get("car", DEFAULT_CAR), brightness),
        brightness=brightness,
        observation_noise_sigma=sigma,
        salt=config.seeds.salt,
        demonstration_seeds=tuple(config.seeds.demonstration),
        trial_seeds=tuple(config.seeds.trial),
        ignored_fields=_ignored_fields(config),
        config=config,
    )


def parse_task_set(text: str) -> list[GymTask]:
    """Parses and validates a text-format metaadapt.sim.TaskSet."""
    task_set = sim_config_pb2.TaskSet()
    try:
        text_format.Parse(text, task_set)
    except text_format.ParseError as e:
        raise TaskFileError(f"task file: {e}") from None
    tasks: list[GymTask] = []
    names: set[str] = set()
    for config in task_set.task:
        task = resolve_task(config)
        if task.name in names:
            raise TaskFileError(f'task "{task.name}" is defined twice')
        names.add(task.name)
        tasks.append(task)
    if not tasks:
        raise TaskFileError("task file defines no tasks")
    return tasks


def load_task_file(path: str | os.PathLike[str]) -> list[GymTask]:
    """Reads and validates a task file; errors are prefixed with its path."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as e:
        raise TaskFileError(f"cannot read task file {path}: {e.strerror}") from None
    try:
        return parse_task_set(text)
    except TaskFileError as e:
        raise TaskFileError(f"{path}: {e}") from None


def default_tasks_path() -> Path:
    """The task file to use when none is given.

    In order: $METAADAPT_SIM_TASKS (as metaadapt-sim), the copy installed
    as package data (metaadapt/gym/tasks.textproto), then the source tree's
    client/sim/tasks.textproto relative to this file
    (client/python/src/metaadapt/gym/tasks.py).
    """
    from_env = os.environ.get(TASKS_ENV_VAR, "")
    if from_env:
        return Path(from_env)
    packaged = importlib.resources.files("metaadapt.gym").joinpath("tasks.textproto")
    if packaged.is_file():
        return Path(str(packaged))
    return Path(__file__).resolve().parents[4] / "sim" / "tasks.textproto"


def load_tasks(path: str | os.PathLike[str] | None = None) -> list[GymTask]:
    """Loads `path`, or the default task file when it is None or empty."""
    return load_task_file(path if path else default_tasks_path())


def find_task(tasks: Sequence[GymTask], name: str) -> GymTask:
    """The task called `name`; UnknownTaskError listing the known names otherwise."""
    for task in tasks:
        if task.name == name:
            return task
    raise UnknownTaskError(f'no task "{name}"; tasks are: ' + ", ".join(t.name for t in tasks))
