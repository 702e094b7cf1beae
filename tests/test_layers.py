"""The package's layers are its folders; imports only go downward and never in a cycle."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "prefrl_nb"

LAYERS: dict[str, int] = {
    "_lazy": 0, "_moved": 0, "config": 0, "task_defaults": 0, "zoo": 0, "data": 0,
    "envs": 0,
    "reward": 1, "teachers": 1,
    "rl": 2, "media": 2,
    "session": 3,
    "workbench": 4, "analysis": 4, "joining": 4,
    "ui": 5, "cli": 5, "demo": 5,
}
"""Layer of each folder (or top-level module): data → reward → agent and media → session →
workbench and analysis → UI. A module may import its own layer and those below, at run time
or lazily inside a function; imports only for type checking may point anywhere."""

CONVENIENCES = {("prefrl_nb.workbench", "prefrl_nb.ui.panel"),
                ("prefrl_nb.workbench", "prefrl_nb.ui.plots"),
                ("prefrl_nb.joining", "prefrl_nb.ui.panel")}
"""``wb.panel()`` and ``wb.plot()`` import the UI when called, never before (see
:func:`test_the_workbench_never_imports_the_ui`)."""


def module_of(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


MODULES = {module_of(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def layer(module: str) -> int:
    return LAYERS[module.split(".")[1]]


def resolve(name: str) -> str | None:
    """The package module that an imported dotted name refers to (a module or a name in it)."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def runtime_imports(path: Path) -> set[str]:
    """Package modules imported at run time, lazily included (``if TYPE_CHECKING:`` skipped)."""
    tree = ast.parse(path.read_text())
    found: set[str] = set()

    def visit(node: ast.AST) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and "TYPE_CHECKING" in ast.unparse(child.test):
                continue
            if isinstance(child, ast.ImportFrom) and child.module:
                names = [f"{child.module}.{a.name}" for a in child.names]
            elif isinstance(child, ast.Import):
                names = [a.name for a in child.names]
            else:
                names = []
            for name in names:
                if name.startswith("prefrl_nb.") and (module := resolve(name)):
                    found.add(module)
            visit(child)

    visit(tree)
    return found


GRAPH = {module: runtime_imports(path) - {module} for module, path in MODULES.items()}


def test_every_folder_and_module_has_a_layer() -> None:
    tops = {m.split(".")[1] for m in MODULES if m != "prefrl_nb"}
    assert tops <= set(LAYERS), sorted(tops - set(LAYERS))


def test_no_module_imports_from_a_higher_layer() -> None:
    upward = [f"{m} imports {i}" for m, imported in GRAPH.items() if m != "prefrl_nb"
              for i in sorted(imported)
              if i != "prefrl_nb" and layer(i) > layer(m) and (m, i) not in CONVENIENCES]
    assert not upward, upward


def test_no_import_cycles() -> None:
    graph = {m: {i for i in imported if (m, i) not in CONVENIENCES and i != "prefrl_nb"}
             for m, imported in GRAPH.items()}
    cycles: list[list[str]] = []
    state: dict[str, int] = {}  # 1: on the current path, 2: done

    def visit(m: str, path: list[str]) -> None:
        state[m] = 1
        for i in sorted(graph.get(m, ())):
            if state.get(i) == 1:
                cycles.append(path[path.index(i):] + [i] if i in path else [m, i])
            elif i not in state:
                visit(i, path + [i])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
    assert not cycles, [" → ".join(c) for c in cycles]


def test_moved_module_paths_are_not_used_inside_the_package() -> None:
    from prefrl_nb._moved import MOVED

    used = [f"{m} imports {name}" for m, path in MODULES.items() if m != "prefrl_nb._moved"
            for name in MOVED if f"import {name}\n" in path.read_text()
            or f"from {name} import" in path.read_text()]
    assert not used, used


def test_old_module_paths_still_import() -> None:
    code = ("import prefrl_nb.database as d, prefrl_nb.reward_model as r; "
            "from prefrl_nb.evaluation import evaluate_model; "
            "from prefrl_nb.segments import Segment; "
            "print(d.PreferenceDB.__module__, r.RewardEnsemble.__module__, Segment.__module__)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == [
        "prefrl_nb.data.store", "prefrl_nb.reward.ensemble", "prefrl_nb.data.segments"]


def test_the_workbench_never_imports_the_ui() -> None:
    code = ("import sys, prefrl_nb.workbench, prefrl_nb.session.turns; "
            "bad = [m for m in ('ipywidgets', 'anywidget', 'prefrl_nb.ui.panel') "
            "if m in sys.modules]; print(bad); sys.exit(bool(bad))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr


def test_a_layer_offers_the_names_of_its_modules_and_no_others() -> None:
    import prefrl_nb.data
    import prefrl_nb.reward
    from prefrl_nb.data.store import PreferenceDB
    from prefrl_nb.reward.ensemble import RewardEnsemble

    assert prefrl_nb.data.PreferenceDB is PreferenceDB
    assert prefrl_nb.reward.RewardEnsemble is RewardEnsemble
    assert "PreferenceDB" in dir(prefrl_nb.data)
    # What a module merely imports (pathlib's Path, numpy) is not the layer's to offer.
    for name in ("Path", "np", "sqlite3", "_connect"):
        assert name not in dir(prefrl_nb.data)
        with pytest.raises(AttributeError, match=f"no attribute '{name}'"):
            getattr(prefrl_nb.data, name)
