"""A small Chrome DevTools Protocol client over ``--remote-debugging-pipe``: Debian's chromium,
driven with no extra package and no browser download (Playwright would bring a Node driver and
a lock entry; the pipe needs no WebSocket client either). Messages are JSON, each ended by NUL:
the browser reads fd 3 and writes fd 4."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import tempfile
import time
from typing import Any

KEY_CODES = {
    "ArrowUp": 38, "ArrowDown": 40, "ArrowLeft": 37, "ArrowRight": 39, ".": 190, "=": 187, "Tab": 9, "Enter": 13,
}
TEXT = {"Enter": "\r"}
"""The text a key types: a keyDown with text is also a keypress (Enter on a button clicks it)."""


class DevTools:
    def __init__(self, binary: str, *, timeout: float = 30.0):
        self.timeout, self.next_id, self.buffer = timeout, 0, b""
        self.profile = tempfile.TemporaryDirectory(prefix="prefeval-devtools-")
        to_browser_r, self.to_browser = os.pipe()
        self.from_browser, from_browser_w = os.pipe()

        def pipes() -> None:  # in the child: the protocol's two descriptors
            os.dup2(to_browser_r, 3)
            os.dup2(from_browser_w, 4)

        self.process = subprocess.Popen(
            [binary, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--no-first-run",
             "--disable-extensions", f"--user-data-dir={self.profile.name}", "--remote-debugging-pipe",
             "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, close_fds=False, preexec_fn=pipes,
        )
        os.close(to_browser_r)
        os.close(from_browser_w)
        target = next(t for t in self.send("Target.getTargets")["targetInfos"] if t["type"] == "page")
        self.session = self.send("Target.attachToTarget", targetId=target["targetId"], flatten=True)["sessionId"]

    def send(self, method: str, *, page: bool = False, **params: Any) -> dict[str, Any]:
        self.next_id += 1
        message: dict[str, Any] = {"id": self.next_id, "method": method, "params": params}
        if page:
            message["sessionId"] = self.session
        os.write(self.to_browser, json.dumps(message).encode() + b"\0")
        while True:  # events come in between: skipped
            answer = self._read()
            if answer.get("id") == self.next_id:
                if "error" in answer:
                    raise AssertionError(f"{method}: {answer['error']}")
                return answer["result"]

    def _read(self) -> dict[str, Any]:
        while b"\0" not in self.buffer:
            chunk = os.read(self.from_browser, 1 << 16)
            if not chunk:
                raise AssertionError("chromium closed the DevTools pipe")
            self.buffer += chunk
        message, self.buffer = self.buffer.split(b"\0", 1)
        return json.loads(message)

    def navigate(self, url: str) -> None:
        self.send("Page.navigate", page=True, url=url)

    def reload(self) -> None:
        self.send("Page.reload", page=True)

    def evaluate(self, expression: str) -> Any:
        result = self.send("Runtime.evaluate", page=True, expression=expression, returnByValue=True)
        return result["result"].get("value")

    def wait(self, expression: str, *, what: str) -> Any:
        """Poll ``expression`` until it is truthy (a navigation in between reads as not yet)."""
        deadline = time.monotonic() + self.timeout
        while time.monotonic() < deadline:
            try:
                value = self.evaluate(expression)
            except AssertionError:
                value = None
            if value:
                return value
            time.sleep(0.05)
        raise AssertionError(f"timed out waiting for {what} ({expression})")

    def press(self, key: str, *, shift: bool = False) -> None:
        code = KEY_CODES[key]
        extra = {"modifiers": 8} if shift else {}
        for kind in ("keyDown", "keyUp"):
            typed = {"text": TEXT[key]} if kind == "keyDown" and key in TEXT else {}
            self.send("Input.dispatchKeyEvent", page=True, type=kind, key=key, code=key,
                      windowsVirtualKeyCode=code, nativeVirtualKeyCode=code, **typed, **extra)

    def viewport(self, width: int, height: int, *, scale: float = 1.0, mobile: bool = False) -> None:
        """The page's window in CSS pixels; ``scale`` device pixels each (2: a 200 % zoom's
        rendering of a window twice as wide)."""
        self.send("Emulation.setDeviceMetricsOverride", page=True, width=width, height=height,
                  deviceScaleFactor=scale, mobile=mobile)

    def screenshot(self) -> bytes:
        import base64

        return base64.b64decode(self.send("Page.captureScreenshot", page=True, format="png")["data"])

    def click(self, selector: str) -> None:
        self.evaluate(f"document.querySelector({json.dumps(selector)}).click()")

    def close(self) -> None:
        with contextlib.suppress(AssertionError):
            self.send("Browser.close")
        try:
            self.process.wait(10)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
        os.close(self.to_browser)
        os.close(self.from_browser)
        self.profile.cleanup()
