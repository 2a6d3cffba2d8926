"""Who may import whom (the README's package table): the model and config at the bottom.

``aero_rt.model`` (the plant and the config) imports numpy and scipy only; ``controllers``
and ``drivers`` import it and nothing else of ``aero_rt``, not even lazily inside a
function; loading a bank file imports no synthesis code. The import statements are read
from the source (so an import inside a function counts), and what an import really loads is
checked in a fresh interpreter.
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _imports(path: Path) -> list[tuple[int, str]]:
    """Every module an ``import`` / ``from ... import`` in ``path`` names, with its line."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.extend((node.lineno, alias.name) for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.extend((node.lineno, f"{node.module}.{alias.name}") for alias in node.names)
    return found


def _sources(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


@pytest.mark.parametrize("package", ["controllers", "drivers"])
def test_controllers_and_drivers_import_only_the_bottom_of_aero_rt(package):
    upward = [
        f"{path.relative_to(ROOT)}:{line}: {name}"
        for path in _sources(package)
        for line, name in _imports(path)
        if name.split(".")[0] == "aero_rt" and not name.startswith("aero_rt.model.")
    ]
    assert upward == [], "imports of the service from below:\n" + "\n".join(upward)


def test_the_bottom_layer_imports_nothing_of_the_project():
    project = ("aero_rt", "controllers", "drivers")
    outward = [
        f"{path.relative_to(ROOT)}:{line}: {name}"
        for path in _sources("aero_rt/model")
        for line, name in _imports(path)
        if name.split(".")[0] in project and not name.startswith("aero_rt.model.")
    ]
    assert outward == [], "the bottom layer imports upward:\n" + "\n".join(outward)


def _loaded_after(statement: str) -> list[str]:
    code = (
        "import json, sys\n"
        f"{statement}\n"
        "print(json.dumps(sorted(sys.modules)))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, cwd=ROOT)
    return json.loads(out.stdout)


def test_importing_every_controller_and_driver_loads_no_service_module():
    modules = [
        ".".join(path.relative_to(ROOT).with_suffix("").parts)
        for package in ("controllers", "drivers")
        for path in _sources(package)
    ]
    modules = [m.removesuffix(".__init__") for m in modules]
    loaded = _loaded_after("\n".join(f"import {m}" for m in modules))
    service = [m for m in loaded if m.split(".")[0] == "aero_rt"
               and m not in ("aero_rt", "aero_rt.model") and not m.startswith("aero_rt.model.")]
    assert service == []
    assert "aero_rt.model.plant" in loaded  # the check sees the bottom layer it allows


def test_loading_a_bank_imports_no_synthesis_code():
    loaded = _loaded_after("import aero_rt.controllers.bankfile, aero_rt.controllers.bank")
    synthesis = [m for m in loaded
                 if m in ("aero_rt.controllers.lsdp", "aero_rt.controllers.rga", "aero_rt.controllers.checks",
                          "aero_rt.controllers.design")]
    assert synthesis == []
    assert "aero_rt.controllers.bankfile" in loaded
