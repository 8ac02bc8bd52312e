"""The package's layering, read from its source: which module may import which, and no module
importing another's private name. A rule broken here is an import that ties a lower layer to
a higher one (the rig to the loop, the log to the rig, the model to anything but the
configuration), which is how a package stops being usable in parts."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import sma_hil

ROOT = Path(sma_hil.__file__).parent


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> list[tuple[str, list[str]]]:
    """(absolute module, names imported from it) for each project import in ``path``."""
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            if module.split(".")[0] != "sma_hil":
                continue
            names = [a.name for a in node.names]
            # `from sma_hil.log import review` imports the module sma_hil.log.review
            subs = [n for n in names if (ROOT.parent / Path(*module.split("."), n)).with_suffix(
                ".py").is_file() or (ROOT.parent / Path(*module.split("."), n)).is_dir()]
            out.extend((f"{module}.{n}", []) for n in subs)
            rest = [n for n in names if n not in subs]
            if rest:
                out.append((module, rest))
        elif isinstance(node, ast.Import):
            out.extend((a.name, []) for a in node.names if a.name.split(".")[0] == "sma_hil")
    return out


MODULES = {_module_name(p): _imports(p) for p in sorted(ROOT.rglob("*.py"))}

#: module (or package prefix) -> project modules it must not import (prefixes match too)
FORBIDDEN = {
    "sma_hil.model": "everything but the configuration, the errors and hysteresis",
    "sma_hil.hysteresis": "everything but the configuration, the errors and the model",
    "sma_hil.rig": ("sma_hil.loop", "sma_hil.session", "sma_hil.cli", "sma_hil.log",
                    "sma_hil.ekf", "sma_hil.control", "sma_hil.safety", "sma_hil.scenario"),
    "sma_hil.log": ("sma_hil.loop", "sma_hil.session", "sma_hil.cli", "sma_hil.rig",
                    "sma_hil.control", "sma_hil.safety", "sma_hil.scenario"),
    "sma_hil.ekf": ("sma_hil.loop", "sma_hil.session", "sma_hil.cli", "sma_hil.rig",
                    "sma_hil.log", "sma_hil.control", "sma_hil.safety"),
    "sma_hil.loop": ("sma_hil.session", "sma_hil.cli"),
    "sma_hil.session": ("sma_hil.cli",),
}
MODEL_MAY_IMPORT = ("sma_hil.config", "sma_hil.errors", "sma_hil.hysteresis", "sma_hil.model")


def _within(module: str, prefix: str) -> bool:
    return module == prefix or module.startswith(prefix + ".")


def test_the_walk_finds_the_packages_and_their_imports():
    """The checks below read real imports (a walk that found none would pass them all)."""
    assert {"sma_hil.rig.emulator", "sma_hil.log.recorder", "sma_hil.loop"} <= set(MODULES)
    assert ("sma_hil.rig.protocol", []) in MODULES["sma_hil.loop"]
    assert ("sma_hil.log.schema", ["TOPIC_NAMES"]) in MODULES["sma_hil.log.pipe"]


@pytest.mark.parametrize("module", sorted(MODULES))
def test_no_import_reaches_up_a_layer(module):
    for owner, rule in FORBIDDEN.items():
        if not _within(module, owner):
            continue
        for imported, _ in MODULES[module]:
            if owner in ("sma_hil.model", "sma_hil.hysteresis"):
                assert imported in MODEL_MAY_IMPORT, f"{module} imports {imported}: {rule}"
            else:
                bad = [f for f in rule if _within(imported, f)]
                assert not bad, f"{module} imports {imported}, a layer above it"


def test_nothing_imports_the_command_line_but_main():
    users = {m for m, imps in MODULES.items() for i, _ in imps if _within(i, "sma_hil.cli")}
    assert users <= {"sma_hil.__main__"}


@pytest.mark.parametrize("module", sorted(MODULES))
def test_no_private_name_crosses_a_module(module):
    private = [f"{src}.{n}" for src, names in MODULES[module] for n in names
               if n.startswith("_") and n != "__version__"]
    assert not private, f"{module} imports private names: {private}"
