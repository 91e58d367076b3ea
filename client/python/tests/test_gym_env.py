"""Tests of metaadapt.gym (the Gymnasium CarRacing client); no server needed.

Runtime about 10 s on a 2-core machine, mostly the expert's laps (run
without drawing, which does not change the physics).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("gymnasium")

from metaadapt.gym import cli
from metaadapt.gym.env import LEFT, NOOP, RIGHT, GymTaskEnv, ROAD_HALF_WIDTH
from metaadapt.gym.expert import Expert
from metaadapt.gym.record import record_episode, RecordOptions, seeds_for
from metaadapt.gym.rollout import ExpertDriver, ScriptedBadDriver, run_episode
from metaadapt.gym.supervisor import Supervisor
from metaadapt.gym.tasks import (
    DEFAULT_ROAD,
    TaskFileError,
    UnknownTaskError,
    find_task,
    load_tasks,
    parse_task_set,
)

SHIPPED = load_tasks()


def one_task(body: str) -> str:
    return "task { " + body + " }"


# ------------------------------------------------------------------ task file


def test_shipped_task_file_parses_with_both_splits():
    names = [t.name for t in SHIPPED]
    assert len(names) == len(set(names)) >= 2
    assert {t.split for t in SHIPPED} == {"train", "test"}
    for t in SHIPPED:
        assert t.demonstration_seeds, t.name
        assert (t.observation_noise_sigma > 0) == (t.split == "test"), t.name


def test_unset_colours_take_car_racing_defaults_and_brightness_scales():
    plain, bright = parse_task_set(
        one_task('name: "a" split: SPLIT_TRAIN')
        + one_task('name: "b" split: SPLIT_TEST theme { road: "#640000" brightness: 0.5 }')
    )
    assert plain.road_color == DEFAULT_ROAD
    assert bright.road_color == (50, 0, 0)
    assert bright.brightness == 0.5


def test_physics_and_track_fields_are_reported_as_ignored():
    (task,) = parse_task_set(one_task('name: "a" split: SPLIT_TRAIN physics { grip: 1.2 } track { radius_m: 50 }'))
    assert task.ignored_fields == ("physics.grip", "track.radius_m")


@pytest.mark.parametrize(
    "text, message",
    [
        (one_task('name: "bad name" split: SPLIT_TRAIN'), 'task "bad name": name must be 1 to 128'),
        (one_task('name: "a"'), 'task "a": split must be SPLIT_TRAIN or SPLIT_TEST'),
        (one_task('name: "a" split: SPLIT_TEST observation_noise_sigma: 0.7'),
         'task "a": observation_noise_sigma must be in [0, 0.5]'),
        (one_task('name: "a" split: SPLIT_TRAIN theme { grass: "green" }'),
         'task "a": theme.grass colour "green" is not #rrggbb'),
        (one_task('name: "a" split: SPLIT_TRAIN theme { brightness: 3 }'),
         'task "a": theme.brightness must be in [0.05, 2]'),
        (one_task('name: "a" split: SPLIT_TRAIN') * 2, 'task "a" is defined twice'),
        ("", "task file defines no tasks"),
        ("task { nme: 1 }", "task file: "),
    ],
)
def test_invalid_task_files_are_refused_naming_task_and_field(text, message):
    with pytest.raises(TaskFileError, match=None) as info:
        parse_task_set(text)
    assert message in str(info.value)


def test_unknown_task_lists_the_known_ones():
    with pytest.raises(UnknownTaskError, match="tasks are: classic"):
        find_task(SHIPPED, "nope")


def test_seeds_come_from_the_task_list_then_continue_past_it():
    assert seeds_for([11, 12, 13], 2, None, offset=2) == [13, 14]
    assert seeds_for([11, 12, 13], 2, 100) == [100, 101]


# ------------------------------------------------------------------ env


def settled_frame(task_name: str, seed: int = 1) -> tuple[GymTaskEnv, np.ndarray]:
    """The clean frame after CarRacing's 1 s zoom-in, the car still at rest."""
    env = GymTaskEnv(find_task(SHIPPED, task_name))
    env.reset(seed)
    for _ in range(60):
        env.step(NOOP)
    return env, env.clean_frame


