"""The package as others install it: one version string everywhere, and archives that hold the package only.

The wheel and sdist are built from a copy of the project's build inputs (pyproject.toml, MANIFEST.in,
README.md, LICENSE, src/; tests/, docs/ and scripts/ beside them) without the network (``--no-isolation``:
the dev extra installs the backend), so no stale ``build/`` folder of the working tree can leak into them.
``.ci/run`` also builds them with the package index, installs the wheel into a fresh venv and trains from it.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tarfile
import zipfile
from importlib import metadata
from pathlib import Path

import pytest
from typer.testing import CliRunner

ROOT = Path(__file__).resolve().parents[1]
BUILD_INPUTS = ["pyproject.toml", "MANIFEST.in", "README.md", "LICENSE"]
# Copied beside them so that a default of setuptools that picks any of them up (tests/test*.py) shows.
NEIGHBOURS = ["tests", "docs", "scripts"]
# What setuptools writes into every sdist beside the build inputs.
SDIST_EXTRAS = {"PKG-INFO", "setup.cfg"}


def _package_modules() -> set[str]:
    """The package's modules as archive paths, td3/..., from the source tree."""
    src = ROOT / "src"
    modules = (src / "td3").rglob("*.py")
    return {p.relative_to(src).as_posix() for p in modules if "__pycache__" not in p.parts}


def test_one_version_string_in_the_package_its_metadata_and_the_command() -> None:
    import td3
    from td3.cli import app
    from td3.version import __version__

    result = CliRunner().invoke(app, ["--version"])
    assert result.exit_code == 0, result.output
    assert td3.__version__ == __version__ == metadata.version("td3")
    engines = ", ".join(f"{pkg} {metadata.version(pkg)}" for pkg in ("jax", "gymnasium", "mujoco"))
    assert result.output == f"td3 {__version__} ({engines})\n"


def test_pyproject_reads_the_version_from_td3_version() -> None:
    tomllib = pytest.importorskip("tomllib")  # Python >= 3.11
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert "version" not in project["project"] and "version" in project["project"]["dynamic"]
    assert project["tool"]["setuptools"]["dynamic"]["version"] == {"attr": "td3.version.__version__"}


@pytest.mark.needs_module("build", 'pip install -e ".[dev]"')
def test_the_sdist_and_wheel_hold_the_package_and_nothing_else(tmp_path: Path) -> None:
    from td3.version import __version__

    project = tmp_path / "project"
    skip = shutil.ignore_patterns("__pycache__", "*.egg-info")
    for folder in ["src", *NEIGHBOURS]:
        shutil.copytree(ROOT / folder, project / folder, ignore=skip)
    for name in BUILD_INPUTS:
        shutil.copy2(ROOT / name, project / name)
    dist = tmp_path / "dist"
    # Without --sdist/--wheel, build makes the sdist, then the wheel from the unpacked sdist: so the
    # wheel's contents also prove the sdist complete.
    built = subprocess.run(
        [sys.executable, "-m", "build", "--no-isolation", "--outdir", str(dist), str(project)],
        capture_output=True,
        text=True,
    )
    assert built.returncode == 0, built.stdout[-3000:] + built.stderr[-3000:]
    modules = _package_modules()
    assert "td3/cli.py" in modules and "td3/agent/update.py" in modules

    (sdist,) = dist.glob("td3-*.tar.gz")
    top = f"td3-{__version__}/"
    with tarfile.open(sdist) as tar:
        files = {m.name.removeprefix(top) for m in tar.getmembers() if m.isfile()}
        member = tar.extractfile(top + "PKG-INFO")
        assert member is not None
        pkg_info = member.read().decode()
    egg_info = {f for f in files if f.startswith("src/td3.egg-info/")}
    assert files - egg_info == {*BUILD_INPUTS, *SDIST_EXTRAS, *(f"src/{m}" for m in modules)}
    assert f"\nVersion: {__version__}\n" in pkg_info

    (wheel,) = dist.glob(f"td3-{__version__}-py3-none-any.whl")
    info = f"td3-{__version__}.dist-info/"
    with zipfile.ZipFile(wheel) as whl:
        names = set(whl.namelist())
        wheel_meta = whl.read(info + "METADATA").decode()
        entry_points = whl.read(info + "entry_points.txt").decode()
    assert {n for n in names if not n.startswith(info)} == modules  # no tests, results, docs, fixtures
    assert f"\nVersion: {__version__}\n" in wheel_meta
    assert "td3 = td3.cli:main" in entry_points
