"""FSRL's safe-RL baselines (PyTorch on tianshou), timed on the pybullet reference: the
peers of our trpo_lag, ppo_lag and cpo.

The trainer benchmark (`experiments.bench.trainers`) puts these beside ours, set up like
ours (`OURS`). FSRL's dependencies clash with the core install, so this module runs in an
environment of its own, .venv-fsrl (`make peers-fsrl`; `available`), and imports nothing
of ours that needs jax.
"""

from __future__ import annotations

import json
import os
import sys
import time

from experiments.bench.report import importable, installed_versions

PEERS = ("trpo_lag", "ppo_lag", "cpo")
"""FSRL's methods measured. FSRL (`fast-safe-rl` 0.1.0 on PyPI) is the PyTorch library
that has all three methods and was built around bullet-safety-gym. OmniSafe 0.5.0, the
other candidate, does not install here: safety-gymnasium pins pygame 2.1.0, which has no
Python 3.11 wheel and does not build without SDL, and with `--no-deps` safety-gymnasium
fails to import on Python 3.11 (a dataclass field with an ndarray default)."""
PACKAGES = ("torch", "fast-safe-rl", "tianshou", "bullet-safety-gym", "gymnasium", "numpy")
STEPS_PER_UPDATE = 2048
"""Our on-policy batch per seed and update (16 envs x 128 steps)."""
OURS = {
    "hidden": (64, 64),
    "gamma": 0.99,
    "gae_lambda": 0.97,
    "cost_limit": 10.0,
    "value_lr": 1e-3,
    "value_epochs": 10,
    "trpo_max_kl": 0.01,
    "cpo_max_kl": 0.001,
    "damping": 0.1,
    "backtrack_iters": 10,
    "backtrack_coef": 0.8,
    "ppo_clip": 0.2,
    "ppo_lr": 3e-4,
    "ppo_epochs": 10,
    "ppo_minibatches": 32,
    "ppo_max_grad_norm": 0.5,
}
"""Our defaults that the peers copy (written out: our configs need jax, this env has none).

Checked against our configs by tests/test_bench.py: [64, 64] networks (FSRL's are ReLU,
ours tanh), gamma 0.99, GAE lambda 0.97, one thread, and the cost limit of our bsg14
preset (10), the version of the task both run in the benchmark. TRPO-Lag and CPO: one
natural-gradient step on the whole batch per update (max KL 0.01 / 0.001, 10 CG
iterations, 10 backtracks by 0.8), then 10 full-batch critic steps (ours: 10 epochs of 8
minibatches, the same samples in fewer, larger steps, which favours the peer). PPO-Lag:
10 epochs of 64-sample minibatches (ours: 32 minibatches), clip 0.2, lr 3e-4, grad norm
0.5."""


def available() -> bool:
    """True when FSRL and the reference envs can be imported (in .venv-fsrl).

    FSRL needs numpy 1.x, tianshou 0.5 and wandb 0.14, which clash with the core install,
    so it lives in a virtual environment of its own without jax (`make peers-fsrl`
    creates it); nothing else in the project imports FSRL.
    """
    return importable("torch", "fsrl", "tianshou", "bullet_safety_gym")


def versions() -> dict:
    """Installed versions of the FSRL stack ({} when not installed)."""
    return installed_versions(PACKAGES)


def _make_agent(peer: str, env, seed: int, threads: int):
    from fsrl.agent import CPOAgent, PPOLagAgent, TRPOLagAgent
    from fsrl.utils import BaseLogger

    o = OURS
    common = {
        "logger": BaseLogger(),
        "cost_limit": o["cost_limit"],
        "device": "cpu",
        "thread": threads,
        "seed": seed,
        "hidden_sizes": o["hidden"],
        "gamma": o["gamma"],
        "gae_lambda": o["gae_lambda"],
    }
    natural = {  # TRPO-Lag's and CPO's natural-gradient step and critic
        "lr": o["value_lr"],
        "backtrack_coeff": o["backtrack_coef"],
        "max_backtracks": o["backtrack_iters"],
        "optim_critic_iters": o["value_epochs"],
    }
    if peer == "trpo_lag":
        return TRPOLagAgent(env, target_kl=o["trpo_max_kl"], **natural, **common)
    if peer == "cpo":
        return CPOAgent(
            env, target_kl=o["cpo_max_kl"], damping_coeff=o["damping"], **natural, **common
        )
    return PPOLagAgent(
        env,
        lr=o["ppo_lr"],
        eps_clip=o["ppo_clip"],
        max_grad_norm=o["ppo_max_grad_norm"],
        **common,
    )


