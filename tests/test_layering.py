"""The package's shape, read from every module's imports (ast, no import needed): no import
cycle anywhere, envs below learning below experiments, and inside shrl_jax each module
imports only the layers below its own. Imports inside functions and under TYPE_CHECKING
count: they are dependencies too."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("envs_mjx", "shrl_jax", "experiments")
# Layers of shrl_jax, lowest first: a module may import only from lower layers.
SHRL_LAYERS = (
    ("algos", "configs", "params", "replay", "watchdog",  # utilities; run defaults
     "preemption", "run_lock", "checkpoint_sums"),  # a run's signals, lock, checksums
    ("safety.projection", "loop", "probe_envs"),  # the QP; the trainer loop; test envs
    ("safety.cost_model",),
    ("safety.cost_data", "safety.cost_cache"),
    ("safety.cost_training",),
    ("safety.shield",),
    ("algos.hiro_goals", "algos.estimators", "algos.td3"),  # what algorithms share;
    # algorithms, each importing only what lies below it
    ("algos.actor_critic",),  # the on-policy methods' actor-critic
    ("algos.constraint", "algos.on_policy"),  # their cost side; their trainer
    ("algos.hiro", "algos.ppo", "algos.trpo"),
    ("algos.cpo", "algos.lagrangian"),
    ("registry", "sharding", "evaluation"),  # knows every algorithm; seeds over
    # devices; a trained policy on fresh starts
    ("run_files",),  # a run directory's files
    ("live_log",),  # the live log sinks (TensorBoard, wandb), the progress bar
    ("runner",),  # the host side of a run
)


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")}


def import_graph() -> dict[str, set[str]]:
    """Module -> the project modules it imports (anywhere in its source)."""
    modules = _modules()
    graph = {}
    for name, path in modules.items():
        is_pkg = path.name == "__init__.py"
        targets = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:  # relative import
                    pkg = name.split(".") if is_pkg else name.split(".")[:-1]
                    base = ".".join(pkg[: len(pkg) - node.level + 1] + ([base] if base else []))
                names = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base
                         for a in node.names]
            else:
                continue
            for target in names:
                while target and target not in modules:
                    target = target.rpartition(".")[0]
                if target and target != name:
                    targets.add(target)
        graph[name] = targets
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node):
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


def test_the_graph_sees_function_local_and_type_checking_imports():
    graph = import_graph()
    # imported inside a function; under TYPE_CHECKING
    assert "shrl_jax.safety.cost_training" in graph["shrl_jax.safety.shield"]
    assert "shrl_jax.safety.shield" in graph["shrl_jax.algos.hiro"]
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]


def test_no_import_cycle():
    assert _cycle(import_graph()) is None


def test_envs_below_learning_below_experiments():
    rank = {pkg: i for i, pkg in enumerate(PACKAGES)}
    bad = [(m, t) for m, ts in import_graph().items() for t in ts
           if rank[t.split(".")[0]] > rank[m.split(".")[0]]]
    assert not bad, f"imports against the layering: {bad}"


def test_shrl_jax_modules_import_only_lower_layers():
    layer = {f"shrl_jax.{m}": i for i, mods in enumerate(SHRL_LAYERS) for m in mods}
    graph = import_graph()
    unplaced = [m for m in graph if m.startswith("shrl_jax.") and m not in layer
                and m != "shrl_jax.safety"]
    assert not unplaced, f"place these modules in SHRL_LAYERS: {unplaced}"
    bad = [(m, t) for m, ts in graph.items() if m in layer for t in ts
           if t in layer and layer[t] >= layer[m]]
    assert not bad, f"imports of a module's own or a higher layer: {bad}"
