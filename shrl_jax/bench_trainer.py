"""Trainer throughput, FLOP accounting and the timing discipline of the benchmarks.

    from shrl_jax.bench_trainer import trainer_speed
    row = trainer_speed("td3", "ball_run", seeds=16)

`trainer_speed` measures one algorithm at one seed count in this process (the benchmark,
`experiments/bench_trainers.py`, runs each in a fresh pinned subprocess): it compiles the
run's chunk once (compile time, XLA's memory and cost analysis), times chunks of warm-up
(acting and env only, where the algorithm has a warm-up) and chunks of learning, and
counts the FLOPs one trainer step really runs (`chunk_flops`). Figures are medians of
repeats; a repeat during which other work ran on the machine is marked disturbed
(`disturbance`) and repeated, and the result says how many were clean (`summarize`).

The rest of this module has no JAX at import time, so the peers' subprocesses
(`experiments/peers.py`) share the same timing rules:

- `cpu_snapshot` / `disturbance`: CPU time of this process and of the whole machine
  (/proc/stat) around a timed interval; the load of *other* work, in cores, is
  (machine busy - ours) / wall.
- `summarize`: the median of the clean repeats, flagged when fewer than 3 were clean.
- `shared` / `exclusive`: a file lock ($SHRL_BENCH_LOCK) that lets the benchmark compile
  two programs at once, one per core, while every timed interval runs alone.
- `flop_fraction`: achieved FLOP/s over the machine's matmul FLOP/s.
"""

from __future__ import annotations

import contextlib
import math
import os
import resource
import statistics
import time

OTHER_LOAD_LIMIT = 0.25
"""A repeat is disturbed when other processes used more than this many cores during it
(this machine has 2 cores: one busy neighbour costs a pinned benchmark 15-50%)."""
MIN_CLEAN = 3
"""A figure is a median of at least this many clean repeats, else it is flagged."""
FLOP_WINDOW = 256
"""Trainer steps over which the FLOPs of a step are averaged (covers update schedules)."""
RUN_ITERATIONS = 1 << 20
"""The benchmark's run length in trainer steps (only the first few chunks run)."""
CHUNK_QUANTUM = 32
"""Timed chunks are multiples of this many trainer steps, and of the update periods
named by PERIOD_FIELDS in the algorithm's config."""
PERIOD_FIELDS = ("rollout_steps", "c", "policy_delay")
"""Config fields (of the algorithm's own config) that are update periods in trainer
steps: TRPO's rollout, HIRO's high-level interval, TD3's actor delay. The FLOP walk
checks the result (`whole_periods` in a row)."""


# ------------------------------------------------------------------- timing discipline
def cpu_snapshot() -> dict:
    """Wall clock, this process's CPU seconds (all threads) and the machine's busy
    CPU seconds summed over every core (/proc/stat; None where it does not exist)."""
    busy = None
    try:
        with open("/proc/stat") as f:
            fields = [int(x) for x in f.readline().split()[1:]]
        # user nice system idle iowait irq softirq steal (guest time is inside user).
        busy = (sum(fields[:8]) - fields[3] - fields[4]) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        pass
    return {"wall": time.perf_counter(), "own_cpu": time.process_time(), "busy": busy}


def disturbance(before: dict, after: dict, limit: float = OTHER_LOAD_LIMIT) -> dict:
    """How much other work ran between two snapshots.

    other_load = (machine busy CPU s - this process's CPU s) / wall s, in cores; the
    interval is disturbed when it exceeds `limit`. /proc/stat counts in ticks of 10 ms,
    so intervals shorter than ~0.2 s read noisy; benchmarks time longer ones.
    """
    wall = after["wall"] - before["wall"]
    own = after["own_cpu"] - before["own_cpu"]
    if before["busy"] is None or after["busy"] is None or wall <= 0:
        return {"own_cpu_s": own, "other_load": None, "disturbed": False}
    other = max(0.0, (after["busy"] - before["busy"]) - own) / wall
    return {
        "own_cpu_s": own,
        # Below ~0.9 for a pinned compute-bound process: something shared its core.
        "own_share": round(own / wall, 3),
        "other_load": round(other, 3),
        "disturbed": other > limit,
    }


