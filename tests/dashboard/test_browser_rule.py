"""When the browser tests skip and when they fail."""

from __future__ import annotations

import pytest

from .conftest import need_browser


def test_missing_browser_skips_outside_ci(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("VOLTSENSE_CHROMIUM", "/nonexistent/chromium")
    monkeypatch.delenv("CI", raising=False)
    monkeypatch.delenv("VOLTSENSE_REQUIRE_BROWSER", raising=False)
    with pytest.raises(pytest.skip.Exception, match="chromium is not installed"):
        need_browser()


@pytest.mark.parametrize("env", [("CI", "true"), ("VOLTSENSE_REQUIRE_BROWSER", "1")])
def test_missing_browser_fails_in_ci(monkeypatch: pytest.MonkeyPatch, env: tuple[str, str]) -> None:
    monkeypatch.setenv("VOLTSENSE_CHROMIUM", "/nonexistent/chromium")
    monkeypatch.delenv("CI", raising=False)
    monkeypatch.delenv("VOLTSENSE_REQUIRE_BROWSER", raising=False)
    monkeypatch.setenv(*env)
    with pytest.raises(pytest.fail.Exception, match="required here"):
        need_browser()
