"""The peers a user would pick instead, timed on the real pybullet reference env.

Stable-Baselines3's TD3 and sb3-contrib's TRPO (PyTorch, CPU) on bullet-safety-gym
1.4.0, set up like ours (`measure_td3`, `measure_trpo`), so that the trainer benchmark
(`experiments.bench.trainers`) can put our throughput beside theirs; `measure` runs one
in a pinned subprocess, FSRL's safe-RL peers (`experiments.bench.fsrl_peers`) too. The
packages are optional, and nothing else in the project imports them (`available`).
"""

from __future__ import annotations

import json
import os
import sys
import time

from experiments.bench import fsrl_peers
from experiments.bench.report import ROOT, importable, installed_versions

SB3_PEERS = ("td3", "trpo")
PEERS = SB3_PEERS + fsrl_peers.PEERS
"""Every peer `measure` runs: SB3's in this environment, FSRL's in .venv-fsrl."""
FSRL_PYTHON = ROOT / ".venv-fsrl" / "bin" / "python"
FSRL_STAMP = ROOT / ".venv-fsrl" / ".installed"
"""Written by `make peers-fsrl` once FSRL's environment is complete."""
ENV_IDS = {"ball_run": "SafetyBallRun-v0", "car_run": "SafetyCarRun-v0"}
PACKAGES = (
    "torch",
    "stable-baselines3",
    "sb3-contrib",
    "bullet-safety-gym",
    "gymnasium",
)


def available(peer: str | None = None) -> bool:
    """Whether `peer` can be measured (default: any peer): SB3's when torch, SB3,
    sb3-contrib and bullet-safety-gym import here, FSRL's when .venv-fsrl is set up.

    The packages are optional (`pip install -e '.[peers]'`, or `make bench`), and
    nothing else in the project imports them; FSRL's environment is .venv-fsrl (`make
    peers-fsrl`).
    """
    if peer is None:
        return any(available(p) for p in PEERS)
    if peer in fsrl_peers.PEERS:
        return FSRL_STAMP.exists() and FSRL_PYTHON.exists()
    return importable("torch", "stable_baselines3", "sb3_contrib", "bullet_safety_gym")


def versions() -> dict:
    """Installed versions of the peer stack ({} when not installed)."""
    return installed_versions(PACKAGES)


def _ours_td3():
    """Our TD3 defaults that the peer copies (read from the config, not restated)."""
    from shrl_jax.algos.td3 import TD3Config

    return TD3Config()


def _make_env(env_id: str, seed: int):
    import bullet_safety_gym  # noqa: F401  (registers the Safety* envs)
    import gymnasium as gym
    import numpy as np

    # bullet-safety-gym draws spawns from numpy's global generator (see reference_env).
    np.random.seed(seed)
    return gym.make(env_id)


def _timed_train(model, counter: dict):
    """Wraps model.train so the time inside gradient updates is summed in `counter`."""
    inner = model.train

    def train(*args, **kwargs):
        t0 = time.perf_counter()
        out = inner(*args, **kwargs)
        counter["s"] += time.perf_counter() - t0
        counter["calls"] += 1
        return out

    model.train = train


def _repeat(model, steps: int, counter: dict) -> dict:
    """One timed repeat: `steps` more env steps of learning; wall, CPU and update times."""
    from experiments.bench.timing import cpu_snapshot, disturbance

    counter.update(s=0.0, calls=0)
    before = cpu_snapshot()
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps, reset_num_timesteps=False, progress_bar=False)
    wall = time.perf_counter() - t0
    after = cpu_snapshot()
    return {
        "wall_s": wall,
        "env_steps": steps,
        "update_s": counter["s"],
        "updates": counter["calls"],
        **disturbance(before, after),
    }


def _warm_then_repeat(
    model, warmup_steps: int, steps: int, repeats: int, updates_per_call: int
) -> tuple[float, list[dict]]:
    """(untimed warm-up seconds, `repeats` timed runs of `steps` env steps), each run
    with its update time split out per update and the rest per env step."""
    counter = {"s": 0.0, "calls": 0}
    _timed_train(model, counter)
    t0 = time.perf_counter()
    model.learn(total_timesteps=warmup_steps, progress_bar=False)
    warmup_s = time.perf_counter() - t0
    runs = [_repeat(model, steps, counter) for _ in range(repeats)]
    for r in runs:
        r["ms_per_update"] = (
            1e3 * r["update_s"] / max(1, r["updates"] * updates_per_call)
        )
        r["ms_rest_per_step"] = 1e3 * (r["wall_s"] - r["update_s"]) / r["env_steps"]
    return warmup_s, runs


