"""The package's layers import one way only: no import cycle between its subpackages."""

import ast
import importlib.util
import pathlib

import srl_mpc_tensordict

ROOT = pathlib.Path(srl_mpc_tensordict.__file__).parent


def _unit(module: str) -> str | None:
    """'srl_mpc_tensordict.envs.crowd_env' -> 'envs' (a subpackage or a top-level module)."""
    parts = module.split(".")
    return parts[1] if parts[0] == "srl_mpc_tensordict" and len(parts) > 1 else None


def _import_graph() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {}
    for path in ROOT.rglob("*.py"):
        rel = path.relative_to(ROOT.parent).with_suffix("").parts
        module = ".".join(rel[:-1] if rel[-1] == "__init__" else rel)
        package = module if rel[-1] == "__init__" else module.rpartition(".")[0]
        src = _unit(module) or "__init__"
        for node in ast.walk(ast.parse(path.read_text())):
            targets = []
            if isinstance(node, ast.ImportFrom):
                base = importlib.util.resolve_name("." * node.level + (node.module or ""), package) \
                    if node.level else node.module
                targets = [base] + [f"{base}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            for target in targets:
                dst = _unit(target)
                inside = dst and ((ROOT / dst).exists() or (ROOT / f"{dst}.py").exists())
                if inside and dst != src:
                    graph.setdefault(src, set()).add(dst)
    return graph


def _cycle(graph):
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(u):
        state[u] = 1
        stack.append(u)
        for v in sorted(graph.get(u, ())):
            if state.get(v) == 1:
                return stack[stack.index(v):] + [v]
            if v not in state and (found := visit(v)):
                return found
        state[u] = 2
        stack.pop()
        return None

    for u in sorted(graph):
        if u not in state and (found := visit(u)):
            return found
    return None


def test_no_import_cycle_between_subpackages():
    graph = _import_graph()
    assert "envs" in graph and "perception" in graph["envs"]  # the graph is read at all
    assert _cycle(graph) is None, f"import cycle: {' -> '.join(_cycle(graph))}"


def test_the_cycle_finder_finds_a_cycle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": {"c"}}) is None