def summarize(
    values: list[float], disturbed: list[bool], min_clean: int = MIN_CLEAN
) -> dict:
    """Median of the clean repeats; with fewer than `min_clean` clean ones, the median
    of all of them, flagged (the caller prints such figures marked as disturbed)."""
    if not values:
        return {"median": None, "n": 0, "n_clean": 0, "flagged": True}
    clean = [v for v, d in zip(values, disturbed) if not d]
    use = clean if len(clean) >= min_clean else values
    return {
        "median": statistics.median(use),
        "n": len(values),
        "n_clean": len(clean),
        "flagged": len(clean) < min_clean,
    }


def timed_repeats(run_once, repeats: int, max_tries: int | None = None) -> list[dict]:
    """Calls `run_once()` (which does the work and returns a dict with `wall_s`) until
    `repeats` clean repeats or `max_tries` (default 2 x repeats) tries; each result gets
    the disturbance fields of its interval."""
    out = []
    for _ in range(max_tries or 2 * repeats):
        before = cpu_snapshot()
        r = run_once()
        r.update(disturbance(before, cpu_snapshot()))
        out.append(r)
        if sum(not x["disturbed"] for x in out) >= repeats:
            break
    return out


def die_with_parent() -> None:
    """In a measurement subprocess: get SIGTERM when the benchmark that started it
    ($SHRL_BENCH_PARENT) ends (Linux PR_SET_PDEATHSIG), so stopping the benchmark stops
    its measurements. Set here, after exec, not in a preexec_fn: forking a process
    that runs JAX threads and then running Python before exec can deadlock."""
    parent = os.environ.get("SHRL_BENCH_PARENT")
    if not parent:
        return
    try:
        import ctypes
        import signal

        ctypes.CDLL("libc.so.6").prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() != int(parent):  # the benchmark ended before the prctl
        os._exit(1)


def load_average() -> float:
    return os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")


@contextlib.contextmanager
def _flock(mode_name: str):
    path = os.environ.get("SHRL_BENCH_LOCK")
    if not path:
        yield
        return
    import fcntl

    with open(path, "a") as f:
        fcntl.flock(f, getattr(fcntl, mode_name))
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def shared():
    """Held while compiling: other compiles may run beside it, no timed interval does."""
    return _flock("LOCK_SH")


def exclusive():
    """Held while timing: nothing else of the benchmark runs meanwhile."""
    return _flock("LOCK_EX")


def flop_fraction(
    flops_per_step: float, steps_per_s: float, peak_flops_per_s: float
) -> float:
    """The share of the machine's matmul rate a learner reaches: FLOPs of one trainer
    step (all seeds) times trainer steps per second, over the measured FLOP/s."""
    if peak_flops_per_s <= 0:
        raise ValueError(f"peak FLOP/s must be positive, got {peak_flops_per_s}")
    return flops_per_step * steps_per_s / peak_flops_per_s


# ---------------------------------------------------------------------- FLOP counting
def _size(aval) -> int:
    return math.prod(getattr(aval, "shape", ()))


def _dot_flops(eqn) -> float:
    (lhs_contract, _), _ = eqn.params["dimension_numbers"]
    lhs = eqn.invars[0].aval
    k = math.prod(lhs.shape[d] for d in lhs_contract)
    return 2.0 * _size(eqn.outvars[0].aval) * k