@pytest.mark.parametrize("name", ["classic", "desert"])
def test_task_colours_are_drawn(name):
    env, frame = settled_frame(name)
    task = env.task
    # The car sits at column 48 near the bottom, on the straight start;
    # the road is ahead of it, the top-left corner is grass.
    road = frame[45, 48].astype(int)
    shade = road - np.array(task.road_color)
    assert np.all(shade >= 0) and np.all(shade <= 6), (road, task.road_color)
    # CarRacing smooth-scales its drawing to 96 x 96, which blends edges by
    # a few levels.
    corner = frame[2, 2].astype(int)
    assert any(np.abs(corner - c).max() <= 4 for c in (task.grass_color, task.grass_patch_color)), corner
    env.close()


def test_noise_is_reproducible_per_seed_and_only_on_test_tasks():
    test_task = find_task(SHIPPED, "night")
    a, b = GymTaskEnv(test_task), GymTaskEnv(test_task)
    fa, fb = a.reset(3), b.reset(3)
    assert np.array_equal(fa, fb)
    for _ in range(5):
        fa, *_ = a.step(RIGHT)
        fb, *_ = b.step(RIGHT)
    assert np.array_equal(fa, fb)
    residual = fa.astype(float) - a.clean_frame.astype(float)
    # Saturation at 0 shrinks it on dark pixels; the bright ones carry it whole.
    assert 0.6 * 0.05 * 255 < residual.std() < 1.1 * 0.05 * 255
    assert not np.array_equal(a.reset(4), fb)

    train = GymTaskEnv(find_task(SHIPPED, "classic"))
    frame = train.reset(3)
    assert np.array_equal(frame, train.clean_frame)
    for env in (a, b, train):
        env.close()


def test_left_turns_counter_clockwise_and_right_clockwise():
    headings = {}
    for action in (LEFT, RIGHT):
        env = GymTaskEnv(find_task(SHIPPED, "classic"), render=False)
        env.reset(1)
        for _ in range(40):
            env.step(3)  # gas
        before = env.true_state().heading
        for _ in range(10):
            env.step(action)
        headings[action] = math.remainder(env.true_state().heading - before, 2 * math.pi)
        assert env.true_state().steer * headings[action] > 0  # the wheels turn the same way
        env.close()
    assert headings[LEFT] > 0 > headings[RIGHT]


def test_drawing_off_keeps_the_physics():
    task = find_task(SHIPPED, "classic")
    states = []
    for render in (True, False):
        env = GymTaskEnv(task, render=render)
        env.reset(2)
        expert = Expert(env.centreline)
        for _ in range(150):
            env.step(expert.label(env.true_state()))
        states.append(env.true_state())
        env.close()
    assert states[0] == states[1]


# ------------------------------------------------------------------ expert


@pytest.mark.parametrize("task", SHIPPED, ids=lambda t: t.name)
def test_expert_visits_95_percent_of_tiles_on_a_demonstration_seed(task):
    env = GymTaskEnv(task, render=False)
    episode = run_episode(env, task.demonstration_seeds[0], ExpertDriver(), None, keep_steps=False)
    assert episode.summary.tile_fraction >= 0.95, episode.summary.format()
    env.close()


# Within CarRacing-v3's own 1000 steps the expert falls short of 95 % on
# some demonstration seeds of spring and snow (0.948, 0.935: the discrete
# gas is a 0.2 throttle and the car gains speed slowly; expert.py); given
# 1250 steps it completes 95 % of every demonstration lap of every task.
EXPERT_LAP_STEPS = 1250