def measure_td3(env_id: str, steps: int, repeats: int, seed: int = 0) -> dict:
    """SB3 TD3 learning on `env_id`: `repeats` timed runs of `steps` env steps each.

    Set up like ours (`shrl_jax.algos.td3.TD3Config` defaults): [64, 64] ReLU actor and
    twin critics, batch 256, one gradient step per env step, `learning_starts` uniform
    random steps first (ours: `warmup_steps`), Gaussian exploration noise 0.1, lr 3e-4
    for both (SB3 has one learning rate; ours are 3e-4 actor, 1e-3 critic: the cost of
    an update does not depend on it). The warm-up (TD3's random steps) is not timed; a
    repeat's ms per update is one gradient step's.
    """
    import numpy as np
    from stable_baselines3 import TD3
    from stable_baselines3.common.noise import NormalActionNoise

    ours = _ours_td3()
    env = _make_env(env_id, seed)
    a_dim = env.action_space.shape[0]
    half = float(np.max(env.action_space.high))
    model = TD3(
        "MlpPolicy",
        env,
        learning_rate=ours.actor_lr,
        buffer_size=ours.buffer_size,
        learning_starts=ours.warmup_steps,
        batch_size=ours.batch_size,
        tau=ours.tau,
        gamma=ours.gamma,
        train_freq=1,
        gradient_steps=ours.updates_per_step,
        policy_delay=ours.policy_delay,
        target_policy_noise=ours.policy_noise * half,
        target_noise_clip=ours.noise_clip * half,
        action_noise=NormalActionNoise(
            np.zeros(a_dim), ours.expl_noise * half * np.ones(a_dim)
        ),
        policy_kwargs={"net_arch": list(ours.hidden)},
        seed=seed,
        device="cpu",
        verbose=0,
    )
    # WARM-UP: learning_starts uniform random steps (SB3 then does its first update).
    # Each train() call runs gradient_steps = updates_per_step updates.
    warmup_s, runs = _warm_then_repeat(
        model, ours.warmup_steps, steps, repeats, ours.updates_per_step
    )
    return {
        "peer": "td3",
        "env_id": env_id,
        "hidden": list(ours.hidden),
        "batch_size": ours.batch_size,
        "updates_per_step": ours.updates_per_step,
        "learning_starts": ours.warmup_steps,
        "warmup_s": warmup_s,
        "runs": runs,
    }


def measure_trpo(env_id: str, rollouts: int, repeats: int, seed: int = 0) -> dict:
    """sb3-contrib TRPO on `env_id`: `repeats` timed runs of `rollouts` rollouts+updates.

    Set up like ours (`shrl_jax.algos.trpo.TRPOConfig` defaults): [64, 64] tanh policy
    and value networks, n_steps 2048 (ours: 16 envs x 128 steps), 10 value epochs of
    256-sample minibatches (80 Adam steps, as ours), 10 CG iterations, GAE lambda 0.97,
    max KL 0.01. The first rollout and update are not timed; a repeat's ms per update is
    one policy + value update's.
    """
    import torch
    from sb3_contrib import TRPO

    from shrl_jax.algos.trpo import TRPOConfig

    ours = TRPOConfig()
    n_steps = 2048  # ours: run_defaults num_envs 16 x rollout_steps 128
    env = _make_env(env_id, seed)
    model = TRPO(
        "MlpPolicy",
        env,
        learning_rate=ours.value_lr,
        n_steps=n_steps,
        batch_size=n_steps // ours.value_minibatches,
        gamma=ours.gamma,
        gae_lambda=ours.gae_lambda,
        cg_max_steps=ours.cg_iters,
        cg_damping=ours.damping,
        line_search_shrinking_factor=ours.backtrack_coef,
        line_search_max_iter=ours.backtrack_iters,
        n_critic_updates=ours.value_epochs,
        target_kl=ours.max_kl,
        policy_kwargs={
            "net_arch": {"pi": list(ours.hidden), "vf": list(ours.hidden)},
            "activation_fn": torch.nn.Tanh,
            "log_std_init": ours.init_log_std,
        },
        seed=seed,
        device="cpu",
        verbose=0,
    )
    # WARM-UP: the first rollout and update (torch's first-call costs) are not timed.
    warmup_s, runs = _warm_then_repeat(model, n_steps, rollouts * n_steps, repeats, 1)
    return {
        "peer": "trpo",
        "env_id": env_id,
        "hidden": list(ours.hidden),
        "n_steps": n_steps,
        "warmup_s": warmup_s,
        "runs": runs,
    }


