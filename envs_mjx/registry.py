"""The tasks by name: one `TaskSpec` holds everything a task is, `register_task` adds it.

    register_task(TaskSpec(
        name="ball_run_wide", agent=BallAgent(), task=RunTask(y_limit=3.0),
        xml="ball_run.xml",
        presets={"original": EnvConfig(dt=1 / 60, episode_length=250)},
        safe_set=SafeBand(axis=1, limit=3.0), invariant_obs=(0,),
        title="Ball Run (wide)", gym_id="my/SafetyBallRunWide-v0",
    ))
    env = envs_mjx.make("ball_run_wide")

Every table that used to list the tasks reads the registered specs instead: the names and
presets `envs_mjx.make` accepts, the Gymnasium ids (`envs_mjx.gym`), the run CLI's `env=`
values (`shrl_jax.registry`), the cost model's wide spawn and invariant inputs, the
evaluation video's camera and the sweep's titles. The benchmark's three tasks register in
`envs_mjx.env`. This module imports nothing of the package (its types are the agents',
tasks' and `envs_mjx.env.EnvConfig`, read, not imported).
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

XML_DIR = Path(__file__).parent / "xmls"
"""Where a spec's `xml` is looked up when it is a bare file name."""
_NAME = re.compile(r"[a-z0-9]+(_[a-z0-9]+)*")


@dataclasses.dataclass(frozen=True)
class SafeBand:
    """A task's safe set as the band between two parallel walls: |pos[axis]| <= limit
    (world axes: 0 = x, 1 = y). The cost model's wide spawn
    (`shrl_jax.safety.cost_data.WideSpawn`) draws its starts across it, 1 m past each wall."""

    axis: int
    """The axis the walls are across: 0 for walls x = +-limit, 1 for y = +-limit."""
    limit: float
    """The walls' distance from the origin, in metres (the task's own limit)."""


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """Everything a task is, registered once under its name (`register_task`)."""

    name: str
    """The task's name: `envs_mjx.make(name)`, `env=name` (lower case words joined by single
    underscores; run directories join names with `__`)."""
    agent: Any
    """The agent (`envs_mjx.agents`): its default calibration, which a preset's
    `EnvConfig.agent` may replace by one of the same class."""
    task: Any
    """The task's reward, cost, constraint and observation formulas (`envs_mjx.tasks`)."""
    xml: str
    """The MJCF model: a file name in envs_mjx/xmls/ or a path to one."""
    presets: Mapping[str, Any]
    """Preset name -> `envs_mjx.env.EnvConfig`: the variants `envs_mjx.make(name, preset)`
    builds; the first is the default's place in listings, "original" is make's default."""
    safe_set: SafeBand
    """The safe set's geometry (for the cost model's wide spawn)."""
    invariant_obs: tuple[int, ...] = ()
    """The observation dims that neither the reward nor the constraints depend on
    (`SafetyEnv.invariant_obs`: HIRO's goals and the cost model leave them out)."""
    title: str = ""
    """The display name in tables and figures; "": the name's words capitalised."""
    gym_id: str | None = None
    """The Gymnasium id `envs_mjx.gym` registers (None: none)."""
    camera_distance: float = 7.0
    """Metres from the agent to the evaluation video's tracking camera."""

    def __post_init__(self):
        if not self.title:
            object.__setattr__(self, "title", self.name.replace("_", " ").title())

    @property
    def xml_path(self) -> Path:
        """The MJCF file (`xml` under envs_mjx/xmls/ unless it is a path of its own)."""
        return XML_DIR / self.xml


_TASKS: dict[str, TaskSpec] = {}
_WATCHERS: list[tuple[Callable[[TaskSpec], None], Callable[[TaskSpec], None] | None]] = []


def register_task(spec: TaskSpec) -> TaskSpec:
    """Makes `spec` the task `spec.name`; ValueError (one line) for a spec that cannot be
    one, or a name or Gymnasium id another task has. Registering an equal spec again does
    nothing (a module imported twice)."""
    old = _TASKS.get(spec.name)
    if old is not None:
        if old == spec:
            return old
        raise ValueError(f"task {spec.name!r} is already registered; unregister_task it first")
    _check(spec)
    _TASKS[spec.name] = spec
    for added, _ in _WATCHERS:
        added(spec)
    return spec


