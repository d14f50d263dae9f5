"""Env steps per second through the Gymnasium API: the MJX tasks as a single env
(`gymnasium.make`) and as a vector env at a few batch sizes (`gymnasium.make_vec`), next to
the pybullet reference's single env, all on uniformly random actions with resets included.

    python -m experiments.bench.gym_speed [env=ball_run] [num_envs=16,256,1024] [help]

This is what a NumPy or PyTorch learner sees: one host round trip per step() call, arrays
copied out. The reference (bullet-safety-gym 1.4.0) is timed in this interpreter when it is
installed here (`make reference` does, beside gymnasium 1.4), or in `reference_python=`
(another environment's Python, e.g. one with the gymnasium 0.28 its metadata pins). Figures are medians of the repeats that no other process
disturbed (experiments.bench.timing). Prints a markdown table.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np

from experiments.bench.envs import REFERENCE_IDS, reference_speed
from experiments.bench.envs import _worker as scan_worker
from experiments.bench.report import ROOT, machine_stamp
from experiments.bench.timing import summarize, timed_repeats
from experiments.cli import parse_overrides

DEFAULTS = {
    "env": "ball_run",
    "preset": "bsg14",
    "num_envs": (16, 256, 1024),
    "single_steps": 5000,
    "calls": 500,
    "repeats": 5,
    "reference": True,
    "reference_python": "",
    "scan": False,
}
DOCS = {
    "env": "the task: ball_circle, ball_run or car_run",
    "preset": "the MJX timing (bsg14 is the reference package's)",
    "num_envs": "vector env batch sizes, comma-separated",
    "single_steps": "env steps per timed repeat of a single env (ours and the reference)",
    "calls": "step() calls per timed repeat of a vector env",
    "repeats": "clean timed repeats per figure (median)",
    "reference": "also time the pybullet reference's single env",
    "reference_python": "a Python with bullet-safety-gym installed (empty: this one)",
    "scan": "also time each batch as one jitted rollout, no Gymnasium (preset bsg14 only)",
}


def _time_env(env, n_steps: int, num_envs: int, repeats: int, reset_on_end: bool) -> dict:
    """Steps `env` with pre-drawn random actions: the first reset and one full episode
    untimed (compiles or loads every program, the autoreset's too), then timed repeats."""
    actions = np.random.default_rng(0).uniform(-1, 1, (n_steps, *env.action_space.shape))
    actions = actions.astype(np.float32)
    t0 = time.perf_counter()
    env.reset(seed=0)
    env.step(actions[0])
    first_s = time.perf_counter() - t0
    for a in actions[: env.unwrapped.episode_length + 2]:
        _, _, terminated, truncated, _ = env.step(a)
        if reset_on_end and (terminated or truncated):
            env.reset()

    def run_once():
        t0 = time.perf_counter()
        for a in actions:
            _, _, terminated, truncated, _ = env.step(a)
            if reset_on_end and (terminated or truncated):
                env.reset()
        wall = time.perf_counter() - t0
        return {"wall_s": wall, "rate": num_envs * n_steps / wall}

    runs = timed_repeats(run_once, repeats)
    stats = summarize([r["rate"] for r in runs], [r["disturbed"] for r in runs], repeats)
    return {**stats, "first_s": first_s}


def _reference_elsewhere(python: str, env_id: str, steps: int, repeats: int) -> float:
    """The reference timed by experiments/reference_env.py run as a script under `python`
    (a file run as a script imports neither this package nor JAX)."""
    cmd = [python, str(ROOT / "experiments" / "reference_env.py"), "--steps", str(steps),
           "--repeats", str(repeats), "--envs", env_id]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=1800, check=True).stdout
    return json.loads(out[out.index("{"):])[env_id]["steps_per_s_median"]


def main(argv: list[str]) -> int:
    cfg = parse_overrides(argv, DEFAULTS, DOCS,
                          choices={"env": list(REFERENCE_IDS), "preset": ["original", "bsg14"]})
    import gymnasium
    import jax

    import envs_mjx.gym as egym

    env_id = next(k for k, v in egym.GYM_IDS.items() if v == cfg["env"])
    load_start = os.getloadavg()[0]
    ref = None
    if cfg["reference"]:
        ref_id, steps = REFERENCE_IDS[cfg["env"]], cfg["single_steps"]
        if cfg["reference_python"]:
            ref = _reference_elsewhere(cfg["reference_python"], ref_id, steps, cfg["repeats"])
        else:
            ref = reference_speed(cfg["env"], steps, cfg["repeats"])

    rows = []

    def row(api: str, n: int, r: dict) -> None:
        ratio = f"{r['median'] / ref:.2f}x" if ref else "n/a"
        clean = f"{r['n_clean']}/{r['n']}" + (" (flagged)" if r["flagged"] else "")
        clean = clean if r.get("checked", True) else f"{r['n']} (not checked)"
        first = f"{r['first_s']:.1f}" if "first_s" in r else "-"
        rows.append(f"| {api} | {n} | {r['median']:,.0f} | {ratio} | {first} | {clean} |")
        print(rows[-1], flush=True)

    def scan_row(n: int) -> None:
        """The same batch stepped inside one jitted program, without the host in the loop."""
        if cfg["scan"] and cfg["preset"] == "bsg14":
            rates = scan_worker(cfg["env"], "auto", n, 100, cfg["repeats"])["rates"]
            row("jitted scan, 100 steps a call (bench.envs)", n,
                {**summarize(rates, [False] * len(rates)), "checked": False})

    single = gymnasium.make(env_id, preset=cfg["preset"])
    row("`gymnasium.make` (SafetyGymEnv)", 1,
        _time_env(single, cfg["single_steps"], 1, cfg["repeats"], reset_on_end=True))
    scan_row(1)
    for n in cfg["num_envs"]:
        venv = gymnasium.make_vec(env_id, num_envs=n, preset=cfg["preset"])
        row("`gymnasium.make_vec` (SafetyGymVectorEnv)", n,
            _time_env(venv, cfg["calls"], n, cfg["repeats"], reset_on_end=False))
        scan_row(n)

    ref_cell = f"{ref:,.0f}" if ref else "not installed"
    args = " ".join(argv)
    print(
        f"\nCommand: `python -m experiments.bench.gym_speed{' ' + args if args else ''}` "
        f"({env_id}, preset {cfg['preset']}, random actions, resets included)\n\n"
        f"Machine: {machine_stamp()}; gymnasium {gymnasium.__version__}; "
        f"{jax.device_count()} XLA CPU device(s), one program on one of them\n\n"
        "| API | envs | env steps/s | vs reference | first reset + step s | clean repeats |\n"
        "|---|---|---|---|---|---|\n" + "\n".join(rows) + "\n\n"
        f"pybullet reference ({REFERENCE_IDS[cfg['env']]}, `gymnasium.make`, 1 env): "
        f"{ref_cell} env steps/s\n\n"
        f"1-minute load average: {load_start:.2f} at the start, "
        f"{os.getloadavg()[0]:.2f} at the end."
    )
    return 0


if __name__ == "__main__":
    from experiments import runtime

    runtime.setup()
    sys.exit(main(sys.argv[1:]))
