"""The layering in pyproject.toml ([tool.importlinter]) is checked, not hoped for.

Two checks that see the same code differently: `lint-imports` (grimp's graph; the contract in
pyproject.toml), and an AST walk here over every import statement in qgf_core, at module level and inside
functions alike, that finds no cycle between modules and no import from a lower layer to a higher one.
The planted-violation tests copy the tree, add one import against the layers, and expect both to fail.
"""

from __future__ import annotations

import ast
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
LINT_IMPORTS = Path(sys.executable).parent / "lint-imports"  # installed by the `test` extra into .venv/bin


def _lint(cwd: Path) -> tuple[int, set[str], str]:
    if not LINT_IMPORTS.exists():
        pytest.fail(f"{LINT_IMPORTS} is missing; install the test extra (uv sync --extra test).")
    result = subprocess.run([str(LINT_IMPORTS), "--no-cache"], cwd=cwd, capture_output=True, text=True, timeout=120)
    out = result.stdout + result.stderr
    return result.returncode, set(re.findall(r"^- (\S+ -> \S+)", out, flags=re.M)), out


# --- the AST import graph -------------------------------------------------------------------------


def _module_name(root: Path, path: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imports(tree: ast.AST, module: str, is_package: bool) -> set[str]:
    """Every module an import statement in `tree` names, wherever the statement stands (functions, methods,
    try blocks), except under `if TYPE_CHECKING:` (never run; the contract excludes them too)."""
    found: set[str] = set()
    stack = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, ast.If) and _is_type_checking(node):
            stack.extend(node.orelse)
            continue
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                package = module if is_package else module.rpartition(".")[0]
                for _ in range(node.level - 1):
                    package = package.rpartition(".")[0]
                base = f"{package}.{base}".rstrip(".")
            found.add(base)
            found.update(f"{base}.{alias.name}" for alias in node.names)  # kept below only if it is a module
        stack.extend(ast.iter_child_nodes(node))
    return found


