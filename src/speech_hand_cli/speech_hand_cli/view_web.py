"""The page `speech-hand view` serves: a static bundle over HTTP, beside the WebSocket.

The bundle (``web/`` at the repository root, built with esbuild into
``src/speech_hand_cli/web/`` and installed to ``share/speech_hand_cli/web/``) is the whole
page: nothing comes from a CDN. The page asks ``/config.json`` for the WebSocket port
and whether writes need a token, then connects to the host that served it, so it works
from a tablet when the hand's computer listens on another interface.
"""

from __future__ import annotations

import ipaddress
import json
import threading
from functools import partial
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any


def web_root() -> Path:
    """The installed bundle, ``share/speech_hand_cli/web``."""
    from ament_index_python.packages import get_package_share_directory

    return Path(get_package_share_directory("speech_hand_cli")) / "web"


def is_loopback(host: str) -> bool:
    """Whether only this machine can reach ``host`` (a name other than localhost: no)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def page_host(host: str) -> str:
    """The host to print in the page's address: a name another machine can use."""
    if is_loopback(host):
        return "localhost"
    if host in ("0.0.0.0", "::", ""):
        import socket

        return socket.gethostname()
    return f"[{host}]" if ":" in host else host


class _Handler(SimpleHTTPRequestHandler):
    """Static files plus ``/config.json``; quiet unless something fails."""

    config: dict[str, Any] = {}

    def do_GET(self) -> None:  # noqa: N802 - http.server's name
        if self.path.split("?", 1)[0] == "/config.json":
            body = json.dumps(self.config).encode()
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            self.send_header("Cache-Control", "no-store")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)
            return
        super().do_GET()

    def end_headers(self) -> None:
        self.send_header("Cache-Control", "no-cache")
        super().end_headers()

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002
        if len(args) > 1 and str(args[1])[:1] in ("4", "5"):  # only failed requests
            super().log_message(format, *args)


class PageServer:
    """A ThreadingHTTPServer on its own daemon thread."""

    def __init__(self, host: str, port: int, root: Path, config: dict[str, Any]) -> None:
        """Bind now (OSError if the port is taken); serve once ``start`` is called."""
        if not (root / "index.html").is_file():
            raise OSError(f"the page bundle is missing: no {root / 'index.html'} "
                          "(rebuild it: cd web && npm ci && npm run build; then make setup)")
        handler = type("Handler", (_Handler,), {"config": config})
        self.httpd = ThreadingHTTPServer((host, port), partial(handler, directory=str(root)))
        self.httpd.daemon_threads = True
        self.port = self.httpd.server_address[1]
        self.thread = threading.Thread(target=self.httpd.serve_forever, name="view-http",
                                       daemon=True)

    def start(self) -> None:
        """Serve in the background."""
        self.thread.start()

    def stop(self) -> None:
        """Stop serving and close the socket."""
        if self.thread.is_alive():
            self.httpd.shutdown()
        self.httpd.server_close()
