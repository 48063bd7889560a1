"""Which modules run compiled, and the guard that never lets a stale build run.

The modules of the control tick (servo, controller, simulated arm, session, mapping,
participant, loop, pose conversions, the sample rows) are compiled with mypyc when the package
is installed (``setup.py`` reads :data:`COMPILED` from this file): the same Python source, type
checked, turned into C. Calls into numpy and Pinocchio cost what they cost; the Python between
them (attribute access, float arithmetic, small tuples) gets several times faster, and the
headless study with it. The source stays the one definition of what the code does.

Two things make the interpreted source run instead of the build, for every module listed
(cross-module calls inside a mypyc build are direct C calls, so a mix would run old code):

- ``WAND_TELEOP_PURE_PYTHON=1`` in the environment (profiling with cProfile, debugging, or
  comparing the two builds);
- a stale build: a listed source file that is newer than the compiled library, as after an edit
  or a ``git checkout``. A warning says so once; ``make build`` (or any ``make`` target that
  installs) compiles again.

This module is imported by ``robot/__init__.py`` before anything else of the project, uses the
standard library only, and is read by ``setup.py`` without importing the package. It lists
modules of both packages because a mypyc build is one unit (robot stays below app otherwise).
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import importlib.util
import os
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path
from types import ModuleType

#: The compiled modules, in the order mypyc is given them.
COMPILED: tuple[str, ...] = (
    "robot.state",
    "robot.servo",
    "robot.controller",
    "robot.sim",
    "app.frames",
    "app.mapping",
    "app.session",
    "app.participant",
    "app.loop",
    "app.recording",
)

#: Extension modules written in C (``<module>.c`` beside the package's sources): the servo's
#: and the simulated arm's small-vector algebra. Built and used with the mypyc build only.
C_KERNELS: tuple[str, ...] = ("robot._tick_kernel",)

#: The shared library mypyc builds for the group (``<GROUP>__mypyc.<abi>.so`` at the top level).
GROUP = "wand_teleop_native"

PURE_ENV = "WAND_TELEOP_PURE_PYTHON"

_ROOT = Path(__file__).resolve().parent.parent

# A wheel's files are unpacked one after another, so an installed source can be a fraction of a
# second newer than its extension without having changed.
_MTIME_SLACK_S = 2.0


def source_path(module: str, root: Path = _ROOT) -> Path:
    """The source of a listed module under the project ``root`` (``.c`` for a C kernel)."""
    return root.joinpath(*module.split(".")).with_suffix(".c" if module in C_KERNELS else ".py")


def compiled_path(module: str, root: Path = _ROOT) -> Path | None:
    """The compiled extension of ``module`` under ``root``, or None if there is none."""
    src = source_path(module, root)
    for suffix in importlib.machinery.EXTENSION_SUFFIXES:
        candidate = src.with_suffix(suffix)
        if candidate.exists():
            return candidate
    return None


def group_library(root: Path = _ROOT) -> Path | None:
    """The group's shared library under ``root``, or None if there is none."""
    for suffix in importlib.machinery.EXTENSION_SUFFIXES:
        candidate = root / f"{GROUP}__mypyc{suffix}"
        if candidate.exists():
            return candidate
    return None


def stale_sources(modules: Sequence[str] = COMPILED + C_KERNELS, root: Path = _ROOT) -> list[str]:
    """The listed modules whose source is newer than the build, or that have no build.

    Empty when every module has an extension and the group library is newer than every source
    (an empty list also when nothing was compiled at all: see :func:`build_state`).
    """
    library = group_library(root)
    built = library.stat().st_mtime if library is not None else None
    stale = []
    for module in modules:
        extension = compiled_path(module, root)
        if extension is None or built is None:
            stale.append(module)
            continue
        oldest_build = min(built, extension.stat().st_mtime)
        if source_path(module, root).stat().st_mtime > oldest_build + _MTIME_SLACK_S:
            stale.append(module)
    return stale


def build_state(
    modules: Sequence[str] = COMPILED + C_KERNELS, root: Path = _ROOT
) -> tuple[str, list[str]]:
    """("compiled" | "not compiled" | "stale", the stale modules) for the tree at ``root``."""
    if group_library(root) is None and all(compiled_path(m, root) is None for m in modules):
        return "not compiled", []
    stale = stale_sources(modules, root)
    return ("stale", stale) if stale else ("compiled", [])


class _SourceFinder(importlib.abc.MetaPathFinder):
    """Finds the listed modules' ``.py`` files, ahead of the extension beside them."""

    def __init__(self, modules: Sequence[str]) -> None:
        self.modules = frozenset(modules)

    def find_spec(
        self, fullname: str, path: Sequence[str] | None, target: ModuleType | None = None
    ) -> importlib.machinery.ModuleSpec | None:
        if fullname not in self.modules or not path:
            return None
        source = Path(path[0]) / (fullname.rpartition(".")[2] + ".py")
        if not source.exists():
            return None
        return importlib.util.spec_from_file_location(fullname, source)


_mode: str | None = None


def tick_kernel(use: bool | None = None) -> ModuleType | None:
    """``robot._tick_kernel`` when the compiled build runs, else None (the numpy path).

    Args:
        use: None for the kernel if the build runs, False for never (the reference path), True
            to require it.

    Raises:
        robot.errors.InvalidServoConfig: ``use=True`` in a process that runs the sources.
    """
    if use is False:
        return None
    if running() != "compiled":
        if use:
            from robot.errors import InvalidServoConfig  # stdlib only at import (module doc)

            raise InvalidServoConfig(f"no tick kernel: this process runs {running()}")
        return None
    return importlib.import_module("robot._tick_kernel")


def running() -> str:
    """How the listed modules run in this process: "compiled", or "source (why)"."""
    if _mode is None:
        install()
    assert _mode is not None
    return _mode


def install() -> str:
    """Decide once per process whether the build or the source runs (see the module doc)."""
    global _mode
    if _mode is not None:
        return _mode
    already = [m for m in COMPILED if m in sys.modules]
    state, stale = build_state()
    if os.environ.get(PURE_ENV, "") not in ("", "0"):
        _mode = f"source ({PURE_ENV} is set)"
    elif state == "not compiled":
        _mode = "source (not compiled: installed without the mypyc build)"
    elif state == "stale":
        names = ", ".join(str(source_path(m).relative_to(_ROOT)) for m in stale)
        _mode = f"source (changed since the build: {names}; `make build` compiles again)"
        warnings.warn(
            f"wand-teleop runs its sources, not the compiled build: {names} changed since the "
            "build. Results are the same, slower; `make build` compiles again.",
            RuntimeWarning,
            stacklevel=2,
        )
    else:
        _mode = "compiled"
    if _mode != "compiled":
        if already:  # imported compiled before the decision: a mix would run old code
            raise ImportError(f"robot.native must be imported first; already imported: {already}")
        sys.meta_path.insert(0, _SourceFinder(COMPILED))
    return _mode
