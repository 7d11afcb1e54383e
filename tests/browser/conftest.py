"""Headless Chromium for the browser tests: Debian's ``chromium`` (``.ci/run`` installs it).

``chromium.dump_dom(url)`` returns the DOM after the page's scripts ran (``--dump-dom``), so a
page script can write what it checked (an image's ``naturalWidth``) into the DOM for the test
to read; ``chromium.screenshot(url, path)`` writes a PNG. Outside CI a missing chromium skips
the test; in CI (CI set) it fails it, so a browser test never passes by not running.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

import pytest

CANDIDATES = ("chromium", "chromium-browser", "google-chrome")


@dataclass(frozen=True)
class Chromium:
    """One headless browser binary; each call starts a fresh browser with its own profile."""

    binary: str
    timeout_seconds: float = 120.0

    def _run(self, url: str, *flags: str, budget_ms: int, window: tuple[int, int]) -> subprocess.CompletedProcess:
        with tempfile.TemporaryDirectory(prefix="prefeval-chromium-") as profile:
            command = [
                self.binary, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                "--no-first-run", "--disable-extensions", f"--user-data-dir={profile}",
                f"--window-size={window[0]},{window[1]}",
                # Virtual time runs the page's timers and network until they are idle or the
                # budget is spent, so a script-built page is complete when the DOM is dumped.
                f"--virtual-time-budget={budget_ms}", *flags, url,
            ]
            result = subprocess.run(command, capture_output=True, text=True, timeout=self.timeout_seconds)
        if result.returncode != 0:
            raise AssertionError(f"chromium exited {result.returncode} on {url}: {result.stderr[-2000:]}")
        return result

    def dump_dom(self, url: str, *, budget_ms: int = 5000, window: tuple[int, int] = (1280, 1024)) -> str:
        """The serialised DOM of ``url`` (``file://`` or ``http://``) after its scripts ran."""
        return self._run(url, "--dump-dom", budget_ms=budget_ms, window=window).stdout

    def screenshot(
        self, url: str, path: Path, *, budget_ms: int = 5000, window: tuple[int, int] = (1280, 1024)
    ) -> Path:
        """A PNG of the page's first ``window`` pixels, written to ``path``."""
        self._run(url, f"--screenshot={path}", budget_ms=budget_ms, window=window)
        if not path.exists() or path.stat().st_size == 0:
            raise AssertionError(f"chromium wrote no screenshot of {url} to {path}")
        return path


def find_chromium() -> str | None:
    for name in CANDIDATES:
        found = shutil.which(name)
        if found:
            return found
    return None


@pytest.fixture(scope="session")
def chromium() -> Chromium:
    binary = os.environ.get("PREFEVAL_TEST_CHROMIUM") or find_chromium()
    if binary is None:
        message = f"no headless browser found (tried {', '.join(CANDIDATES)}; PREFEVAL_TEST_CHROMIUM names one)"
        if os.environ.get("CI"):
            pytest.fail(message + " (CI must install it: see .ci/run)")
        pytest.skip(message)
    return Chromium(binary)


@pytest.fixture
def browser(chromium):
    """A headless chromium driven over the DevTools pipe (tests/browser/devtools.py)."""
    from tests.browser.devtools import DevTools

    tools = DevTools(chromium.binary)
    yield tools
    tools.close()
