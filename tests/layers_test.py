"""Who may import whom: the service's layers as packages, bottom up.

=====================  =========================================================
layer (package)        may import (of the project)
=====================  =========================================================
``aero_rt.model``      nothing
``aero_rt.controllers``  the model
``aero_rt.drivers``    the model
``aero_rt.runtime``    the model, controllers, drivers
``aero_rt.streams``    the model, drivers, runtime
``aero_rt.analysis``   the model, controllers, drivers, runtime, streams
``aero_rt.commands``   everything (also ``aero_rt.cli`` and ``aero_rt.__main__``)
=====================  =========================================================

Analysis sits above the streams: its bench harness flies the loop with its sockets, as
``aero-rt run`` does. A layer imports its own modules freely, but no two modules import each
other, directly or round a longer loop. The import statements are read from the source (an
import inside a function or under ``TYPE_CHECKING`` counts), ``controllers/`` and
``drivers/`` as the ``aero_rt.controllers`` and ``aero_rt.drivers`` they install as; what an
import really loads is checked in a fresh interpreter.
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: each layer and the layers below it that it may import
MAY_IMPORT: dict[str, frozenset[str]] = {
    "model": frozenset(),
    "controllers": frozenset({"model"}),
    "drivers": frozenset({"model"}),
    "runtime": frozenset({"model", "controllers", "drivers"}),
    "streams": frozenset({"model", "drivers", "runtime"}),
    "analysis": frozenset({"model", "controllers", "drivers", "runtime", "streams"}),
    "commands": frozenset({"model", "controllers", "drivers", "runtime", "streams",
                           "analysis"}),
}


def _module(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[0] in ("controllers", "drivers"):
        parts.insert(0, "aero_rt")
    return ".".join(parts).removesuffix(".__init__")


def _layer(module: str) -> str | None:
    """The layer of an ``aero_rt`` module; ``None`` for the package itself."""
    parts = module.split(".")
    if parts[0] != "aero_rt" or len(parts) == 1:
        return None
    if parts[1] in MAY_IMPORT:
        return parts[1]
    assert parts[1] in ("cli", "__main__"), f"{module}: in no layer"
    return "commands"


def _sources() -> dict[str, Path]:
    files = [p for d in ("aero_rt", "controllers", "drivers") for p in (ROOT / d).rglob("*.py")]
    return {_module(p): p for p in files}


SOURCES = _sources()


def _imports(path: Path) -> list[tuple[int, str]]:
    """The project modules an ``import`` / ``from ... import`` in ``path`` names, with its
    line (``from a import b`` names ``a.b`` where that is a module, ``a`` otherwise)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found = []
    for node in ast.walk(tree):
        assert not (isinstance(node, ast.ImportFrom) and node.level), (
            f"{path}:{node.lineno}: relative import")
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module:
            names = [f"{node.module}.{alias.name}" if f"{node.module}.{alias.name}" in SOURCES
                     else node.module for alias in node.names]
        else:
            continue
        for name in names:
            if name.split(".")[0] in ("controllers", "drivers"):
                found.append((node.lineno, name))  # the generic name, refused below
            elif name.split(".")[0] == "aero_rt":
                while name not in SOURCES:
                    name = name.rpartition(".")[0]
                found.append((node.lineno, name))
    return found


GRAPH = {module: {name for _, name in _imports(path)} - {module}
         for module, path in SOURCES.items()}


def test_every_module_is_in_a_layer():
    layers = {module: _layer(module) for module in SOURCES}
    assert {layer for layer in layers.values() if layer} == set(MAY_IMPORT)
    assert [m for m, layer in layers.items() if layer is None] == ["aero_rt"]


def test_no_import_of_the_generic_top_level_names():
    generic = [f"{path.relative_to(ROOT)}:{line}: {name}"
               for path in [*SOURCES.values(), *sorted((ROOT / "tests").glob("*.py")),
                            *sorted((ROOT / "benchmarks").glob("*.py"))]
               for line, name in _imports(path) if name.split(".")[0] in ("controllers",
                                                                           "drivers")]
    assert generic == [], "imports of controllers/drivers not as aero_rt.*:\n" + "\n".join(
        generic)


@pytest.mark.parametrize("layer", list(MAY_IMPORT))
def test_a_layer_imports_only_the_layers_it_may(layer):
    allowed = MAY_IMPORT[layer] | {layer}
    wrong = [f"{path.relative_to(ROOT)}:{line}: {name}"
             for module, path in SOURCES.items() if _layer(module) == layer
             for line, name in _imports(path)
             if _layer(name) is not None and _layer(name) not in allowed]
    assert wrong == [], f"{layer} imports what it may not:\n" + "\n".join(wrong)


def test_no_import_circles():
    """Tarjan's strongly connected components of the module graph: all of size one."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    circles: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(GRAPH[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                circles.append(sorted(component))

    for v in sorted(GRAPH):
        if v not in index:
            visit(v)
    assert circles == []


def test_the_checks_see_the_arrows_they_judge():
    """The graph is read, not empty: arrows the layering relies on are found."""
    assert "aero_rt.model.plant" in GRAPH["aero_rt.drivers.sim"]
    assert "aero_rt.controllers.bank" in GRAPH["aero_rt.analysis.scenario"]
    assert "aero_rt.runtime.loop" in GRAPH["aero_rt.analysis.scenario"]
    assert "aero_rt.controllers.loopmodel" in GRAPH["aero_rt.controllers.certificate"]


def _loaded_after(statement: str) -> list[str]:
    code = (
        "import json, sys\n"
        f"{statement}\n"
        "print(json.dumps(sorted(sys.modules)))\n"
    )
    out = subprocess.run([sys.executable, "-I", "-c", code], capture_output=True, text=True,
                         check=True, cwd=ROOT)
    return json.loads(out.stdout)


def test_the_generic_names_are_not_installed():
    """``controllers`` and ``drivers`` install under ``aero_rt`` only."""
    for name in ("controllers", "drivers"):
        done = subprocess.run([sys.executable, "-I", "-c", f"import {name}"],
                              capture_output=True, text=True, cwd=ROOT)
        assert done.returncode != 0 and "ModuleNotFoundError" in done.stderr


def test_importing_every_controller_and_driver_loads_no_service_module():
    modules = [m for m in SOURCES if _layer(m) in ("controllers", "drivers")]
    loaded = _loaded_after("\n".join(f"import {m}" for m in modules))
    service = [m for m in loaded if _layer(m) not in (None, "model", "controllers", "drivers")]
    assert service == []
    assert "aero_rt.model.plant" in loaded  # the check sees the bottom layer it allows


def test_loading_a_bank_imports_no_synthesis_code():
    loaded = _loaded_after("import aero_rt.controllers.bankfile, aero_rt.controllers.bank")
    synthesis = [m for m in loaded
                 if m.removeprefix("aero_rt.controllers.") in ("lsdp", "rga", "checks",
                                                                "design", "certificate")]
    assert synthesis == []
    assert "aero_rt.controllers.bankfile" in loaded


def test_every_package_folder_is_installed():
    """``pyproject.toml`` lists each package (a package-dir mapping cannot be found by
    ``packages.find``): a folder left out would be missing from a wheel."""
    import tomllib

    setup = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["tool"][
        "setuptools"]
    folders = {m for m, p in SOURCES.items() if p.name == "__init__.py"}
    assert set(setup["packages"]) == folders
    assert setup["package-dir"] == {"aero_rt.controllers": "controllers",
                                    "aero_rt.drivers": "drivers"}