class _Walker:
    """Counts the matmul FLOPs (dot_general) a jaxpr runs, following known values.

    mode "actual": a `cond` whose branch index is known (it depends only on the step
    counter and constants) counts the branch taken; a `scan` counts its body `length`
    times. mode "xla": what XLA's cost analysis counts, every `cond` at its costliest
    branch and every loop body once. In both modes a `while` body (unknown trip count,
    e.g. the physics solver) counts once.
    """

    def __init__(self, mode: str):
        self.mode = mode
        self.memo: dict = {}
        self.longest: list[float] = []
        """Per-iteration FLOPs of the longest scan followed (a chunk: one per step)."""

    def closed(self, closed_jaxpr, known_in):
        consts = [_small(c) for c in closed_jaxpr.consts]
        return self.run(closed_jaxpr.jaxpr, consts, known_in)

    def run(self, jaxpr, consts, known_in):
        """Returns (flops, known outputs) of `jaxpr` given known inputs (None: unknown)."""
        import numpy as np

        key = (
            id(jaxpr),
            tuple(
                (i, v.dtype.char, v.shape, v.tobytes())
                for i, v in enumerate(consts)
                if v is not None
            ),
            tuple(
                (i, v.dtype.char, v.shape, v.tobytes())
                for i, v in enumerate(known_in)
                if v is not None
            ),
        )
        if key in self.memo:
            return self.memo[key]
        env = {}
        for var, val in zip(jaxpr.constvars, consts):
            env[var] = val
        for var, val in zip(jaxpr.invars, known_in):
            env[var] = val

        def read(a):
            if hasattr(a, "val") and not hasattr(a, "count"):  # a Literal
                return _small(np.asarray(a.val))
            return env.get(a)

        flops = 0.0
        for eqn in jaxpr.eqns:
            ins = [read(a) for a in eqn.invars]
            f, outs = self.eqn(eqn, ins)
            flops += f
            for var, val in zip(eqn.outvars, outs):
                env[var] = val
        result = (flops, [read(a) for a in jaxpr.outvars])
        self.memo[key] = result
        return result

    def eqn(self, eqn, ins):
        name = eqn.primitive.name
        n_out = len(eqn.outvars)
        if name == "dot_general":
            return _dot_flops(eqn), [None]
        if name == "cond":
            branches = eqn.params["branches"]
            index, ops = ins[0], ins[1:]
            if self.mode == "actual" and index is not None:
                i = int(min(max(int(index), 0), len(branches) - 1))
                return self.closed(branches[i], ops)
            counts = [self.closed(b, ops)[0] for b in branches]
            return max(counts), [None] * n_out
        if name == "scan":
            return self.scan(eqn, ins)
        if name == "while":
            p = eqn.params
            nc, nb = p["cond_nconsts"], p["body_nconsts"]
            body_in = ins[nc : nc + nb] + [None] * (len(ins) - nc - nb)
            f_body = self.closed(p["body_jaxpr"], body_in)[0]
            f_cond = self.closed(
                p["cond_jaxpr"], ins[:nc] + [None] * (len(ins) - nc - nb)
            )[0]
            return f_body + f_cond, [None] * n_out
        subs = _sub_jaxprs(eqn.params)
        if subs:
            total, outs = 0.0, [None] * n_out
            for sub in subs:
                inner = getattr(sub, "jaxpr", sub)
                known = (
                    ins if len(inner.invars) == len(ins) else [None] * len(inner.invars)
                )
                consts = [_small(c) for c in getattr(sub, "consts", [])]
                f, o = self.run(inner, consts, known)
                total += f
                if len(subs) == 1 and len(o) == n_out:
                    outs = o
            return total, outs
        if all(v is not None for v in ins) and all(
            _size(v.aval) <= 4096 for v in eqn.outvars
        ):
            out = _eval_numpy(name, eqn.params, ins)
            if out is not None:
                return 0.0, [_small(out)]
        return 0.0, [None] * n_out

    def scan(self, eqn, ins):
        import numpy as np

        p = eqn.params
        body, length = p["jaxpr"], p["length"]
        nc, ncarry = p["num_consts"], p["num_carry"]
        consts, carry, xs = ins[:nc], ins[nc : nc + ncarry], ins[nc + ncarry :]
        if self.mode == "xla":
            f = self.closed(body, consts + [None] * (ncarry + len(xs)))[0]
            return f, [None] * len(eqn.outvars)
        if any(x is not None for x in xs):
            # Known inputs per iteration (the step counter, an update index): follow
            # them for up to FLOP_WINDOW iterations and extrapolate the mean.
            seq = []
            for i in range(min(length, FLOP_WINDOW)):
                j = length - 1 - i if p["reverse"] else i
                x_i = [None if x is None else _small(np.asarray(x)[j]) for x in xs]
                f, outs = self.closed(body, consts + carry + x_i)
                seq.append(f)
                carry = outs[:ncarry] if length <= FLOP_WINDOW else [None] * ncarry
            if len(seq) > len(self.longest):
                self.longest = seq
            total = sum(seq) * length / len(seq)
            return total, carry + [None] * (len(eqn.outvars) - ncarry)
        f = self.closed(body, consts + [None] * (ncarry + len(xs)))[0]
        return f * length, [None] * len(eqn.outvars)