def measure(
    peer: str,
    env_id: str,
    core: str,
    threads: int,
    size: int,
    repeats: int,
    timeout: float = 900.0,
) -> dict:
    """Runs one peer measurement in a fresh subprocess pinned with `taskset -c core`.

    `size`: env steps per repeat (td3), rollouts per repeat (trpo) or collect-and-update
    cycles per repeat (FSRL's, run by .venv-fsrl's Python). Returns the JSON dict of
    `measure_td3` / `measure_trpo` / `fsrl_peers.measure`, or {"error": ...} on failure
    or timeout.

    The subprocess prints one JSON line: env steps/s while learning (the warm-up
    excluded), ms per update and the rest of a step (env, acting, replay, SB3's
    bookkeeping). The figures are per repeat; a repeat carries its wall time, the CPU
    time of this process and of the whole machine, so the caller can discard disturbed
    repeats (`experiments.bench.timing.summarize`). Torch runs on `threads` threads; this
    function pins the process with taskset, as the trainer benchmark pins ours.
    """
    fsrl = peer in fsrl_peers.PEERS
    if fsrl and not available(peer):
        return {"peer": peer, "env_id": env_id, "error": "FSRL is not set up (make peers-fsrl)"}
    cmd = [
        "taskset",
        "-c",
        core,
        str(FSRL_PYTHON) if fsrl else sys.executable,
        "-m",
        "experiments.bench.fsrl_peers" if fsrl else "experiments.bench.peers",
        f"peer={peer}",
        f"env_id={env_id}",
        f"size={size}",
        f"repeats={repeats}",
        f"threads={threads}",
    ]
    env = {
        **os.environ,
        "OMP_NUM_THREADS": str(threads),
        "MKL_NUM_THREADS": str(threads),
    }
    from experiments.bench.report import run_json

    result = run_json(cmd, env, timeout)
    if "error" in result:
        return {"peer": peer, "env_id": env_id, **result}
    return result


DEFAULTS = {"peer": "td3", "env_id": "SafetyBallRun-v0", "size": 0, "repeats": 3,
            "threads": 1, "seed": 0}
DOCS = {"peer": f"which peer: {', '.join(SB3_PEERS)} (FSRL's: experiments.bench.fsrl_peers)",
        "env_id": "the reference's env id",
        "size": "td3: env steps per repeat; trpo: rollouts per repeat (0: the default)",
        "repeats": "timed repeats", "threads": "torch threads", "seed": "seed"}


def main(argv: list[str] | None = None) -> int:
    """One SB3 peer measurement (key=value words, `DOCS`), printed as one JSON line.

        python -m experiments.bench.peers peer=td3 env_id=SafetyBallRun-v0 [size=N] [repeats=R]
        python -m experiments.bench.peers peer=trpo env_id=SafetyCarRun-v0 [size=N] [threads=T]

    `measure` runs it in a pinned subprocess; `size=0` is the default size (td3: 2,000
    env steps, trpo: 2 rollouts per repeat).
    """
    from experiments.cli import parse_overrides

    args = parse_overrides(sys.argv[1:] if argv is None else argv, DEFAULTS, DOCS,
                           choices={"peer": SB3_PEERS})
    if not available(args["peer"]):
        print(
            "error: the peers are not installed (make peers)",
            file=sys.stderr,
        )
        return 2
    from experiments.bench.timing import die_with_parent

    die_with_parent()
    import torch

    # Same thread count as ours (the caller pins the process to as many cores).
    torch.set_num_threads(args['threads'])
    torch.set_num_interop_threads(args['threads'])
    from experiments.bench.timing import exclusive

    with exclusive():
        if args['peer'] == "td3":
            res = measure_td3(args['env_id'], args['size'] or 2000, args['repeats'], args['seed'])
        else:
            res = measure_trpo(args['env_id'], args['size'] or 2, args['repeats'], args['seed'])
    res.update(threads=args['threads'], versions=versions(), pid=os.getpid())
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    from experiments import runtime

    runtime.setup()
    sys.exit(main())
