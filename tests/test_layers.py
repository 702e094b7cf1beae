"""The package's layers: data → reward → agent → session → UI, imports never upward."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "prefrl_nb"

LAYERS: dict[str, int] = {
    "config": 0, "envs": 0, "segments": 0, "database": 0, "stats": 0,
    "reward_model": 1, "reward_features": 1, "query_selection": 1, "teachers": 1,
    "analysis": 1,
    "reward_wrapper": 2, "rollouts": 2, "rl": 2, "evaluation": 2, "clips": 2,
    "child": 3, "fit_process": 3, "clip_process": 3, "session": 3, "workbench": 3,
    "plots": 4, "panel": 4, "cli": 4, "demo": 4,
}
"""Layer of each module (a subpackage by its name): a module may import its own layer and
those below. Imports only for type checking are allowed to point anywhere."""

CONVENIENCES = {("workbench", "panel"), ("workbench", "plots")}
"""``wb.panel()`` and ``wb.plot()`` import the UI when called, never before (see
:func:`test_the_workbench_never_imports_the_ui`)."""


def module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE).with_suffix("")
    return rel.parts[0]


def runtime_imports(path: Path) -> set[str]:
    """prefrl_nb modules imported at run time (``if TYPE_CHECKING:`` blocks skipped)."""
    tree = ast.parse(path.read_text())
    found: set[str] = set()

    def visit(node: ast.AST) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and "TYPE_CHECKING" in ast.unparse(child.test):
                continue
            if isinstance(child, ast.ImportFrom) and child.module:
                names = [child.module] + [f"{child.module}.{a.name}" for a in child.names]
            elif isinstance(child, ast.Import):
                names = [a.name for a in child.names]
            else:
                names = []
            for name in names:
                parts = name.split(".")
                if parts[0] == "prefrl_nb" and len(parts) > 1 and parts[1] in LAYERS:
                    found.add(parts[1])
            visit(child)

    visit(tree)
    return found


def test_every_module_has_a_layer() -> None:
    names = {module_name(p) for p in PACKAGE.rglob("*.py")} - {"__init__"}
    assert names <= set(LAYERS), sorted(names - set(LAYERS))


def test_no_module_imports_from_a_higher_layer() -> None:
    upward = []
    for path in sorted(PACKAGE.rglob("*.py")):
        name = module_name(path)
        if name == "__init__":
            continue
        for imported in runtime_imports(path):
            if LAYERS[imported] > LAYERS[name] and (name, imported) not in CONVENIENCES:
                upward.append(f"{path.relative_to(PACKAGE)} imports {imported}")
    assert not upward, upward


def test_the_workbench_never_imports_the_ui() -> None:
    code = ("import sys, prefrl_nb.workbench, prefrl_nb.session.turns; "
            "bad = [m for m in ('ipywidgets', 'anywidget', 'prefrl_nb.panel') "
            "if m in sys.modules]; print(bad); sys.exit(bool(bad))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr
