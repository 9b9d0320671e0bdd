"""The skip-or-fail mechanism of conftest.py: a missing extra or renderer skips with its install line,
fails under TD3_REQUIRE_ALL=1, and never hides a real failure when the piece is there."""

from __future__ import annotations

from pathlib import Path

import pytest

pytest_plugins = ["pytester"]

CASES = """
import pytest

@pytest.mark.needs_module("td3_no_such_module", "pip install td3-no-such-extra")
def test_needs_missing_module():
    pass

@pytest.mark.needs_module("json", "always there")
def test_present_module_still_fails():
    assert 1 == 2

@pytest.mark.needs_render
def test_needs_render():
    pass
"""


@pytest.fixture
def cases(pytester: pytest.Pytester, monkeypatch: pytest.MonkeyPatch) -> pytest.Pytester:
    pytester.makeconftest((Path(__file__).parents[1] / "conftest.py").read_text())
    pytester.makepyfile(test_cases=CASES)
    monkeypatch.setenv("MUJOCO_GL", "glfw")  # a backend whose absence is certain here: no display
    monkeypatch.delenv("DISPLAY", raising=False)
    return pytester


def test_missing_pieces_skip_with_their_install_line(cases: pytest.Pytester, monkeypatch) -> None:
    monkeypatch.delenv("TD3_REQUIRE_ALL", raising=False)
    result = cases.runpytest_subprocess("-rs", "-vv")
    result.assert_outcomes(passed=0, failed=1, skipped=2)
    result.stdout.fnmatch_lines(
        [
            "*SKIPPED*needs td3_no_such_module: pip install td3-no-such-extra*",
            "*SKIPPED*MUJOCO_GL=glfw needs a display*",
        ]
    )


def test_require_all_turns_skips_into_failures(cases: pytest.Pytester, monkeypatch) -> None:
    monkeypatch.setenv("TD3_REQUIRE_ALL", "1")
    result = cases.runpytest_subprocess("-rfE", "-vv")
    result.assert_outcomes(passed=0, failed=1, errors=2, skipped=0)  # a missing piece errors in setup
    result.stdout.fnmatch_lines(
        [
            "*ERROR*test_needs_missing_module*TD3_REQUIRE_ALL=1 but needs td3_no_such_module: pip install*",
            "*ERROR*test_needs_render*TD3_REQUIRE_ALL=1 but MUJOCO_GL=glfw needs a display*",
        ]
    )


def test_renderer_problem_names_the_install(monkeypatch: pytest.MonkeyPatch) -> None:
    import td3.use.video

    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    monkeypatch.setattr(td3.use.video, "_loadable", lambda short: short != "OSMesa")
    assert td3.use.video.renderer_problem() == (
        "headless rendering needs the OSMesa library, which is not installed: "
        "apt-get install libosmesa6 libgl1 (Debian/Ubuntu)"
    )
    monkeypatch.setattr(td3.use.video, "_loadable", lambda short: True)
    assert td3.use.video.renderer_problem() is None
    monkeypatch.delenv("MUJOCO_GL")  # unset means OSMesa, as configure_headless chooses
    monkeypatch.setattr(td3.use.video, "_loadable", lambda short: False)
    assert "OSMesa" in td3.use.video.renderer_problem()
