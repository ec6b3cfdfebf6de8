"""The package's layers, read from its import graph (README, "How it fits together").

Every .py under common/, services/ and sguide/ is parsed with `ast`; every import in it
counts (module level, inside functions, under `if TYPE_CHECKING:`), relative forms
resolved. Layers, lowest first: sguide.common < sguide.services < sguide.bench and
sguide.cli. A module may import its own layer or lower ones, and the module graph has
no circle.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
# Source folder -> the package it installs as (pyproject.toml [tool.setuptools.package-dir]).
PACKAGE_DIRS = {"common": "sguide.common", "services": "sguide.services", "sguide": "sguide"}
# What each layer must never import (a prefix of a module name).
FORBIDDEN = {
    "sguide.common": ("sguide.services", "sguide.bench", "sguide.cli"),
    "sguide.services": ("sguide.bench", "sguide.cli"),
}


def module_files() -> dict[str, Path]:
    """Module name -> source file, for every module of the three folders."""
    out = {}
    for folder, package in PACKAGE_DIRS.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            parts = list(path.relative_to(ROOT / folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join([package, *parts])] = path
    return out


def _resolve(module: str, is_package: bool, level: int, name: str | None) -> str:
    """The absolute name of `from <level dots><name> import ...` written in `module`."""
    if level == 0:
        return name or ""
    base = module.split(".")
    # In a package's __init__, one dot is the package itself; in a module, its parent.
    base = base if is_package else base[:-1]
    if level > 1:
        base = base[: -(level - 1)]
    return ".".join(base + ([name] if name else []))


def imports_of(module: str, path: Path, known: set[str]) -> set[str]:
    """Modules of the package that `module` imports (targets outside the package dropped)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    is_package = path.name == "__init__.py"
    targets: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = _resolve(module, is_package, node.level, node.module)
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                # `from pkg import mod` imports the module pkg.mod; `from mod import name`, mod.
                targets.add(sub if sub in known else base)
    out = set()
    for target in targets:
        # `import a.b.c` where only a.b is ours still depends on a.b: the longest known prefix.
        parts = target.split(".")
        while parts and ".".join(parts) not in known:
            parts.pop()
        if parts and ".".join(parts) != module:
            out.add(".".join(parts))
    return out


def import_graph() -> dict[str, set[str]]:
    files = module_files()
    known = set(files)
    return {module: imports_of(module, path, known) for module, path in files.items()}


def upward_imports(graph: dict[str, set[str]]) -> list[str]:
    bad = []
    for module, targets in graph.items():
        for layer, forbidden in FORBIDDEN.items():
            if module == layer or module.startswith(layer + "."):
                bad += [
                    f"{module} -> {t}"
                    for t in sorted(targets)
                    if any(t == f or t.startswith(f + ".") for f in forbidden)
                ]
    return bad


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One circle of the graph as [m0, m1, ..., m0], or None (depth-first search)."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return path[path.index(nxt) :] + [nxt]
            if nxt not in state:
                found = visit(nxt)
                if found:
                    return found
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state:
            found = visit(node)
            if found:
                return found
    return None


# ----------------------------------------------------------------------------- the package


def test_the_graph_covers_the_whole_package():
    graph = import_graph()
    for module in ("sguide.cli", "sguide.common.config", "sguide.services.learner.fused"):
        assert module in graph
    # The learner imports the nets it trains: the reader sees absolute imports.
    assert "sguide.common.nets" in graph["sguide.services.learner.learner"]


def test_no_layer_imports_one_above_it():
    bad = upward_imports(import_graph())
    assert not bad, "upward imports (lower layer -> higher):\n" + "\n".join(bad)


def test_no_circle_between_modules():
    cycle = find_cycle(import_graph())
    assert cycle is None, "import circle: " + " -> ".join(cycle)


# ----------------------------------------------------------------------------- the reader


def _write(root: Path, files: dict[str, str]) -> dict[str, set[str]]:
    for rel, text in files.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    known = {}
    for rel in files:
        parts = list(Path(rel).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        known[".".join(parts)] = root / rel
    return {m: imports_of(m, p, set(known)) for m, p in known.items()}


def test_the_reader_resolves_relative_and_function_level_imports(tmp_path):
    graph = _write(
        tmp_path,
        {
            "pkg/__init__.py": "from . import a\n",
            "pkg/a.py": "def f():\n    from .sub import b\n",
            "pkg/sub/__init__.py": "",
            "pkg/sub/b.py": "from .. import a\nfrom ..a import f\nimport pkg.sub\n",
        },
    )
    assert graph["pkg"] == {"pkg.a"}
    assert graph["pkg.a"] == {"pkg.sub.b"}
    assert graph["pkg.sub.b"] == {"pkg.a", "pkg.sub"}
    assert find_cycle(graph) == ["pkg.a", "pkg.sub.b", "pkg.a"]


def test_the_reader_flags_an_upward_import(tmp_path):
    graph = _write(
        tmp_path,
        {
            "sguide/__init__.py": "",
            "sguide/cli.py": "",
            "sguide/common/__init__.py": "",
            "sguide/common/x.py": "if True:\n    from sguide import cli\n",
        },
    )
    assert upward_imports(graph) == ["sguide.common.x -> sguide.cli"]
    assert find_cycle(graph) is None


@pytest.mark.parametrize("edges", [{"a": {"b"}, "b": {"c"}, "c": set()}, {"a": set()}])
def test_find_cycle_is_none_on_a_tree(edges):
    assert find_cycle(edges) is None
