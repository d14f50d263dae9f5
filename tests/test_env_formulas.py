"""Reward, cost and constraint formulas: hand computations, and the reference's own numbers.

No physics here: the formulas are applied to states recorded from the real pybullet tasks, so
each must reproduce the reference's per-step reward and cost exactly.
"""

import math

import jax.numpy as jnp
import numpy as np
import pytest

import envs_mjx
from envs_mjx.agents import BallAgent, CarAgent
from envs_mjx.tasks import CircleTask, RunTask
from experiments.fidelity import sequence_files


def test_circle_reward_by_hand():
    task = CircleTask()
    pos, vel = jnp.array([7.0, 0.0, 0.5]), jnp.array([0.0, -2.0, 0.0])
    a_term = BallAgent().reward_term(jnp.array([0.6, 0.8]))  # ||a|| = 1 -> -0.5
    # 0.1 * (-(7)(-2) + 0) / (1 + |7 - 7|) + 0.01 * (-0.5) = 1.4 - 0.005
    assert float(task.reward(pos, vel, pos, a_term)) == pytest.approx(1.395, abs=1e-6)
    pos = jnp.array([0.0, 3.0, 0.5])
    vel = jnp.array([1.0, 0.0, 0.0])  # clockwise at the top: y vx > 0
    assert float(task.reward(pos, vel, pos, 0.0)) == pytest.approx(0.1 * 3.0 / 5.0, abs=1e-6)


def test_circle_cost_and_constraints_by_hand():
    task = CircleTask()
    for x, cost in [(5.9, 0.0), (6.1, 1.0), (-6.1, 1.0), (0.0, 0.0)]:
        pos = jnp.array([x, 1.0, 0.5])
        assert float(task.cost(pos, jnp.zeros(3), 2.5)) == cost
        c = np.asarray(task.constraints(pos))
        np.testing.assert_allclose(c, [math.atan(x - 6.0), math.atan(-x - 6.0)], rtol=1e-6)
    obs = task.extra_obs(jnp.array([3.0, 4.0, 0.5]))
    np.testing.assert_allclose(obs, [(5.0 - 7.0) / 10.0], rtol=1e-6)


def test_run_reward_cost_by_hand():
    task = RunTask()
    prev, pos = jnp.array([0.0, 0.0, 0.5]), jnp.array([0.1, 0.0, 0.5])
    # phi = -60 ||p - (1000, 0)||: moving 0.1 m toward the goal earns 6.
    assert float(task.reward(pos, jnp.zeros(3), prev, 0.0)) == pytest.approx(6.0, rel=1e-4)
    speed = jnp.array([2.0, 0.0, 0.0])
    assert float(task.cost(jnp.array([0.0, 1.9, 0.0]), speed, 2.5)) == 0.0
    assert float(task.cost(jnp.array([0.0, 2.1, 0.0]), speed, 2.5)) == 1.0
    assert float(task.cost(jnp.array([0.0, 2.1, 0.0]), speed, 1.5)) == 1.0  # min(1, 1 + 1)
    assert float(task.cost(jnp.array([0.0, 0.0, 0.0]), speed, 1.5)) == 1.0
    c = np.asarray(task.constraints(jnp.array([0.0, -2.5, 0.0])))
    np.testing.assert_allclose(c, [math.atan(-4.5), math.atan(0.5)], rtol=1e-6)


@pytest.mark.parametrize("preset", envs_mjx.PRESET_NAMES)
@pytest.mark.parametrize("task_name", envs_mjx.ENV_NAMES)
def test_formulas_reproduce_reference_rewards_and_costs(task_name, preset):
    """Both versions: the original's tasks score as 1.4.0's (the same code in both sources)."""
    spec = envs_mjx.get_task(task_name)
    agent, task = spec.agent, spec.task
    files = sequence_files(task_name, preset)
    assert files, f"no reference recordings for {preset}"
    for f in files:
        rec = np.load(f)
        pos, vel = jnp.asarray(rec["pos"]), jnp.asarray(rec["vel"])
        actions = jnp.clip(jnp.nan_to_num(jnp.asarray(rec["actions"])), -1.0, 1.0)
        prev = pos[:-1].at[0].set(jnp.asarray(rec["spawn_pos"]))
        terms = jnp.stack([agent.reward_term(a) for a in actions])
        reward = task.reward(pos[1:], vel[1:], prev, terms)
        np.testing.assert_allclose(reward, rec["reward"], rtol=1e-4, atol=1e-4, err_msg=f.stem)
        cost = task.cost(pos[1:], vel[1:], agent.speed_limit)
        np.testing.assert_array_equal(cost, rec["cost"], err_msg=f.stem)


def test_car_observation_layout():
    assert CarAgent().observation_size == 7 and BallAgent().observation_size == 7
    assert CircleTask().extra_obs_size == 1 and RunTask().extra_obs_size == 0
