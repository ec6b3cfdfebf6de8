"""The package's layers, read from its import graph (README, "How it fits together").

Every .py under common/, services/ and sguide/ is parsed with `ast`; every import in it
counts (module level, inside functions, under `if TYPE_CHECKING:`), relative forms
resolved. Layers, lowest first: sguide.common < sguide.services < sguide.bench and
sguide.cli. A module may import its own layer or lower ones, and the module graph has
no circle. Within services/, the roles (the packages actor, learner, replay, evaluator,
robot) never import each other: what two roles share sits below them (services/*.py,
common/), and what wires roles together sits beside them (services/actors.py,
services/train.py, ...). Command-line code (argparse) lives in sguide/ and services/, never
in common/.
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
ROLES = tuple(
    f"sguide.services.{role}" for role in ("actor", "learner", "replay", "evaluator", "robot")
)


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


def role_of(module: str) -> str | None:
    """The role package `module` belongs to (None: not a role's)."""
    return next((r for r in ROLES if module == r or module.startswith(r + ".")), None)


def cross_role_imports(graph: dict[str, set[str]]) -> list[str]:
    """Imports from one role's package into another's."""
    bad = []
    for module, targets in graph.items():
        mine = role_of(module)
        if mine is not None:
            bad += [f"{module} -> {t}" for t in sorted(targets) if role_of(t) not in (None, mine)]
    return bad


def command_line_modules(files: dict[str, Path]) -> list[str]:
    """Modules of sguide.common that import argparse (command-line code)."""
    return sorted(
        module
        for module, path in files.items()
        if (module == "sguide.common" or module.startswith("sguide.common."))
        and "argparse" in _imported_names(path.read_text())
    )


def _imported_names(source: str) -> set[str]:
    """Top-level names of every module that `source` imports (absolute imports)."""
    names = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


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


def test_no_role_imports_another():
    bad = cross_role_imports(import_graph())
    assert not bad, "imports between roles (put what they share below them):\n" + "\n".join(bad)


def test_command_line_code_is_not_in_common():
    bad = command_line_modules(module_files())
    assert not bad, "argparse under common/ (command-line code belongs in sguide/): " + str(bad)


def test_the_graph_covers_sguide_and_its_commands():
    """sguide/ is read too, each sub-command's module among it (sguide.cli's COMMANDS)."""
    from sguide.cli import COMMANDS

    graph = import_graph()
    assert {"sguide.bench.cli", "sguide.experiment"} <= set(graph)
    assert {module for module, _ in COMMANDS.values()} <= set(graph)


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


def test_the_reader_flags_an_import_between_roles(tmp_path):
    files = {
        "sguide/__init__.py": "",
        "sguide/services/__init__.py": "",
        "sguide/services/shared.py": "",
        "sguide/services/wiring.py": "from sguide.services.robot import source\n",
        "sguide/services/robot/__init__.py": "",
        "sguide/services/robot/source.py": "from sguide.services import shared\n",
        "sguide/services/actor/__init__.py": "",
        "sguide/services/actor/loop.py": "def f():\n    from ..robot.source import X\n",
        "sguide/services/actor/service.py": "from . import loop\nfrom .. import shared\n",
    }
    graph = _write(tmp_path, files)
    # Within a role, down to services/ and from a wiring module beside the roles: allowed.
    assert cross_role_imports(graph) == [
        "sguide.services.actor.loop -> sguide.services.robot.source"
    ]
    files["sguide/services/actor/loop.py"] = "from sguide.services import shared\n"
    assert cross_role_imports(_write(tmp_path, files)) == []


def test_the_checker_flags_argparse_in_common(tmp_path):
    module = tmp_path / "cli.py"
    module.write_text("def main():\n    from argparse import ArgumentParser\n")
    quiet = tmp_path / "quiet.py"
    quiet.write_text("import sguide.common.argparse_like\n")
    files = {"sguide.common.sim.cli": module, "sguide.common.quiet": quiet, "sguide.x": module}
    assert command_line_modules(files) == ["sguide.common.sim.cli"]


@pytest.mark.parametrize("edges", [{"a": {"b"}, "b": {"c"}, "c": set()}, {"a": set()}])
def test_find_cycle_is_none_on_a_tree(edges):
    assert find_cycle(edges) is None
