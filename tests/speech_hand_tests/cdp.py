"""Headless Chromium driven over the Chrome DevTools Protocol, on the standard library.

No browser-automation package is installed: a test needs to open a page, evaluate
JavaScript in it and take a screenshot, which is three CDP methods over one WebSocket
(``speech_hand_tests.websocket``). Chromium picks its own debugging port
and writes it to ``DevToolsActivePort`` in the profile folder, so parallel tests never
collide.
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import subprocess
import time
import urllib.request
from pathlib import Path
from typing import Any

from speech_hand_tests.websocket import TEXT, WebSocket


def chromium_path() -> str | None:
    """The Debian ``chromium`` binary, if installed."""
    return shutil.which("chromium") or shutil.which("chromium-browser")


class CdpError(RuntimeError):
    """A CDP command failed, or the page's JavaScript threw."""


class Browser:
    """One headless Chromium with one page; ``close`` ends it."""

    def __init__(self, profile: Path, width: int = 1400, height: int = 1150,
                 timeout_s: float = 60.0) -> None:
        binary = chromium_path()
        if binary is None:
            raise FileNotFoundError("chromium is not installed")
        profile.mkdir(parents=True, exist_ok=True)
        self.log = open(profile / "chromium.log", "wb")  # noqa: SIM115 - closed in close()
        self.proc = subprocess.Popen(
            [binary, "--headless=new", "--no-sandbox", "--disable-gpu",
             "--disable-dev-shm-usage", "--no-proxy-server", "--no-first-run",
             "--hide-scrollbars", f"--window-size={width},{height}",
             f"--user-data-dir={profile}", "--remote-debugging-port=0", "about:blank"],
            stdout=self.log, stderr=subprocess.STDOUT, start_new_session=True)
        port_file = profile / "DevToolsActivePort"
        deadline = time.monotonic() + timeout_s
        while not port_file.is_file() or not port_file.read_text().strip():
            if time.monotonic() > deadline or self.proc.poll() is not None:
                self.close()
                raise CdpError(f"chromium did not start: {(profile / 'chromium.log').read_text()}")
            time.sleep(0.1)
        port = int(port_file.read_text().split()[0])
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as r:
            targets = [t for t in json.load(r) if t.get("type") == "page"]
        url = targets[0]["webSocketDebuggerUrl"]
        hostport, _, path = url.removeprefix("ws://").partition("/")
        host, _, ws_port = hostport.rpartition(":")
        self.ws = WebSocket(host, int(ws_port), "/" + path, timeout_s=timeout_s,
                            peer="DevTools")
        self.next_id = 0

    def command(self, method: str, **params: Any) -> dict:
        """Send one CDP command and return its result (events on the way are dropped)."""
        self.next_id += 1
        self.ws.send(TEXT, json.dumps({"id": self.next_id, "method": method,
                                       "params": params}).encode())
        while True:
            reply = json.loads(self.ws.read_frame()[1])
            if reply.get("id") == self.next_id:
                if "error" in reply:
                    raise CdpError(f"{method}: {reply['error']}")
                return reply["result"]

    def navigate(self, url: str) -> None:
        """Open ``url`` in the page."""
        self.command("Page.enable")
        self.command("Page.navigate", url=url)

    def evaluate(self, expression: str) -> Any:
        """The value of a JavaScript expression in the page (promises awaited)."""
        result = self.command("Runtime.evaluate", expression=expression,
                              returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in result:
            raise CdpError(f"{expression!r} threw: {result['exceptionDetails']}")
        return result["result"].get("value")

    def screenshot(self, path: Path) -> Path:
        """The whole page (not only the window) as a PNG file."""
        size = self.command("Page.getLayoutMetrics")["cssContentSize"]
        clip = {"x": 0, "y": 0, "width": size["width"], "height": size["height"], "scale": 1}
        data = self.command("Page.captureScreenshot", format="png", clip=clip,
                            captureBeyondViewport=True)["data"]
        path.write_bytes(base64.b64decode(data))
        return path

    def close(self) -> None:
        """End Chromium and its process group."""
        if getattr(self, "ws", None) is not None:
            self.ws.close()
        if self.proc.poll() is None:
            import signal

            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(timeout=5)
        self.log.close()
