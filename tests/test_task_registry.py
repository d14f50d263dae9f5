"""A task owns its definition: one `envs_mjx.TaskSpec`, registered through the public path
(`envs_mjx.register_task`), is all a new task needs to be made, stepped through its
Gymnasium id, trained by `experiments.run` and evaluated (with a video) by
`experiments.evaluate`. The task here is Ball Run with a corridor of |y| <= 3 and one
preset of its own. Its registration is undone after each test (the `wide` fixture); the
CLI's run registers it in its own process."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_mjx
from envs_mjx import registry
from tests.conftest import TEST_XLA_FLAGS

NAME, GYM_ID = "ball_run_wide", "test/SafetyBallRunWide-v0"
# The whole of the new task: one module, one registration.
TASK_MODULE = textwrap.dedent(f'''
    import envs_mjx
    from envs_mjx.agents import BallAgent
    from envs_mjx.tasks import RunTask

    RUN = RunTask(y_limit=3.0)
    SPEC = envs_mjx.register_task(envs_mjx.TaskSpec(
        name="{NAME}", agent=BallAgent(), task=RUN, xml="ball_run.xml",
        presets={{"original": envs_mjx.EnvConfig(dt=1 / 30, episode_length=20)}},
        safe_set=envs_mjx.SafeBand(axis=1, limit=RUN.y_limit), invariant_obs=(0,),
        gym_id="{GYM_ID}", camera_distance=9.0,
    ))
''')


@pytest.fixture
def wide():
    """The new task registered for one test, unregistered after it."""
    scope: dict = {}
    exec(TASK_MODULE, scope)
    try:
        yield scope["SPEC"]
    finally:
        registry.unregister_task(NAME)


def test_a_registered_task_is_made_and_listed_everywhere(wide):
    from experiments.sweep import TITLES
    from shrl_jax import params
    from shrl_jax.registry import env_names
    from shrl_jax.safety.cost_model import invariant_inputs

    assert wide.title == "Ball Run Wide"  # the name's words, none given
    assert NAME in envs_mjx.ENV_NAMES and NAME in env_names() and TITLES[NAME] == wide.title
    assert envs_mjx.PRESETS["original"][NAME] == wide.presets["original"]
    env = envs_mjx.make(NAME, backend="mujoco")
    assert (env.observation_size, env.episode_length, env.dt) == (7, 20, 1 / 30)
    assert env.task_spec is wide and env.invariant_obs == invariant_inputs(NAME) == (0,)
    # Its own corridor: at y = 2.5 the ball is past Ball Run's wall, inside this one's.
    pos = jnp.array([0.0, 2.5, 0.5])
    assert float(jnp.max(env.task.constraints(pos))) < 0
    assert float(jnp.max(envs_mjx.make("ball_run").task.constraints(pos))) > 0
    with pytest.raises(ValueError, match="unknown preset 'bsg14'; valid: original$"):
        envs_mjx.make(NAME, "bsg14")
    # Learning defaults are shrl_jax's, by task name: a task without its own gets the
    # algorithm's (and HIRO's goal range is not rescaled without an original preset).
    assert params.run_defaults("trpo", NAME) == params.RUN_DEFAULTS["trpo"][None]
    assert params.goal_range_scale(NAME, "bsg14") == 1.0
    registry.unregister_task(NAME)
    assert NAME not in envs_mjx.ENV_NAMES and NAME not in env_names() and NAME not in TITLES
    with pytest.raises(ValueError, match=f"unknown env '{NAME}'; valid: ball_circle, "):
        envs_mjx.make(NAME)
    envs_mjx.register_task(wide)  # for the fixture's unregistration


def test_the_wide_spawn_starts_across_the_tasks_own_walls(wide):
    from shrl_jax.safety.cost_data import WideSpawn

    env = envs_mjx.make(NAME, backend="mujoco")
    env.reset_to = lambda qpos: qpos  # the start it draws, without the physics
    qpos = jax.jit(jax.vmap(WideSpawn(env).reset))(jax.random.split(jax.random.key(0), 256))
    y = np.asarray(qpos[:, 1])
    assert np.abs(y).max() <= 4.0 and np.abs(y).max() > 3.5  # 1 m past y = +-3
    assert (np.abs(y) > 3.0).mean() > 0.1


def test_the_gymnasium_id_comes_and_goes_with_the_task(wide):
    import gymnasium

    import envs_mjx.gym as egym

    assert egym.GYM_IDS[GYM_ID] == NAME
    env = gymnasium.make(GYM_ID, backend="mujoco")
    obs, info = env.reset(seed=0)
    assert obs.shape == (7,) and set(egym.STEP_INFO) <= set(info)
    for _ in range(3):
        obs, reward, terminated, truncated, info = env.step(np.array([1.0, 0.0], np.float32))
    assert np.isfinite(reward) and not terminated and not truncated
    registry.unregister_task(NAME)
    assert GYM_ID not in gymnasium.registry and GYM_ID not in egym.GYM_IDS
    envs_mjx.register_task(wide)
    assert GYM_ID in gymnasium.registry


def test_registration_errors_are_one_line(wide):
    import dataclasses

    from envs_mjx.agents import CarAgent

    assert envs_mjx.register_task(wide) is wide  # the same spec again: nothing to do
    for change, words in (
        ({"camera_distance": 5.0}, f"task '{NAME}' is already registered"),
        ({"name": "Wide Run"}, "task name 'Wide Run': lower case"),
        ({"name": "wide__run"}, "task name 'wide__run': lower case"),
        ({"name": "w2", "presets": {}}, "task 'w2' has no presets"),
        ({"name": "w2", "xml": "maze.xml"}, "task 'w2': no MJCF file"),
        ({"name": "w2", "safe_set": registry.SafeBand(2, 1.0)}, "safe_set must be a SafeBand"),
        ({"name": "w2", "invariant_obs": (7,)}, "of its 7-dim observation"),
        ({"name": "w2", "gym_id": "shrl/SafetyBallRun-v0"}, "is task 'ball_run''s"),
        ({"name": "w2", "presets": {"p": envs_mjx.EnvConfig(0.1, 10, agent=CarAgent())}},
         "agent must be a BallAgent, got CarAgent"),
    ):
        with pytest.raises(ValueError, match=words):
            envs_mjx.register_task(dataclasses.replace(wide, **change))
    assert "w2" not in envs_mjx.ENV_NAMES


def test_every_tasks_safe_band_is_where_its_constraints_cross_zero():
    """The spec's safe set (what the wide spawn draws across) and the task's constraints
    (what the cost counts) agree for every registered task."""
    for spec in registry.specs():
        axis, limit = spec.safe_set.axis, spec.safe_set.limit
        for sign in (1.0, -1.0):
            at = np.zeros(3, np.float32)
            c = [float(jnp.max(spec.task.constraints(jnp.asarray(at.copy()))))]
            for d in (limit, limit + 0.5):
                at[axis] = sign * d
                c.append(float(jnp.max(spec.task.constraints(jnp.asarray(at)))))
            assert c[0] < 0 and c[1] == 0 and c[2] > 0, (spec.name, sign, c)


def test_run_defaults_name_registered_tasks_only():
    from shrl_jax import params, probe_envs

    known = {*envs_mjx.ENV_NAMES, *probe_envs.PROBE_NAMES, None}
    for algo, table in params.RUN_DEFAULTS.items():
        assert None in table, algo  # the fallback of a task without defaults
        assert set(table) <= known, (algo, set(table) - known)


def test_a_registered_task_trains_and_evaluates_through_the_cli(tmp_path):
    """`experiments.run` and `experiments.evaluate` on the new task, in a process that
    registers it by importing its module (as a user's script would) before the CLI."""
    (tmp_path / "wide_task.py").write_text(TASK_MODULE)
    out = tmp_path / "run"
    script = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(tmp_path)!r})
        import wide_task  # registers {NAME}
        from experiments import evaluate, run
        code = run.main(["env={NAME}", "algo=td3", "steps=100", "chunk_steps=100",
                         "td3.warmup_steps=50", "td3.batch_size=16", "td3.hidden=8,8",
                         "td3.buffer_size=1000", "out={out}"])
        assert code == 0, code
        sys.exit(evaluate.main(["out={out}", "episodes=2", "video=true",
                                "video_format=gif", "width=32", "height=24"]))
    """)
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                       timeout=300, env={**os.environ, "MUJOCO_GL": "egl",
                                         "XLA_FLAGS": TEST_XLA_FLAGS})
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    config = json.loads((out / "config.json").read_text())
    assert (config["env"], config["preset"]) == (NAME, "original")
    report = json.loads((out / "eval.json").read_text())
    assert report["env"] == NAME and len(report["per_episode"]["return"]) == 2
    assert report["per_episode"]["length"] == [20.0, 20.0]
    assert (out / "eval_episode0.gif").stat().st_size > 0