def _eval_numpy(name: str, params: dict, ins: list):
    """numpy's value of the simple primitives a step counter passes through on its way
    to a `cond` (comparisons, integer arithmetic, casts, selects); None for others."""
    import numpy as np

    binary = {
        "lt": np.less,
        "le": np.less_equal,
        "gt": np.greater,
        "ge": np.greater_equal,
        "eq": np.equal,
        "ne": np.not_equal,
        "add": np.add,
        "sub": np.subtract,
        "mul": np.multiply,
        "max": np.maximum,
        "min": np.minimum,
        "and": np.logical_and,
        "or": np.logical_or,
        "xor": np.logical_xor,
    }
    try:
        if name in binary:
            a, b = ins
            out = binary[name](a, b)
            if name in ("and", "or", "xor") and a.dtype != bool:
                out = {
                    "and": np.bitwise_and,
                    "or": np.bitwise_or,
                    "xor": np.bitwise_xor,
                }[name](a, b)
            return np.asarray(out).astype(
                np.result_type(a, b)
                if name in ("add", "sub", "mul", "max", "min")
                else out.dtype
            )
        if name == "rem":
            # lax.rem takes the dividend's sign, as C's % and numpy's fmod.
            return np.fmod(*ins)
        if name == "div":
            a, b = ins
            if a.dtype.kind in "iu":
                return (np.trunc(a / b)).astype(a.dtype)
            return a / b
        if name == "not":
            (a,) = ins
            return np.logical_not(a) if a.dtype == bool else np.invert(a)
        if name == "neg":
            return np.negative(ins[0])
        if name == "convert_element_type":
            return ins[0].astype(np.dtype(params["new_dtype"]))
        if name == "select_n":
            pred, *cases = ins
            return np.choose(pred.astype(np.int32), cases)
        if name == "broadcast_in_dim":
            (a,) = ins
            shape, dims = params["shape"], params["broadcast_dimensions"]
            expanded = np.reshape(
                a,
                [a.shape[dims.index(i)] if i in dims else 1 for i in range(len(shape))],
            )
            return np.broadcast_to(expanded, shape)
        if name == "reshape":
            return np.reshape(ins[0], params["new_sizes"])
        if name == "squeeze":
            return np.squeeze(ins[0], axis=tuple(params["dimensions"]))
        if name == "clamp":
            lo, x, hi = ins
            return np.clip(x, lo, hi)
        if name == "iota":
            shape, dim = params["shape"], params["dimension"]
            idx = np.arange(shape[dim], dtype=np.dtype(params["dtype"]))
            return np.broadcast_to(
                idx.reshape([-1 if i == dim else 1 for i in range(len(shape))]), shape
            )
        if name in ("copy", "copy_p", "stop_gradient", "optimization_barrier"):
            return ins[0]
    except Exception:  # noqa: BLE001 - a value we cannot follow stays unknown
        return None
    return None


def _small(v):
    """A concrete value as a numpy array if it is small enough to follow, else None."""
    import numpy as np

    try:
        a = np.asarray(v)
    except Exception:  # noqa: BLE001 - tracers, keys and such are not followed
        return None
    return a if a.size <= 4096 and a.dtype != object else None


def _sub_jaxprs(params: dict) -> list:
    out = []
    for v in params.values():
        for item in v if isinstance(v, (tuple, list)) else (v,):
            if hasattr(item, "eqns") or (
                hasattr(item, "jaxpr") and hasattr(item, "consts")
            ):
                out.append(item)
    return out


def chunk_flops(closed_jaxpr, t0: int) -> dict:
    """Matmul FLOPs of a traced chunk program `chunk(states, t0)` (jaxpr inputs: the
    state leaves, then t0), per trainer step.

    "actual": as the program really runs from step t0, following the update schedule
    through each `cond` on the step counter (the mean over up to FLOP_WINDOW steps);
    "xla": as XLA's cost analysis counts the same program (the chunk's loop body, one
    step, once; every `cond` at its costliest branch); "sequence": the actual FLOPs of
    each step followed and "period" its smallest period (1: the same work every step).
    Walking the jaxpr only: nothing is compiled or run.
    """
    import numpy as np

    n_state = len(closed_jaxpr.jaxpr.invars) - 1
    walker = _Walker("actual")
    total = walker.closed(closed_jaxpr, [None] * n_state + [np.asarray(t0, np.int32)])[
        0
    ]
    seq = walker.longest or [total]
    xla = _Walker("xla").closed(closed_jaxpr, [None] * (n_state + 1))[0]
    return {
        "actual": statistics.fmean(seq),
        "xla": xla,
        "sequence": seq,
        "period": smallest_period(seq),
    }