@pytest.mark.parametrize("task", SHIPPED, ids=lambda t: t.name)
def test_expert_completes_95_percent_of_every_demonstration_lap_in_1250_steps(task):
    env = GymTaskEnv(task, max_steps=EXPERT_LAP_STEPS, render=False)
    for seed in task.demonstration_seeds:
        episode = run_episode(env, seed, ExpertDriver(), None, keep_steps=False)
        assert episode.summary.tile_fraction >= 0.95, episode.summary.format()
    env.close()


# ------------------------------------------------------------------ supervisor


def test_supervisor_takes_over_a_bad_driver_and_hands_back_in_order():
    env = GymTaskEnv(find_task(SHIPPED, "classic"), render=False)
    episode = run_episode(env, 1, ScriptedBadDriver(), Supervisor())
    events = episode.overrides
    assert len(events) >= 4
    assert [e.kind for e in events] == ["START", "END"] * (len(events) // 2)
    indices = [e.step_index for e in events]
    assert indices == sorted(indices) and len(set(indices)) == len(indices)
    assert all(e.reason in ("heading_error", "off_centreline", "on_grass", "stalled") for e in events[::2])
    assert all(e.reason in ("recovered", "episode_end") for e in events[1::2])
    # expert_in_control holds exactly on the steps of [START, END).
    controlled = set()
    for start, end in zip(indices[::2], indices[1::2]):
        controlled.update(range(start, end))
    assert {s.index for s in episode.steps if s.expert_in_control} == controlled
    assert episode.summary.overrides == len(events) // 2
    assert all(s.applied_action == s.expert_action for s in episode.steps if s.expert_in_control)
    env.close()


def test_off_centreline_uses_car_racings_road_half_width():
    assert ROAD_HALF_WIDTH == pytest.approx(40 / 6)


# ------------------------------------------------------------------ recording, CLI


class FakeRecorder:
    """Keeps the calls metaadapt.Recorder would stream."""

    def __init__(self):
        self.calls = []

    def start_episode(self, task, **kwargs):
        self.calls.append(("start", task, kwargs))
        return kwargs["episode_id"]

    def add_step(self, episode_id, frame, **kwargs):
        self.calls.append(("step", frame.shape, kwargs))
        return sum(c[0] == "step" for c in self.calls) - 1

    def add_override(self, episode_id, kind, step_index, reason=""):
        self.calls.append(("override", kind, step_index, reason))

    def end_episode(self, episode_id):
        self.calls.append(("end", episode_id))


def test_recorded_episode_streams_start_steps_overrides_and_end():
    env = GymTaskEnv(find_task(SHIPPED, "classic"), max_steps=400, render=False)
    recorder = FakeRecorder()
    episode = record_episode(recorder, env, 1, ScriptedBadDriver(), "ep-1",
                             RecordOptions(source="agent", trial=2))
    calls = recorder.calls
    assert calls[0][0] == "start" and calls[0][2]["trial"] == 2 and calls[0][2]["source"] == "agent"
    assert calls[-1] == ("end", "ep-1")
    steps = [c for c in calls if c[0] == "step"]
    assert len(steps) == episode.summary.steps and steps[0][1] == (96, 96, 3)
    # An override at step k is sent before step k itself.
    for i, call in enumerate(calls):
        if call[0] == "override":
            assert sum(c[0] == "step" for c in calls[:i]) == call[2] or call[3] == "episode_end"
    assert [c[1] for c in calls if c[0] == "override"] == [e.kind.lower() for e in episode.overrides]
    env.close()


def test_cli_list_prints_every_task_and_what_is_ignored(capsys):
    assert cli.main(["list"]) == 0
    out = capsys.readouterr().out
    header, *rows = out.splitlines()
    assert header.split()[:2] == ["task", "split"]
    for task in SHIPPED:
        assert any(row.split()[:2] == [task.name, task.split] for row in rows), task.name
    assert "no CarRacing counterpart" in out and "physics.grip" in out


def test_cli_reports_an_unknown_task(capsys):
    assert cli.main(["rollout", "--task", "nope"]) == 1
    assert 'no task "nope"' in capsys.readouterr().err
