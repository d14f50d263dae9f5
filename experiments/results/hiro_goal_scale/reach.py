"""How far the ball travels in one HIRO window (c = 10 env steps) on each preset, from the
env itself (envs_mjx.make(task, preset)): the reach that HIRO's goal range is measured
against.

    .venv/bin/python experiments/results/hiro_goal_scale/reach.py

1. Full push straight ahead (a = [1, 0], Ball Run's open floor, no walls) from rest: the
   displacement in each successive window until top speed, in metres.
2. Ball Circle, a controller that follows the circle of radius 7 clockwise (the reward's
   direction) at a commanded speed v*: the steady per-window displacement (chord) and the
   per-step reward it earns, for the v* that earns the most.
3. Every task on its own dt: full push from rest (the car: throttle of either sign, the
   farther), the first and the top per-window displacement, beside the goal range
   params.run_defaults gives it on each preset, in metres (x 10: the goal lives on
   0.1 * xy).

Prints; writes nothing.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import envs_mjx
from shrl_jax.algos.hiro import HIROConfig
from shrl_jax.params import goal_range_scale, run_defaults

C = HIROConfig().c


def rollout(env, xy, policy, steps, params=None):
    """Positions [..., steps + 1, 2] and rewards [..., steps] of a deterministic controller
    `policy(params, pos, vel)`, vmapped over the leading axis of `params` (None: one run)."""
    qpos = env.agent.initial_qpos(jnp.asarray(xy, jnp.float32), jax.random.PRNGKey(0),
                                  env._qpos0)  # the car draws its joints: a fixed key

    def one(theta):
        state = env.reset_to(qpos)

        def body(state, _):
            pos, vel = env.agent.kinematics(state.pipeline_state)
            nxt = env.step(state, policy(theta, pos[:2], vel[:2]))
            return nxt, (env.agent.kinematics(nxt.pipeline_state)[0][:2], nxt.reward)

        _, (xy_t, rew) = jax.lax.scan(body, state, None, length=steps)
        start = env.agent.kinematics(state.pipeline_state)[0][:2]
        return jnp.concatenate([start[None], xy_t]), rew

    if params is None:
        xy_t, rew = jax.jit(one)(jnp.zeros(()))
    else:
        xy_t, rew = jax.jit(jax.vmap(one))(params)
    return np.asarray(xy_t), np.asarray(rew)


def window_steps(xy):
    """The displacement ||xy_{t+c} - xy_t|| of each successive window."""
    ends = xy[::C]
    return np.linalg.norm(np.diff(ends, axis=0), axis=-1)


def circle_policy(radius=7.0, kv=2.0, kr=1.0):
    def policy(v_star, p, v):
        r = jnp.linalg.norm(p) + 1e-9
        out = p / r
        tangent = jnp.array([p[1], -p[0]]) / r  # clockwise: the reward's direction
        v_des = v_star * tangent + kr * (radius - r) * out
        # centripetal feed-forward (effective mass of a rolling ball 0.42 kg, 3.5 N/unit)
        a = kv * (v_des - v) / 3.5 - 0.42 * v_star**2 / radius / 3.5 * out
        return jnp.clip(a, -1.0, 1.0)

    return policy


def main():
    print(f"window c = {C} steps")
    for preset in ("original", "bsg14"):
        t_win = C * envs_mjx.make("ball_circle", preset).dt
        # 1. straight full push at Ball Circle's dt, on the open floor of Ball Run
        env = envs_mjx.make("ball_run", preset, dt=envs_mjx.make("ball_circle", preset).dt)
        secs = 8.0
        push = lambda _, p, v: jnp.array([1.0, 0.0])  # noqa: E731
        xy, _ = rollout(env, [0.0, 0.0], push, int(secs / env.dt))
        w = window_steps(xy)
        print(f"\n{preset}: Ball Circle dt {env.dt:.4f} s, window {t_win:.3f} s")
        print(f"  full push from rest, metres per window: first {w[0]:.2f}, second "
              f"{w[1]:.2f}, after 2 s {w[int(2 / t_win)]:.2f}, at {secs:.0f} s {w[-1]:.2f} "
              f"(top speed {w[-1] / t_win:.1f} m/s)")
        # 2. following the circle
        env = envs_mjx.make("ball_circle", preset)
        speeds = np.arange(3.0, 12.1, 0.5)
        steps = int(20.0 / env.dt)
        xys, rews = rollout(env, [0.0, 7.0], circle_policy(), steps, jnp.asarray(speeds))
        half = steps // 2  # the second 10 s: steady
        per_step = rews[:, half:].mean(axis=1)
        i = int(np.argmax(per_step))
        r = np.linalg.norm(xys[i, half:], axis=-1)
        best = (speeds[i], per_step[i], window_steps(xys[i, half:]).mean(), r.min(), r.max())
        v_star, per_step, chord, rmin, rmax = best
        print(f"  circle at its best commanded speed {v_star:.1f} m/s: reward {per_step:.2f} "
              f"per step ({per_step * env.episode_length:.0f} per {env.episode_length}-step "
              f"episode), {chord:.2f} m per window (chord), radius {rmin:.2f}-{rmax:.2f}")
    print("\nfull push from rest on each task's own dt (Ball Circle's on the open floor), "
          "metres per window, and each run default's goal range:")
    for env_name in ("ball_circle", "ball_run", "car_run"):
        for preset in ("original", "bsg14"):
            dt = envs_mjx.make(env_name, preset).dt
            env = envs_mjx.make("ball_run" if env_name == "ball_circle" else env_name, preset,
                                dt=dt)
            t_win = C * dt
            secs = 8.0
            pushes = jnp.array([[1.0, 0.0], [-1.0, 0.0]])  # the car's throttle sign: both
            xys, _ = rollout(env, [0.0, 0.0], lambda a, p, v: a, int(secs / dt), pushes)
            w = np.stack([window_steps(x) for x in xys])
            w = w[int(np.argmax(w[:, -1]))]
            d = run_defaults("hiro", env_name, preset)
            g = 10 * d["hiro.goal_range"]
            print(f"  {env_name:12s} {preset:9s} window {t_win:.3f} s: first {w[0]:.2f} m, "
                  f"top {w[-1]:.2f} m ({w[-1] / t_win:.1f} m/s); goal_range "
                  f"{d['hiro.goal_range']:.4g} = {g:.3g} m = {g / w[-1]:.2f} x top "
                  f"(scale {goal_range_scale(env_name, preset):g})")


if __name__ == "__main__":
    main()