def import_graph(root: Path, package: str = "qgf_core") -> dict[str, set[str]]:
    """module -> the modules of `package` it imports (ast, function-level imports included)."""
    files = {_module_name(root, p): p for p in sorted((root / package).rglob("*.py")) if "assets" not in p.parts}
    graph: dict[str, set[str]] = {}
    for module, path in files.items():
        named = _imports(ast.parse(path.read_text(), str(path)), module, path.name == "__init__.py")
        graph[module] = {m for m in named if m in files and m != module}
        graph[module] |= {m for m in named if m.split(".")[0] == "qgf_cli"}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[set[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    found: list[set[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.add(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(component)

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10_000))
    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def layers(pyproject: Path) -> list[list[str]]:
    """The qgf_core contract's layers, top first, each a list of sibling names (`|` independent)."""
    config = tomllib.loads(pyproject.read_text())["tool"]["importlinter"]
    (contract,) = [c for c in config["contracts"] if c.get("containers") == ["qgf_core"]]
    assert not any(":" in layer for layer in contract["layers"]), "layers are whole packages or modules, joined by | only"
    return [[name.strip(" ()") for name in layer.split("|")] for layer in contract["layers"]]


def layer_violations(graph: dict[str, set[str]], stack: list[list[str]]) -> list[str]:
    """`a -> b` for each import that runs up the layers, between `|` siblings, into the CLI, or from a module
    that no layer names."""
    position = {f"qgf_core.{name}": (depth, name) for depth, layer in enumerate(stack) for name in layer}

    def where(module: str):
        parts = module.split(".")
        return position.get(".".join(parts[:2])) if len(parts) > 1 else None  # the root package has no layer

    bad = []
    for a, targets in sorted(graph.items()):
        if a != "qgf_core" and where(a) is None:
            bad.append(f"{a} is in no layer")
            continue
        for b in sorted(targets):
            if b.startswith("qgf_cli"):
                bad.append(f"{a} -> {b}")
                continue
            la, lb = where(a), where(b)
            if la is None or lb is None or la[1] == lb[1]:
                continue
            if la[0] >= lb[0]:  # same depth: independent siblings; larger depth: a lower layer
                bad.append(f"{a} -> {b}")
    return bad


# --- tests ------------------------------------------------------------------------------------------


def test_lint_imports_keeps_the_contract():
    code, broken, out = _lint(ROOT)
    assert code == 0, f"imports that run up the layers (see [tool.importlinter] in pyproject.toml): {sorted(broken)}\n{out[-3000:]}"


def test_the_import_graph_has_no_cycle_and_no_import_up_the_layers():
    graph = import_graph(ROOT)
    assert len(graph) > 60 and sum(map(len, graph.values())) > 150, "the walk found too little to be the package"
    assert layer_violations(graph, layers(ROOT / "pyproject.toml")) == []
    assert cycles(graph) == [], "modules that import each other (directly or around a circle)"


def test_the_graph_sees_imports_inside_functions():
    tree = ast.parse("def f():\n    from qgf_core.chunks import store\n    import qgf_core.files\n\nif TYPE_CHECKING:\n    import qgf_core.paths\n")
    assert _imports(tree, "qgf_core.x", False) >= {"qgf_core.chunks", "qgf_core.chunks.store", "qgf_core.files"}
    assert "qgf_core.paths" not in _imports(tree, "qgf_core.x", False)
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [{"a", "b", "c"}]


PLANTED = [
    ("qgf_core/errors.py", "import qgf_cli.main", "qgf_core.errors -> qgf_cli.main"),
    ("qgf_core/chunks/store.py", "import qgf_core.serve.server", "qgf_core.chunks.store -> qgf_core.serve.server"),
    ("qgf_core/policy/tiny.py", "import qgf_core.critic.modeling_critic", "qgf_core.policy.tiny -> qgf_core.critic.modeling_critic"),
    # the deployed critic never reads the chunk store; training it does
    ("qgf_core/critic/artifact.py", "import qgf_core.chunks.store", "qgf_core.critic.artifact -> qgf_core.chunks.store"),
    # a function-level import from below into critic training (issue 30: a lazy re-export hid this one)
    ("qgf_core/rollouts/labels.py", "def _planted():\n    from qgf_core.critic_training.trainer import train_critic\n",
     "qgf_core.rollouts.labels -> qgf_core.critic_training.trainer"),
]


def _plant(tmp_path: Path, module: str, line: str) -> None:
    ignore = shutil.ignore_patterns("assets", "__pycache__")
    for package in ("qgf_cli", "qgf_core"):
        shutil.copytree(ROOT / package, tmp_path / package, ignore=ignore)
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    target = tmp_path / module
    target.write_text(target.read_text() + f"\n\n{line}\n")


@pytest.mark.parametrize("module, line, expected", PLANTED)
def test_the_contract_catches_an_import_up_the_layers(tmp_path, module, line, expected):
    """A copy of the packages with one import added against the layers: lint-imports names that import."""
    _plant(tmp_path, module, line)
    code, broken, out = _lint(tmp_path)
    assert code != 0 and expected in broken, out[-3000:]


@pytest.mark.parametrize("module, line, expected", PLANTED)
def test_the_graph_walk_catches_an_import_up_the_layers(tmp_path, module, line, expected):
    _plant(tmp_path, module, line)
    assert expected in layer_violations(import_graph(tmp_path), layers(tmp_path / "pyproject.toml"))


def test_the_graph_walk_catches_a_planted_cycle(tmp_path):
    """artifact imports configuration_critic; the planted import closes the circle inside one layer, which the
    layers alone would allow."""
    _plant(tmp_path, "qgf_core/critic/configuration_critic.py", "def _planted():\n    from qgf_core.critic import artifact\n")
    assert any({"qgf_core.critic.artifact", "qgf_core.critic.configuration_critic"} <= c for c in cycles(import_graph(tmp_path)))