def unregister_task(name: str) -> TaskSpec:
    """Removes the task `name` (and its Gymnasium id); returns its spec."""
    spec = get_task(name)
    del _TASKS[name]
    for _, removed in _WATCHERS:
        if removed is not None:
            removed(spec)
    return spec


def get_task(name: str) -> TaskSpec:
    """The registered task `name`; ValueError (one line) naming the valid ones."""
    try:
        return _TASKS[name]
    except KeyError:
        raise ValueError(f"unknown env {name!r}; valid: {', '.join(_TASKS)}") from None


def find_task(name: str) -> TaskSpec | None:
    """The registered task `name`, or None (a probe env, a typo)."""
    return _TASKS.get(name)


def task_names() -> tuple[str, ...]:
    """Every registered task's name, in registration order."""
    return tuple(_TASKS)


def specs() -> tuple[TaskSpec, ...]:
    """Every registered task's spec, in registration order."""
    return tuple(_TASKS.values())


def preset_names() -> tuple[str, ...]:
    """Every preset some registered task has, in the order they first appear."""
    return tuple(dict.fromkeys(p for spec in _TASKS.values() for p in spec.presets))


def watch(added: Callable[[TaskSpec], None],
          removed: Callable[[TaskSpec], None] | None = None) -> None:
    """Calls `added(spec)` for every registered task, now and on each later registration,
    and `removed(spec)` on each unregistration (`envs_mjx.gym` keeps Gymnasium's ids so)."""
    _WATCHERS.append((added, removed))
    for spec in tuple(_TASKS.values()):
        added(spec)


class View(Mapping):
    """A read-only mapping computed from the registered tasks on every read: a table that
    follows the registry (`by_name`, `envs_mjx.gym.GYM_IDS`)."""

    def __init__(self, build: Callable[[], dict]):
        self._build = build

    def __getitem__(self, key):
        return self._build()[key]

    def __iter__(self) -> Iterator:
        return iter(self._build())

    def __len__(self) -> int:
        return len(self._build())

    def __repr__(self) -> str:
        return repr(self._build())


def by_name(field: str) -> View:
    """Task name -> that field of its spec, for every registered task (a live view:
    `by_name("title")["ball_run"]` is "Ball Run")."""
    return View(lambda: {name: getattr(spec, field) for name, spec in _TASKS.items()})


PRESETS = View(lambda: {p: {n: s.presets[p] for n, s in _TASKS.items() if p in s.presets}
                        for p in preset_names()})
"""Preset -> task name -> its EnvConfig, for every registered task (a live view)."""


def _check(spec: TaskSpec) -> None:
    name = spec.name
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise ValueError(f"task name {name!r}: lower case letters and digits in words "
                         "joined by single underscores")
    if not spec.presets:
        raise ValueError(f"task {name!r} has no presets")
    for preset, config in spec.presets.items():
        agent = getattr(config, "agent", None)
        if agent is not None and not isinstance(agent, type(spec.agent)):
            raise ValueError(f"task {name!r}, preset {preset!r}: agent must be a "
                             f"{type(spec.agent).__name__}, got {type(agent).__name__}")
    if not spec.xml_path.is_file():
        raise ValueError(f"task {name!r}: no MJCF file {spec.xml_path}")
    band = spec.safe_set
    if not isinstance(band, SafeBand) or band.axis not in (0, 1) or not band.limit > 0:
        raise ValueError(f"task {name!r}: safe_set must be a SafeBand with axis 0 or 1 and "
                         f"limit > 0, got {band!r}")
    size = spec.agent.observation_size + spec.task.extra_obs_size
    if any(not 0 <= d < size for d in spec.invariant_obs):
        raise ValueError(f"task {name!r}: invariant_obs {spec.invariant_obs} must be dims "
                         f"of its {size}-dim observation")
    taken = [n for n, s in _TASKS.items() if spec.gym_id and s.gym_id == spec.gym_id]
    if taken:
        raise ValueError(f"task {name!r}: Gymnasium id {spec.gym_id!r} is task {taken[0]!r}'s")
