"""The package's layering, read from its source: which layer may import which, and no code
reading another module's private names. A rule broken here is an import that ties a lower
layer to a higher one (the rig to the runtime, the plant to anything but the configuration),
which is how a package stops being usable in parts.

The layers, lowest first (each imports only those below it; modules of one layer import each
other freely; the three of the middle row do not import each other):

    config, errors, rt, outputs (and the package's version)
    plant
    rig | estimation | control
    log
    runtime
    studies
    identify
    api
    cli (and __main__)
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import sma_hil

ROOT = Path(sma_hil.__file__).parent
REPO = ROOT.parent

#: layer rank of each top-level name of the package (a module or a subpackage)
LAYER = {"config": 0, "errors": 0, "rt": 0, "outputs": 0, "plant": 1, "kernel": 1.5,
         "rig": 2, "estimation": 2, "control": 2, "log": 3, "runtime": 4, "studies": 5,
         "identify": 6, "api": 7, "cli": 8, "__main__": 9}
#: layers of one rank that must not import each other
APART = {"rig", "estimation", "control"}
#: the public methods of a named tuple (their underscore keeps them from its fields' names)
NAMED_TUPLE_API = {"_replace", "_asdict", "_fields", "_make", "_field_defaults"}


def _module_name(path: Path) -> str:
    parts = path.relative_to(REPO).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _is_module(module: str) -> bool:
    p = REPO / Path(*module.split("."))
    return p.with_suffix(".py").is_file() or p.is_dir()


def _imports(path: Path) -> list[tuple[str, list[str]]]:
    """(absolute module, names imported from it) for each project import in ``path``."""
    name = _module_name(path) if path.is_relative_to(ROOT) else ""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out: list[tuple[str, list[str]]] = []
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
            subs = [n for n in names if _is_module(f"{module}.{n}")]
            out.extend((f"{module}.{n}", []) for n in subs)
            rest = [n for n in names if n not in subs]
            if rest:
                out.append((module, rest))
        elif isinstance(node, ast.Import):
            out.extend((a.name, []) for a in node.names if a.name.split(".")[0] == "sma_hil")
    return out


MODULES = {_module_name(p): _imports(p) for p in sorted(ROOT.rglob("*.py"))}
#: every Python file of the repository's own code
SOURCES = sorted([*ROOT.rglob("*.py"), *(REPO / "tests").rglob("*.py"),
                  *(REPO / "tools").rglob("*.py"), *(REPO / "examples").rglob("*.py")])


def _layer(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def test_the_walk_finds_the_layers_and_their_imports():
    """The checks below read real imports (a walk that found none would pass them all)."""
    assert {"sma_hil.rig.emulator", "sma_hil.log.recorder", "sma_hil.runtime.loop"} <= set(MODULES)
    assert ("sma_hil.rig.protocol", []) in MODULES["sma_hil.runtime.loop"]
    assert ("sma_hil.log.schema", ["TOPIC_NAMES"]) in MODULES["sma_hil.log.pipe"]
    assert {_layer(m) for m in MODULES} - {""} <= set(LAYER), "a module outside every layer"


@pytest.mark.parametrize("module", sorted(MODULES))
def test_no_import_reaches_up_a_layer(module):
    mine = _layer(module)
    if mine == "":          # the package itself: its version and lazy public names
        return
    for imported, _ in MODULES[module]:
        theirs = _layer(imported)
        if theirs in ("", mine):
            continue
        assert LAYER[theirs] <= LAYER[mine], f"{module} imports {imported}, a layer above it"
        assert not (mine in APART and theirs in APART), \
            f"{module} imports {imported}: {mine} and {theirs} stand apart"


def test_nothing_imports_the_command_line_but_main():
    users = {m for m, imps in MODULES.items() for i, _ in imps if i.startswith("sma_hil.cli")
             and not m.startswith("sma_hil.cli")}
    assert users <= {"sma_hil.__main__"}


def _private_reads(path: Path) -> list[str]:
    """``x._name`` read through an imported module, or through any object but ``self``/
    ``cls`` outside the package, and private names imported from a module."""
    tree = ast.parse(path.read_text(), str(path))
    modules: set[str] = set()
    found = []
    in_package = path.is_relative_to(ROOT)
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            modules.update((a.asname or a.name).split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            for a in node.names:
                if a.name.startswith("_") and not a.name.startswith("__"):
                    found.append(f"{path}:{node.lineno}: imports {a.name}")
                if (node.module or "").startswith("sma_hil") or node.level:
                    modules.add(a.asname or a.name)
    for node in ast.walk(tree):
        if not (isinstance(node, ast.Attribute) and node.attr.startswith("_")
                and not node.attr.startswith("__") and node.attr not in NAMED_TUPLE_API):
            continue
        owner = node.value
        name = owner.id if isinstance(owner, ast.Name) else None
        if name in ("self", "cls"):
            continue
        if name in modules or not in_package:
            found.append(f"{path}:{node.lineno}: reads {ast.unparse(node)}")
    return found


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(REPO)))
def test_no_private_name_is_read_from_outside(path):
    assert not _private_reads(path)


def test_the_private_read_check_sees_one():
    """The check above finds what it is for (a check that finds nothing passes anything)."""
    probe = REPO / "tests" / "_probe_private_read.py"
    assert _private_reads(ROOT / "runtime" / "loop.py") == []
    try:
        probe.write_text("from sma_hil.estimation import coupled\n"
                         "x = coupled._SPREAD\nest = object()\nest._y\n")
        found = _private_reads(probe)
    finally:
        probe.unlink()
    assert [f.split(": ", 1)[1] for f in found] == ["reads coupled._SPREAD", "reads est._y"]
