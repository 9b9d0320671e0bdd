"""The test session's set-up, for tests/ and for the code examples of README.md and docs/.

The examples: every ```python block of README.md and docs/*.md is a test (pytest-markdown-docs, with
``--markdown-docs`` in pyproject.toml's addopts). Each runs on its own, in a fresh namespace, from an empty
folder of its own, as a reader pastes it after the README's install line. An example that uses an optional
extra gets that extra's ``needs_module`` mark (``_EXAMPLE_NEEDS``), so it is skipped where the extra is
missing, like the tests below; one that starts Ray joins the Ray tests' worker.

Tests that need what pip cannot install (a system GL library) or an optional extra.

Mark them ``@pytest.mark.needs_render`` or ``@pytest.mark.needs_module("name", "pip install ...")``.
Where the piece is missing they are skipped with a reason that says what to install (``pytest -rs``
lists them). With ``TD3_REQUIRE_ALL=1`` (set by ``.ci/run``, which installs everything) a missing
piece fails the test instead, so a broken install step cannot turn into a quiet green run. Only the
presence of the piece is checked: where it is present the test runs and can fail.
"""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "tests"))  # the tests' helper modules

# Not tests: the site's MkDocs hooks (they import mkdocs) and the files the tests read.
collect_ignore = ["docs/hooks.py"]
collect_ignore_glob = ["tests/fixtures/*"]

REQUIRE_ALL = "TD3_REQUIRE_ALL"
CACHE = "JAX_COMPILATION_CACHE_DIR"
_made_cache: list[str] = []


def _share_compiled_programs() -> None:
    """One JAX compilation cache for this test session: its workers and every process its tests start
    (td3 commands, sweep trials) reuse what another compiled. Most tests build the same tiny networks,
    and on a CPU XLA's compile is most of their time. Set before JAX is imported (it reads these then);
    a cache hit runs the same executable a compile would make. A fresh folder per session."""
    if os.environ.get(CACHE):
        return  # a worker of this session (the controller set it), or the caller's own choice
    import tempfile

    folder = tempfile.mkdtemp(prefix="td3-jax-cache-")
    _made_cache.append(folder)
    os.environ[CACHE] = folder
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "-1"


_share_compiled_programs()


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "needs_render: needs a headless MuJoCo renderer (libOSMesa or EGL)")
    config.addinivalue_line(
        "markers", "needs_module(name, install): needs an optional module; install says how to get it"
    )


def pytest_unconfigure(config: pytest.Config) -> None:
    import shutil

    for folder in _made_cache:
        shutil.rmtree(folder, ignore_errors=True)


@pytest.hookimpl(optionalhook=True)  # pytest-xdist's hook: this conftest loads without it too
def pytest_xdist_auto_num_workers(config: pytest.Config) -> int:
    """``-n auto`` (pyproject's addopts): one worker per core this process may use, at most 4 (each
    worker holds its own JAX, ~0.5 GB, and several tests start processes of their own)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return max(1, min(4, cores))


# What a README or docs example needs beyond the core install, told by what its code uses.
_EXAMPLE_NEEDS = (
    ("onnxruntime", "onnxruntime", 'the extra: pip install -e ".[export]"'),
    ("td3.sweep(", "ray", 'the extra: pip install -e ".[sweep]"'),
    ("Fetch", "gymnasium_robotics", 'the extra: pip install -e ".[robotics]"'),
    ("compare(", "rliable", 'the extra: pip install -e ".[compare]"'),
)


def is_example(item: pytest.Item) -> bool:
    """Whether ``item`` is a code example of README.md or docs/ (pytest-markdown-docs' item)."""
    return type(item).__name__ == "MarkdownInlinePythonItem"


@pytest.hookimpl(tryfirst=True)  # before pytest-xdist reads the xdist_group marks
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """The examples' marks; then the Ray tests first: they are one group on one worker and the longest
    chain of the suite, so the other workers take the rest meanwhile instead of waiting for them."""
    for item in items:
        if is_example(item):
            code = str(getattr(item, "code", ""))
            for needle, module, install in _EXAMPLE_NEEDS:
                if needle in code:
                    item.add_marker(pytest.mark.needs_module(module, install))
            if "td3.sweep(" in code:
                item.add_marker(pytest.mark.xdist_group("ray"))
    items.sort(key=lambda item: item.get_closest_marker("xdist_group") is None)


@pytest.fixture(autouse=True)
def _examples_run_in_an_empty_folder(request: pytest.FixtureRequest, tmp_path: Path, monkeypatch) -> None:
    """A README or docs example runs in an empty folder of its own, as a reader's would."""
    if is_example(request.node):
        monkeypatch.chdir(tmp_path)


def missing(item: pytest.Item) -> str | None:
    """What ``item`` needs that this machine lacks, as a reason naming the install; None if nothing."""
    if item.get_closest_marker("needs_render") is not None:
        from td3.use.video import renderer_problem

        problem = renderer_problem()
        if problem is not None:
            return problem
    for mark in item.iter_markers("needs_module"):
        name, install = mark.args
        if importlib.util.find_spec(name) is None:
            return f"needs {name}: {install}"
    return None


def require(reason: str | None) -> None:
    """Skip with ``reason``, or fail under TD3_REQUIRE_ALL=1; nothing when ``reason`` is None."""
    if reason is None:
        return
    if os.environ.get(REQUIRE_ALL, "") not in ("", "0"):
        pytest.fail(f"{REQUIRE_ALL}=1 but {reason}", pytrace=False)
    pytest.skip(reason)


def pytest_runtest_setup(item: pytest.Item) -> None:
    require(missing(item))


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory: pytest.TempPathFactory):
    """A finished tiny Pendulum-v1 run (tests/tiny_pendulum.py's config, 400 steps, one checkpoint at 400):
    the real files that test_hostile_files.py and test_fuzz.py damage copies of. Never modify it."""
    import tiny_pendulum

    import td3

    out = tmp_path_factory.mktemp("tiny") / "run"
    config = tiny_pendulum.tiny(eval_every=400, checkpoint_every=400, log_every=400)
    td3.train("Pendulum-v1", config, steps=400, seed=0, out=out, progress=False)
    return out