def smallest_period(seq: list[float]) -> int:
    """The smallest p with seq[i] == seq[i + p] for every i (len(seq) if none < half)."""
    n = len(seq)
    for p in range(1, n // 2 + 1):
        if all(seq[i] == seq[i + p] for i in range(n - p)):
            return p
    return n


# ---------------------------------------------------------------------- matmul rate
def matmul_rate(
    m: int, k: int, batch: int = 1, min_s: float = 0.3, repeats: int = 5
) -> dict:
    """float32 FLOP/s of jitted [batch, m, k] @ [batch, k, k] matmuls on this process's
    cores: one program, a fori_loop of x <- x @ w with w orthogonal (each product
    depends on the last, so none is hoisted, and x keeps its norm). The loop count is
    calibrated to take `min_s`; the rate is the median over clean repeats."""
    import jax
    import jax.numpy as jnp

    kx, kw = jax.random.split(jax.random.key(0))
    x = jax.random.normal(kx, (batch, m, k), jnp.float32)
    w = jnp.linalg.qr(jax.random.normal(kw, (batch, k, k), jnp.float32))[0]

    def make(iters):
        return jax.jit(
            lambda x, w: jax.lax.fori_loop(0, iters, lambda _, y: jnp.matmul(y, w), x)
        )

    iters = 4
    while True:
        chain = make(iters)
        jax.block_until_ready(chain(x, w))
        t0 = time.perf_counter()
        jax.block_until_ready(chain(x, w))
        dt = time.perf_counter() - t0
        if dt >= min_s or iters >= 1 << 22:
            break
        iters = max(2 * iters, int(1.2 * iters * min_s / max(dt, 1e-5)))

    def once():
        t0 = time.perf_counter()
        out = chain(x, w)
        jax.block_until_ready(out)
        return {
            "wall_s": time.perf_counter() - t0,
            "finite": bool(jnp.isfinite(out).all()),
        }

    runs = timed_repeats(once, repeats)
    flops = 2.0 * batch * m * k * k * iters
    s = summarize([flops / r["wall_s"] for r in runs], [r["disturbed"] for r in runs])
    return {
        "shape": f"{batch}x[{m}x{k}]@[{k}x{k}]"
        if batch > 1
        else f"[{m}x{k}]@[{k}x{k}]",
        "flops_per_s": s["median"],
        "n_clean": s["n_clean"],
        "flagged": s["flagged"],
        "finite": all(r["finite"] for r in runs),
    }


# ------------------------------------------------------------------ trainer throughput
def _learn_start(cfg) -> int:
    """The first trainer step of learning: the largest warm-up (any int field named
    like warmup_steps / learning_starts, in env steps per seed) anywhere in the
    algorithm's config, nested ones included (HIRO's two levels), over num_envs."""
    import dataclasses

    from shrl_jax import shield as shield_lib

    def warmups(c):
        for f in dataclasses.fields(c):
            value = getattr(c, f.name)
            if dataclasses.is_dataclass(value):
                yield from warmups(value)
            elif isinstance(value, int) and not isinstance(value, bool):
                if any(
                    w in f.name for w in ("warmup", "learning_starts", "start_steps")
                ):
                    yield value

    sub = getattr(cfg, shield_lib.base_algo(cfg.algo), None)
    steps = max(warmups(sub), default=0) if dataclasses.is_dataclass(sub) else 0
    return math.ceil(steps / cfg.num_envs)


def chunk_size(
    env_steps: int, env_steps_per_step: int, quantum: int, warmup: int, repeats: int
) -> int:
    """Trainer steps per timed chunk: about `env_steps` env steps of all seeds
    together, a power of two times `quantum` (whole update periods), and, where the
    algorithm has a warm-up of `warmup` trainer steps, small enough that a first chunk
    and `repeats` timed ones fit inside it."""
    blocks = max(1.0, env_steps / env_steps_per_step / quantum)
    if warmup:
        blocks = max(1.0, min(blocks, warmup / (repeats + 1) / quantum))
    n = quantum * 2 ** math.floor(math.log2(blocks) + 0.5)
    while warmup and n > quantum and n * (repeats + 1) > warmup:
        n //= 2
    return n


def _chunk_quantum(cfg) -> int:
    """CHUNK_QUANTUM, made a multiple of every update period (PERIOD_FIELDS) of the
    algorithm's config."""
    import dataclasses

    from shrl_jax import shield as shield_lib

    sub = getattr(cfg, shield_lib.base_algo(cfg.algo), None)
    q = CHUNK_QUANTUM
    if dataclasses.is_dataclass(sub):
        for name in PERIOD_FIELDS:
            value = getattr(sub, name, None)
            if isinstance(value, int) and not isinstance(value, bool) and value > 0:
                q = math.lcm(q, value)
    return q


def _config(
    algo: str, env: str, seeds: int, preset: str, overrides: dict | None = None
):
    """The RunConfig `python -m experiments.run env=<env> algo=<algo> seeds=<seeds>`
    would use (the algorithm's run defaults, then ours)."""
    from shrl_jax import configs
    from shrl_jax.trainer import RunConfig, run_defaults

    values = {
        **run_defaults(algo, env),
        "env": env,
        "algo": algo,
        "preset": preset,
        "seeds": seeds,
        **(overrides or {}),
    }
    return configs.unflatten(RunConfig(), values)


def trainer_speed(
    algo: str = "td3",
    env: str = "ball_run",
    seeds: int = 1,
    preset: str = "bsg14",
    repeats: int = 3,
    chunk_env_steps: int = 2000,
    overrides: dict | None = None,
    max_tries: int | None = None,
) -> dict:
    """Throughput of `algo` on `env` with `seeds` vmapped seeds, in this process.

    The run's config is the CLI's for `algo=` (its run defaults, e.g. its num_envs and
    budget, so the replay buffer and the rollout have their real sizes). A chunk covers
    about `chunk_env_steps` env steps of all seeds together, rounded to whole update
    periods. Compiling holds the shared benchmark lock, timing the exclusive one.
    """
    import dataclasses

    with shared():
        import jax
        import jax.numpy as jnp
        from jax.sharding import NamedSharding
        from jax.sharding import PartitionSpec as P

        from shrl_jax import shield as shield_lib
        from shrl_jax.runner import seed_mesh, sharded_chunk
        from shrl_jax.trainer import make_env, make_train, seed_keys

        hits = []
        jax.monitoring.register_event_listener(
            lambda name, **_: (
                hits.append(name)
                if name == "/jax/compilation_cache/cache_hits"
                else None
            )
        )
        cfg = _config(algo, env, seeds, preset, overrides)
        brax_env = make_env(cfg)
        t_setup = time.perf_counter()
        shield = shield_lib.make_shield(cfg, brax_env)
        setup_s = time.perf_counter() - t_setup
        trainer = make_train(cfg, brax_env, shield)
        keys = seed_keys(cfg)

        # The chunk: whole update periods, about chunk_env_steps env steps of all
        # seeds, a power of two times the quantum.
        t_learn = _learn_start(cfg)
        quantum = _chunk_quantum(cfg)
        chunk_it = chunk_size(
            chunk_env_steps, seeds * cfg.num_envs, quantum, t_learn, repeats
        )
        t_start = chunk_it * math.ceil(max(t_learn, 2 * chunk_it) / chunk_it)
        # One budget for every seed count (2^20 trainer steps, more than any run
        # reaches here), so init is the same program and its buffers have full size.
        iterations = max(RUN_ITERATIONS, math.ceil(cfg.steps / cfg.num_envs))
        iterations = chunk_it * math.ceil(iterations / chunk_it)
        assert t_start + (2 * repeats + 3) * chunk_it <= iterations
        cfg = dataclasses.replace(
            cfg, steps=iterations * cfg.num_envs, chunk_steps=chunk_it * cfg.num_envs
        )
        trainer = make_train(cfg, brax_env, shield)
        assert cfg.chunk_iterations == chunk_it, (cfg.chunk_iterations, chunk_it)

        mesh = seed_mesh(seeds)
        t0 = time.perf_counter()
        # One seed's init, jitted (the same program at every seed count, so the
        # persistent cache serves it), stacked over seeds: vmap(init)(keys).
        init_one = jax.jit(trainer.init)
        per_seed = [init_one(k) for k in keys]
        state = jax.device_put(
            jax.tree.map(lambda *xs: jnp.stack(xs), *per_seed),
            NamedSharding(mesh, P("seed")),
        )
        del per_seed
        jax.block_until_ready(state)
        init_s = time.perf_counter() - t0
        # COMPILE (what a user waits for: tracing, lowering, XLA), traced once: the
        # FLOP count walks the same jaxpr.
        hits.clear()
        t0 = time.perf_counter()
        traced = sharded_chunk(trainer, mesh).trace(state, jnp.int32(0))
        trace_s = time.perf_counter() - t0
        compiled = traced.lower().compile()
        compile_s = time.perf_counter() - t0
        cached = bool(hits)
        t0 = time.perf_counter()
        fl = chunk_flops(traced.jaxpr, t_start)
        walk_s = time.perf_counter() - t0
        in_shardings = compiled.input_shardings[0][0]
        mem = compiled.memory_analysis()
        cost = compiled.cost_analysis()
        cost = cost[0] if isinstance(cost, list) else cost
        # XLA counts the chunk's loop body (one step) once, each cond at its costliest
        # branch: scale its count by the schedule's real share of the matmul FLOPs.
        # Both analyses describe one device's program (its share of the seeds).
        n_dev = int(mesh.devices.size)
        xla_step = float(cost.get("flops", 0.0)) * n_dev
        # (the walker sees the shard_map body's per-device shapes, like XLA).
        actual = fl["actual"] * n_dev
        ratio = fl["actual"] / fl["xla"] if fl["xla"] else 1.0
        period = fl["period"]

    with exclusive():
        load_start = load_average()
        t = 0
        finite = True

        def run_chunk():
            nonlocal state, t, finite
            start = time.perf_counter()
            state, metrics = compiled(state, jnp.int32(t))
            jax.block_until_ready(metrics)
            wall = time.perf_counter() - start
            # The chunk returns zero-size leaves (empty MJX fields) replicated; the
            # compiled program wants its input layout back (a no-op for the rest).
            state = jax.device_put(state, in_shardings)
            finite = finite and all(
                bool(jnp.all(jnp.isfinite(v)))
                for v in jax.tree.leaves(metrics)
                if jnp.issubdtype(v.dtype, jnp.floating)
            )
            t += chunk_it
            return {"wall_s": wall}

        run_chunk()  # first execution: page-ins of the fresh buffers, not timed.
        warm_runs = []
        if t_learn >= t + chunk_it:
            room = (t_learn - t) // chunk_it
            tries = min(room, max_tries or 2 * repeats)
            warm_runs = timed_repeats(run_chunk, repeats, tries)
        t = max(t, t_start)
        learn_runs = timed_repeats(run_chunk, repeats, max_tries)
        load_end = load_average()

    learn = summarize(
        [r["wall_s"] for r in learn_runs], [r["disturbed"] for r in learn_runs]
    )
    warm = summarize(
        [r["wall_s"] for r in warm_runs], [r["disturbed"] for r in warm_runs]
    )
    steps_per_s = chunk_it / learn["median"]
    env_steps_per_s = steps_per_s * seeds * cfg.num_envs
    flops_per_step = xla_step * ratio
    mem_bytes = n_dev * (
        mem.argument_size_in_bytes
        + mem.output_size_in_bytes
        + mem.temp_size_in_bytes
        - mem.alias_size_in_bytes
    )
    return {
        "algo": algo,
        "env": env,
        "preset": preset,
        "seeds": seeds,
        "num_envs": cfg.num_envs,
        "devices": int(mesh.devices.size),
        "chunk_iterations": chunk_it,
        "learn_start": t_learn,
        "update_period": period,
        "setup_s": round(setup_s, 2),
        "init_s": round(init_s, 2),
        "flop_walk_s": round(walk_s, 2),
        "trace_s": round(trace_s, 2),
        "whole_periods": chunk_it % period == 0,
        "compile_s": round(compile_s, 2),
        "compile_cached": cached,
        "trainer_steps_per_s": steps_per_s,
        "env_steps_per_s": env_steps_per_s,
        "env_steps_per_s_per_seed": env_steps_per_s / seeds,
        "us_per_seed_step": 1e6 / (steps_per_s * seeds),
        "warmup_env_steps_per_s": (
            chunk_it * seeds * cfg.num_envs / warm["median"] if warm["median"] else None
        ),
        "update_share": (
            max(0.0, 1.0 - warm["median"] / learn["median"]) if warm["median"] else None
        ),
        "xla_flops_per_step": xla_step,
        "flops_per_step": flops_per_step,
        "matmul_flops_per_step": actual,
        "schedule_ratio": ratio,
        "flops_per_s": flops_per_step * steps_per_s,
        "xla_bytes": mem_bytes,
        "xla_bytes_per_seed": mem_bytes / seeds,
        "peak_rss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
        "learn": learn,
        "warmup": warm,
        "learn_runs": learn_runs,
        "other_load": [r["other_load"] for r in learn_runs],
        "load_average": [load_start, load_end],
        "finite": finite,
    }


def main(argv: list[str]) -> int:
    """`python -m shrl_jax.bench_trainer ALGO ENV SEEDS [REPEATS CHUNK_ENV_STEPS
    MAX_TRIES]`: one JSON line of `trainer_speed` (the benchmark runs this pinned, one
    per process; MAX_TRIES 0: up to twice REPEATS when repeats are disturbed)."""
    import json

    die_with_parent()
    algo, env, seeds = argv[0], argv[1], int(argv[2])
    repeats = int(argv[3]) if len(argv) > 3 else 3
    chunk = int(argv[4]) if len(argv) > 4 else 2000
    tries = int(argv[5]) if len(argv) > 5 else 0
    row = trainer_speed(
        algo,
        env,
        seeds,
        repeats=repeats,
        chunk_env_steps=chunk,
        max_tries=tries or None,
    )
    print(json.dumps(row))
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main(sys.argv[1:]))


