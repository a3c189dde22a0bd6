"""The packages' shape: no import cycle, no private name used across modules,
a light embedding import, modules of a readable size.

The import graph is read from the source (every `import` statement, including
the ones inside functions), so a cycle hidden behind a lazy import fails too.
"""

from __future__ import annotations

import ast
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGES = ("carplan_jax", "waymax_lite", "configs")
# Modules allowed over MAX_LINES, with the reason.
LONG_MODULES = {
    "carplan_jax.training.loop": "the training loop with validation, resume, exports",
    "carplan_jax.config.schema": "the config schema, field by field",
    "carplan_jax.cli.commands": "every subcommand's argument parsing",
    "waymax_lite.agents": "the IDM agent with its lead search and both protocols",
    "waymax_lite.datatypes": "the documented data model, field by field",
    "waymax_lite.nuplan": "the nuPlan closed-loop score (CLS) and its terms",
    "waymax_lite.rollout": "the rollout with its scenario-constant metric tables",
    "waymax_lite.synthetic.traffic": "the generator's vectorised traffic simulation",
    "waymax_lite.synthetic.junctions": "four-way, T-junction and roundabout layouts",
    "waymax_lite.viz": "the scene, episode and GIF renderers",
}
MAX_LINES = 500


def _module_name(path: pathlib.Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> dict[str, pathlib.Path]:
    out = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            out[_module_name(path)] = path
    return out


MODULES = _modules()


def _resolve(name: str) -> str | None:
    """The project module `name` denotes (a module, or the package holding it)."""
    while name:
        if name in MODULES:
            return name
        name = name.rpartition(".")[0]
    return None


def _package_of(module: str) -> str:
    path = MODULES[module]
    return module if path.name == "__init__.py" else module.rpartition(".")[0]


def _imports(module: str) -> list[tuple[str, list[str], int]]:
    """`(imported module, names taken from it, line)` of every import."""
    tree = ast.parse(MODULES[module].read_text())
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if (target := _resolve(alias.name)) is not None:
                    out.append((target, [], node.lineno))
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                pkg = _package_of(module).split(".")
                pkg = pkg[: len(pkg) - node.level + 1]
                base = ".".join(pkg + ([base] if base else []))
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                if sub in MODULES:  # `from package import submodule`
                    out.append((sub, [], node.lineno))
                elif (target := _resolve(base)) is not None:
                    out.append((target, [alias.name], node.lineno))
    return out


def _graph() -> dict[str, set[str]]:
    return {m: {t for t, _, _ in _imports(m) if t != m} for m in MODULES}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    sys.setrecursionlimit(10_000)
    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_cycle_finder_finds_a_cycle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert _cycles(graph) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycle():
    assert _cycles(_graph()) == []


def test_the_import_graph_sees_lazy_imports():
    # `policy.load` imports checkpointing inside the function.
    assert "carplan_jax.checkpointing" in _graph()["carplan_jax.policy"]


def _private_uses(module: str) -> list[str]:
    """`file:line name` of private names this module takes from another one."""
    tree = ast.parse(MODULES[module].read_text())
    bad = []
    bound = {}  # local name -> project module it is bound to
    for target, names, line in _imports(module):
        for name in names:
            if name.startswith("_") and target != module:
                bad.append(f"{module}:{line} {target}.{name}")
    for node in ast.walk(tree):
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            for alias in node.names:
                if isinstance(node, ast.Import):
                    # `import a.b` binds `a`; `import a.b as c` binds `c` to `a.b`.
                    local = alias.asname or alias.name.split(".")[0]
                    full = alias.name if alias.asname else local
                else:
                    full = f"{node.module}.{alias.name}"
                    local = alias.asname or alias.name
                if full in MODULES:
                    bound[local] = full
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.Attribute)
            and isinstance(node.value, ast.Name)
            and node.value.id in bound
            and node.attr.startswith("_")
            and not node.attr.startswith("__")
            and bound[node.value.id] != module
        ):
            bad.append(f"{module}:{node.lineno} {bound[node.value.id]}.{node.attr}")
    return bad


def test_no_private_name_is_used_across_modules():
    bad = [use for m in MODULES for use in _private_uses(m)]
    assert bad == []


def test_the_private_name_check_catches_one(tmp_path, monkeypatch):
    fake = tmp_path / "user.py"
    fake.write_text(
        "from carplan_jax.data import store\n"
        "from carplan_jax.data.store import _shard_dir\n"
        "x = store._shard_dir\n"
    )
    monkeypatch.setitem(MODULES, "fake_user", fake)
    assert len(_private_uses("fake_user")) == 2


def test_modules_are_of_a_readable_size():
    too_long = {
        m: n
        for m, path in MODULES.items()
        if (n := len(path.read_text().splitlines())) > MAX_LINES
        and m not in LONG_MODULES
    }
    assert too_long == {}


@pytest.mark.parametrize(
    "forbidden", ["orbax", "optax", "carplan_jax.training", "carplan_jax.data"]
)
def test_embedding_imports_no_training_code(forbidden):
    code = (
        "import sys, carplan_jax;"
        "from carplan_jax import policy, features, config;"
        f"bad = [m for m in sys.modules if m.startswith({forbidden!r})];"
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)


def test_project_files_are_resolved_from_one_root():
    # A module that finds files relative to its own location breaks when it
    # moves inside the package; `carplan_jax.paths.ROOT` is the one place.
    own = [
        m
        for m, path in MODULES.items()
        if m.startswith("carplan_jax.")
        and m != "carplan_jax.paths"
        and ".parents[" in path.read_text()
    ]
    assert own == []
    from carplan_jax import paths
    from carplan_jax.cli import commands
    from carplan_jax.data import store, stream

    assert (paths.ROOT / "carplan_jax" / "paths.py").is_file()
    assert (commands.SHIPPED_CHECKPOINT / "config.json").is_file()
    for pattern in stream._DECODER_FILES:
        assert list(paths.ROOT.glob(pattern)), pattern
    assert store.fingerprint_paths()
