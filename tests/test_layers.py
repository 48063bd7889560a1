"""The import direction of docs/architecture.md holds: console -> inputs -> experiment -> data
-> robot, never back.

Every import of the project's own modules is read from the source with ``ast`` (imports inside
functions too: a lazy import is still a dependency), and each must be one its package allows.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent

#: package -> the project packages its modules may import (itself always included). The
#: longest prefix names a module's package; docs/architecture.md states the same table.
ALLOWED: dict[str, frozenset[str]] = {
    "robot": frozenset(),
    # Inside robot the backends sit below the controller and the servo.
    "robot.backends": frozenset({"robot.errors", "robot.model", "robot.gen3"}),
    "app.errors": frozenset(),
    "app.data": frozenset({"app.errors", "robot"}),
    "app.experiment": frozenset({"app.errors", "app.data", "robot"}),
    "app.inputs": frozenset({"app.errors", "app.experiment", "app.data", "robot"}),
    "app.analysis": frozenset({"app.errors", "app.experiment", "app.data", "robot"}),
    "app.pilot": frozenset({"app.errors", "app.inputs", "app.experiment", "app.data", "robot"}),
    "app.console": frozenset({"app.errors", "app.inputs", "app.experiment", "app.data", "robot"}),
    # Sweeps run simulated studies (app.pilot) and report on them (app.analysis).
    "app.sweep": frozenset(
        {"app.errors", "app.pilot", "app.analysis", "app.experiment", "app.data", "robot"}
    ),
    # The CLI names its subcommands' modules as strings and imports them on demand.
    "app.cli": frozenset(),
    "app": frozenset(),  # app/__init__.py
}


def package_of(module: str) -> str:
    """The entry of :data:`ALLOWED` that owns ``module`` (the longest matching prefix)."""
    best = ""
    for package in ALLOWED:
        if (module == package or module.startswith(package + ".")) and len(package) > len(best):
            best = package
    if not best:
        raise AssertionError(f"{module} belongs to no package of ALLOWED")
    return best


def _covers(allowed: str, imported: str) -> bool:
    return imported == allowed or imported.startswith(allowed + ".")


def imports_of(source: str, module: str, is_package: bool = False) -> list[tuple[int, str]]:
    """(line, imported module) for every import of an ``app`` or ``robot`` module in ``source``
    (``is_package``: the source is ``module``'s ``__init__.py``, the package a relative import
    starts from; else the module's own package)."""
    found = []
    parts = module.split(".")
    package_path = parts if is_package else parts[:-1]
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against the module's package
                base = package_path[: len(package_path) - (node.level - 1)]
                name = ".".join([*base, node.module] if node.module else base)
            else:
                name = node.module or ""
            found.append((node.lineno, name))
            # `from robot import gen3` imports the module robot.gen3.
            found += [(node.lineno, f"{name}.{a.name}") for a in node.names]
    return [(line, name) for line, name in found if name.split(".")[0] in ("app", "robot")]


def violations(source: str, module: str, is_package: bool = False) -> list[str]:
    """The imports in ``source`` (the text of ``module``) that its package does not allow."""
    own = package_of(module)
    allowed = ALLOWED[own] | {own}
    bad = []
    for line, imported in imports_of(source, module, is_package):
        if imported in ("app", "robot") and module.split(".")[0] == imported:
            continue  # `from robot import gen3` inside robot: checked by the submodule name
        if any(_covers(a, imported) for a in allowed):
            continue
        bad.append(f"{module}:{line} imports {imported} ({own} may import {sorted(allowed)})")
    return bad


def _modules() -> list[tuple[str, Path]]:
    out = []
    for top in ("app", "robot"):
        for path in sorted((REPO / top).rglob("*.py")):
            parts = list(path.relative_to(REPO).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out.append((".".join(parts), path))
    return out


@pytest.mark.parametrize(("module", "path"), _modules(), ids=lambda v: str(v))
def test_every_import_follows_the_layers(module: str, path: Path) -> None:
    assert violations(path.read_text(), module, path.name == "__init__.py") == []


def test_the_tree_has_the_packages_the_layers_name() -> None:
    modules = {m for m, _ in _modules()}
    for package in ALLOWED:
        assert package in modules, f"{package} is in ALLOWED but not in the tree"


@pytest.mark.parametrize(
    ("module", "source"),
    [
        ("app.data.storage", "from app.experiment.session import Session\n"),
        ("app.experiment.session", "def f():\n    from app.console.runtime import Runtime\n"),
        ("app.experiment.targets", "import app.inputs.hand\n"),
        ("app.inputs.hand", "from app.console import api\n"),
        ("app.console.api", "from app.pilot.simulate import run_study\n"),
        ("robot.servo", "from app.experiment.frames import pose_error\n"),
        ("robot.backends.sim", "from robot.controller import ArmController\n"),
        ("app.data.export", "from ..experiment import layout\n"),
    ],
)
def test_an_import_against_the_flow_is_caught(module: str, source: str) -> None:
    assert len(violations(source, module)) >= 1


def test_a_relative_import_in_a_package_s_init_is_resolved_from_that_package() -> None:
    """In ``app/data/__init__.py``, ``..experiment`` is app.experiment (it was resolved one
    level too high, to a name outside app, and let through)."""
    assert len(violations("from ..experiment import layout\n", "app.data", True)) >= 1
    assert violations("from .storage import Store\n", "app.data", True) == []


@pytest.mark.parametrize(
    ("module", "source"),
    [
        ("app.console.runtime", "from app.inputs.hand import HandInput\n"),
        ("app.experiment.session", "from robot.controller import ArmController\n"),
        ("app.data.storage", "from .recording import sample_row\n"),
        ("robot.backends.sim", "from robot.model import RobotModel\n"),
        ("robot.model", "from robot import gen3\n"),
    ],
)
def test_an_import_with_the_flow_passes(module: str, source: str) -> None:
    assert violations(source, module) == []