def td3_update_speed(seeds: int, n: int = 200, repeats: int = 5) -> dict:
    """TD3's update alone and replay sampling alone, vmapped over `seeds`, on fixed
    data in one jitted scan of `n` (no env, no trainer loop): microseconds per
    seed-update, and the update's FLOP/s (its average matmul FLOPs, actor every
    `policy_delay`-th update, from `chunk_flops`). Separates an update's own cost
    from what the trainer step adds around it."""
    import jax
    import jax.numpy as jnp

    from shrl_jax import replay
    from shrl_jax.td3 import TD3, TD3Config, Transition

    cfg = TD3Config()
    obs_dim, act_dim, b = 8, 2, cfg.batch_size
    algo = TD3(cfg, obs_dim, act_dim)
    keys = jax.random.split(jax.random.key(0), seeds)
    state = jax.vmap(algo.init)(keys)

    def fake(k):
        k1, k2 = jax.random.split(k)
        o = jax.random.normal(k1, (b, obs_dim))
        a = jax.random.uniform(k2, (b, act_dim), minval=-1.0, maxval=1.0)
        return Transition(o, a, jnp.zeros(b), o, jnp.zeros(b))

    batch = jax.vmap(fake)(keys)
    one = Transition(
        jnp.zeros(obs_dim),
        jnp.zeros(act_dim),
        jnp.zeros(()),
        jnp.zeros(obs_dim),
        jnp.zeros(()),
    )
    buffer = jax.vmap(lambda _: replay.init(one, cfg.buffer_size))(keys)

    def updates(state, key):
        def body(carry, i):
            state, key = carry
            key, k = jax.random.split(key)
            state, m = jax.vmap(
                lambda s, bb, kk: algo.update(s, bb, kk, i % cfg.policy_delay == 0)
            )(state, batch, jax.random.split(k, seeds))
            return (state, key), m["loss/critic"]

        return jax.lax.scan(body, (state, key), jnp.arange(n))

    def samples(buffer, key):
        def body(key, _):
            key, k = jax.random.split(key)
            got = jax.vmap(lambda bb, kk: replay.sample(bb, kk, b))(
                buffer, jax.random.split(k, seeds)
            )
            return key, got.obs.sum()

        return jax.lax.scan(body, key, jnp.arange(n))

    out = {"seeds": seeds}
    for name, f, arg in (("update", updates, state), ("sample", samples, buffer)):
        traced = jax.jit(f).trace(arg, jax.random.key(1))
        run = traced.lower().compile()
        jax.block_until_ready(run(arg, jax.random.key(1)))

        def once():
            t0 = time.perf_counter()
            jax.block_until_ready(run(arg, jax.random.key(1)))
            return {"wall_s": time.perf_counter() - t0}

        runs = timed_repeats(once, repeats)
        s = summarize([r["wall_s"] for r in runs], [r["disturbed"] for r in runs])
        out[f"{name}_us"] = 1e6 * s["median"] / (n * seeds)
        out[f"{name}_flagged"] = s["flagged"]
        if name == "update":
            # Matmul FLOPs of the n updates (the walker follows i % policy_delay).
            out["update_flops"] = chunk_flops_scan(traced.jaxpr) / (n * seeds)
    out["update_flops_per_s"] = out["update_flops"] / (out["update_us"] * 1e-6)
    return out


def chunk_flops_scan(closed_jaxpr) -> float:
    """Matmul FLOPs of a program whose inputs carry no step counter (all followed
    values come from constants inside it), as it really runs."""
    n_in = len(closed_jaxpr.jaxpr.invars)
    return _Walker("actual").closed(closed_jaxpr, [None] * n_in)[0]
