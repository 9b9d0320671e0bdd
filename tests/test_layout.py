"""The package's layout: no module imports the package's face or another module's private name, the face
loads nothing heavy, and its public names are plain functions and classes. The layers themselves are
import-linter's contracts in pyproject.toml (`lint-imports`, run by .ci/run)."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

import td3

SRC = Path(td3.__file__).parent
MODULES = sorted(p for p in SRC.rglob("*.py") if p.name != "__init__.py" or p.parent != SRC)
SUBMODULES = {p.stem for p in SRC.iterdir() if p.suffix == ".py" or (p / "__init__.py").exists()}


def _name(path: Path) -> str:
    return ".".join(path.relative_to(SRC.parent).with_suffix("").parts)


def _imports(path: Path):
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "td3":
            for alias in node.names:
                yield node.lineno, node.module, alias.name
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == "td3":
                    yield node.lineno, alias.name, None


@pytest.mark.parametrize("path", MODULES, ids=_name)
def test_no_module_imports_the_face_or_a_private_name(path: Path) -> None:
    bad = []
    for line, module, name in _imports(path):
        if module == "td3" and (name is None or name not in SUBMODULES):
            bad.append(f"line {line}: imports td3's face ({name or 'import td3'})")
        if name is not None and name.startswith("_") and not name.startswith("__"):
            bad.append(f"line {line}: from {module} import {name} (private)")
        if any(part.startswith("_") and not part.startswith("__") for part in module.split(".")):
            bad.append(f"line {line}: {module} is private")
    assert not bad, f"{_name(path)}: " + "; ".join(bad)


def test_the_face_re_exports_plain_functions_and_no_module_is_callable() -> None:
    import types

    for name in td3.__all__:
        value = getattr(td3, name)
        assert not isinstance(value, types.ModuleType), f"td3.{name} is a module"
    assert callable(td3.export) and callable(td3.sweep) and callable(td3.train)
    assert td3.export.__module__ == "td3.use.export" and td3.sweep.__module__ == "td3.sweeps.driver"


def test_import_td3_loads_no_jax_and_export_loads_no_training_loop() -> None:
    code = (
        "import sys, td3; light = 'jax' not in sys.modules; "
        "from td3.use.export import export; "
        "print(light, any(m.startswith(('td3.training', 'td3.sweeps')) for m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["True", "False"]
