"""FLOP accounting: the matmul FLOPs one trainer step really runs (a walk over the chunk's
jaxpr that follows the step counter through `cond`s and loops), the machine's matmul rate,
and achieved FLOP/s as a fraction of it."""

from __future__ import annotations

import math
import statistics
import time

from experiments.bench.timing import summarize, timed_repeats

FLOP_WINDOW = 256
"""Trainer steps over which the FLOPs of a step are averaged (covers update schedules)."""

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


def chunk_flops_scan(closed_jaxpr) -> float:
    """Matmul FLOPs of a program whose inputs carry no step counter (all followed
    values come from constants inside it), as it really runs."""
    n_in = len(closed_jaxpr.jaxpr.invars)
    return _Walker("actual").closed(closed_jaxpr, [None] * n_in)[0]