def measure(
    peer: str, env_id: str, updates: int, repeats: int, seed: int = 0, threads: int = 1
) -> dict:
    """FSRL's `peer` learning on `env_id`: `repeats` timed runs of `updates`
    collect-and-update cycles each, after one untimed cycle (torch's first-call costs).

    FSRL collects whole episodes, so each update takes one episode from each of
    `round(2048 / episode length)` envs, the ~2,048 steps of our 16 envs x 128 steps
    (`STEPS_PER_UPDATE`). Returns the shape of `experiments.bench.peers`' results: per
    repeat, wall and CPU time, env steps, the time inside updates (`ms_per_update`) and
    the rest per env step (collection: env, acting, tianshou's buffers).
    """
    import bullet_safety_gym  # noqa: F401  (registers the Safety* envs)
    import gymnasium as gym
    import numpy as np
    from fsrl.data import FastCollector
    from tianshou.data import VectorReplayBuffer
    from tianshou.env import DummyVectorEnv

    from experiments.bench.timing import cpu_snapshot, disturbance

    # bullet-safety-gym draws spawns from numpy's global generator.
    np.random.seed(seed)
    probe = gym.make(env_id)
    episode = probe.spec.max_episode_steps
    n_envs = max(1, round(STEPS_PER_UPDATE / episode))
    envs = DummyVectorEnv([lambda: gym.make(env_id) for _ in range(n_envs)])
    agent = _make_agent(peer, probe, seed, threads)
    policy = agent.policy
    policy.train()
    buffer = VectorReplayBuffer(n_envs * episode, n_envs)
    collector = FastCollector(policy, envs, buffer, exploration_noise=True)
    if peer == "ppo_lag":
        batch, repeat = STEPS_PER_UPDATE // OURS["ppo_minibatches"], OURS["ppo_epochs"]
    else:
        batch, repeat = n_envs * episode, 1  # the whole batch in one minibatch

    def cycle() -> tuple[int, float]:
        # What FSRL's OnpolicyTrainer does per update, without its test episodes and logs.
        stats = collector.collect(n_episode=n_envs)
        t0 = time.perf_counter()
        policy.pre_update_fn(stats_train=stats, batch_size=batch, buffer=buffer)
        policy.update(0, buffer, batch_size=batch, repeat=repeat)
        policy.post_update_fn(stats_train=stats)
        collector.reset_buffer(keep_statistics=True)
        return int(stats["n/st"]), time.perf_counter() - t0

    t0 = time.perf_counter()
    cycle()
    warmup_s = time.perf_counter() - t0
    runs = []
    for _ in range(repeats):
        before = cpu_snapshot()
        steps, update_s = 0, 0.0
        for _ in range(updates):
            n, u = cycle()
            steps += n
            update_s += u
        after = cpu_snapshot()
        wall = after["wall"] - before["wall"]
        runs.append({
            "wall_s": wall,
            "env_steps": steps,
            "update_s": update_s,
            "updates": updates,
            "ms_per_update": 1e3 * update_s / updates,
            "ms_rest_per_step": 1e3 * (wall - update_s) / steps,
            **disturbance(before, after),
        })
    return {
        "peer": peer,
        "family": "fsrl",
        "env_id": env_id,
        "hidden": list(OURS["hidden"]),
        "n_envs": n_envs,
        "steps_per_update": n_envs * episode,
        "warmup_s": warmup_s,
        "runs": runs,
    }


DEFAULTS = {"peer": "trpo_lag", "env_id": "SafetyBallRun-v0", "size": 0, "repeats": 3,
            "threads": 1, "seed": 0}
DOCS = {"peer": f"which peer: {', '.join(PEERS)}", "env_id": "the reference's env id",
        "size": "collect-and-update cycles per repeat (0: the default, 3)",
        "repeats": "timed repeats", "threads": "torch threads", "seed": "seed"}


def main(argv: list[str] | None = None) -> int:
    """One FSRL peer measurement (key=value words, `DOCS`), printed as one JSON line.

        make peers-fsrl    (creates .venv-fsrl, the environment this module runs in)
        .venv-fsrl/bin/python -m experiments.bench.fsrl_peers peer=cpo env_id=SafetyCarRun-v0

    `experiments.bench.peers.measure` runs it with .venv-fsrl's Python in a pinned
    subprocess; `size=0` is the default, 3 cycles per repeat.
    """
    from experiments.cli import parse_overrides

    args = parse_overrides(sys.argv[1:] if argv is None else argv, DEFAULTS, DOCS,
                           choices={"peer": PEERS})
    if not available():
        print("error: FSRL is not installed in this environment (make peers-fsrl, "
              "then run it with .venv-fsrl/bin/python)", file=sys.stderr)
        return 2
    import warnings

    warnings.filterwarnings("ignore")  # tianshou and gym 0.26 warn at import
    from experiments.bench.timing import die_with_parent, exclusive

    die_with_parent()
    import torch

    with exclusive():
        res = measure(args["peer"], args["env_id"], args["size"] or 3, args["repeats"],
                      args["seed"], args["threads"])
    res.update(threads=torch.get_num_threads(), versions=versions(), pid=os.getpid())
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
