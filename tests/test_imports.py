"""The library's modules import each other without cycles, and importing them changes no global state.

- Cycles: every ``import`` of every module of `stmax_mjx` and `tasks` (function-level ones too),
  read with `ast` (nothing is imported), as a graph of modules; importing ``a.b.c`` also runs the
  packages ``a`` and ``a.b`` where the importer is not inside them. The graph must have no cycle.
- Side effects: a fresh process imports every module and compares, before and after, the
  environment, JAX's config values, the lowering rules that `stmax_mjx.runtime.setup` replaces and
  MJX's collision table; then `setup` itself must change the latter two (so the check can see them).
"""

from __future__ import annotations

import ast
import json
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGES = ("stmax_mjx", "tasks")


def library_modules() -> dict[str, pathlib.Path]:
    """``{module name: file}`` of every module of the library's packages."""
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def _ancestors(name: str) -> list[str]:
    parts = name.split(".")
    return [".".join(parts[:i]) for i in range(1, len(parts))]


def import_graph(modules: dict[str, pathlib.Path]) -> dict[str, set[str]]:
    """``{module: modules it imports}`` (library modules only, from any scope of its source)."""
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        is_pkg = path.name == "__init__.py"
        package = name if is_pkg else name.rpartition(".")[0]
        targets: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")
                    base = base[:len(base) - node.level + 1]
                    mod = ".".join(base + ([node.module] if node.module else []))
                else:
                    mod = node.module or ""
                targets.add(mod)
                targets.update(f"{mod}.{a.name}" for a in node.names if f"{mod}.{a.name}" in modules)
        edges = set()
        for t in targets:
            if t not in modules or t in _ancestors(name):  # a package the importer is inside
                continue
            edges.add(t)
            # importing a.b.c runs a and a.b first, unless the importer is inside them already
            edges.update(p for p in _ancestors(t) if p in modules and p not in _ancestors(name) + [name])
        edges.discard(name)
        graph[name] = edges
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` as a path ``[a, b, ..., a]``, or None."""
    state: dict[str, int] = {}  # 1: on the stack, 2: done
    stack: list[str] = []

    def visit(n: str) -> list[str] | None:
        state[n] = 1
        stack.append(n)
        for m in sorted(graph.get(n, ())):
            if state.get(m) == 1:
                return stack[stack.index(m):] + [m]
            if m not in state and (found := visit(m)):
                return found
        stack.pop()
        state[n] = 2
        return None

    for n in sorted(graph):
        if n not in state and (found := visit(n)):
            return found
    return None


def test_cycle_finder_finds_cycles():
    """The checker itself: a cycle anywhere in a graph is found, a graph without one passes."""
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"x": set(), "a": {"b"}, "b": {"b2", "a"}, "b2": set()}) == ["a", "b", "a"]


def test_graph_reads_function_level_and_relative_imports(tmp_path):
    pkg = tmp_path / "p"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("def f():\n    from p import b\n")
    (pkg / "b.py").write_text("from .sub import c\n")
    (pkg / "sub" / "__init__.py").write_text("from p.sub.c import x\n")
    (pkg / "sub" / "c.py").write_text("import p.a\nx = 1\n")
    mods = {"p": pkg / "__init__.py", "p.a": pkg / "a.py", "p.b": pkg / "b.py",
            "p.sub": pkg / "sub" / "__init__.py", "p.sub.c": pkg / "sub" / "c.py"}
    graph = import_graph(mods)
    assert graph["p.a"] == {"p.b"} and graph["p.b"] == {"p.sub", "p.sub.c"}
    assert graph["p.sub"] == {"p.sub.c"} and graph["p.sub.c"] == {"p.a"}
    assert find_cycle(graph) == ["p.a", "p.b", "p.sub", "p.sub.c", "p.a"]


def test_library_has_no_import_cycle():
    modules = library_modules()
    assert {"stmax_mjx.train", "stmax_mjx.runs", "stmax_mjx.runtime", "tasks.gym"} <= set(modules)
    graph = import_graph(modules)
    assert "stmax_mjx.runs" in graph["stmax_mjx.train"]  # the graph sees the imports
    cycle = find_cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


_SNAPSHOT = r"""
import contextlib, io, json, os, sys
import gymnasium, jax  # third-party imports first: what they set (gymnasium: PYGAME_*) is theirs
from jax._src.interpreters import mlir
from jax._src.lax import linalg
with contextlib.redirect_stdout(io.StringIO()):
    from mujoco.mjx._src import collision_driver

def snapshot():
    lowerings = {f"{p}/{prim.name}": id(mlir._platform_specific_lowerings.get(p, {}).get(prim))
                 for p in ("cpu", "cuda") for prim in (linalg.cholesky_p, linalg.triangular_solve_p)}
    return {"environ": dict(os.environ),
            "jax_config": {k: repr(v) for k, v in jax.config.values.items()},
            "lowerings": lowerings,
            "collisions": {repr(k): id(v) for k, v in collision_driver._COLLISION_FUNC.items()}}

before = snapshot()
import importlib
for name in json.loads(sys.argv[1]):
    importlib.import_module(name)
after = snapshot()
from stmax_mjx import runtime
runtime.setup()
print(json.dumps({"before": before, "after": after, "setup": snapshot()}))
"""


def test_importing_the_library_changes_no_global_state():
    names = sorted(library_modules())
    env = {k: v for k, v in __import__("os").environ.items() if k != "STMAX_SMALL_LINALG"}
    out = subprocess.run([sys.executable, "-c", _SNAPSHOT, json.dumps(names)], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    doc = json.loads(out.stdout.strip().splitlines()[-1])
    before, after, setup = doc["before"], doc["after"], doc["setup"]
    for part in ("environ", "jax_config", "lowerings", "collisions"):
        changed = {k for k in set(before[part]) | set(after[part])
                   if before[part].get(k) != after[part].get(k)}
        assert not changed, f"importing the library changed {part}: {sorted(changed)}"
    # the check sees what setup changes (CPU lowerings, the two collision functions)
    assert setup["lowerings"]["cpu/cholesky"] != after["lowerings"]["cpu/cholesky"]
    assert sum(setup["collisions"][k] != after["collisions"].get(k) for k in setup["collisions"]) == 2
