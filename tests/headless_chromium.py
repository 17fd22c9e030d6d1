"""Headless Chromium driven over the DevTools protocol: load a page, take screenshots.

WebGL is rendered in software (SwiftShader through ANGLE), so the pages draw on machines without
a GPU. The network is not needed: every feature that would reach out is switched off.
"""

from __future__ import annotations

import base64
import json
import os
import re
import shutil
import subprocess
import tempfile
import threading
import time
import urllib.request


def find_chromium() -> str | None:
    """The Chromium (or Chrome) executable, or None."""
    for name in (os.environ.get("DIFIK_CHROMIUM"), "chromium", "chromium-browser",
                 "google-chrome", "google-chrome-stable"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


class Chromium:
    """One headless browser with one page; ``with Chromium() as b: b.goto(url); b.png()``."""

    def __init__(self, width: int = 1200, height: int = 800, timeout: float = 30.0):
        self._ws = None
        exe = find_chromium()
        if exe is None:
            raise FileNotFoundError("no chromium executable on PATH")
        self._dir = tempfile.mkdtemp(prefix="difik-chromium-")
        self.proc = subprocess.Popen(
            [exe, "--headless", "--no-sandbox", "--use-gl=angle", "--use-angle=swiftshader",
             "--enable-unsafe-swiftshader", "--disable-background-networking",
             "--disable-component-update", "--disable-sync", "--no-first-run",
             "--no-default-browser-check", "--disable-extensions", "--mute-audio",
             "--disable-breakpad",
             f"--user-data-dir={self._dir}", f"--window-size={width},{height}",
             "--remote-debugging-port=0", "--remote-allow-origins=*", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            self._connect(timeout, width, height)
        except BaseException:
            self.close()
            raise

    def _connect(self, timeout: float, width: int, height: int) -> None:
        from websockets.sync.client import connect

        port = None
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:  # "DevTools listening on ws://127.0.0.1:PORT/..."
            line = self.proc.stderr.readline()
            if not line and self.proc.poll() is not None:
                raise RuntimeError(f"chromium exited with status {self.proc.returncode}")
            m = re.search(r"DevTools listening on ws://[^:]+:(\d+)/", line)
            if m:
                port = int(m.group(1))
                break
        if port is None:
            raise RuntimeError("chromium did not open its DevTools port")
        # Keep reading stderr so that the pipe never fills up.
        threading.Thread(target=lambda: [None for _ in self.proc.stderr], daemon=True).start()
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=timeout) as r:
            pages = [t for t in json.load(r) if t["type"] == "page"]
        self._ws = connect(pages[0]["webSocketDebuggerUrl"], max_size=None,
                           open_timeout=timeout)
        self._id = 0
        self.timeout = timeout
        self.call("Page.enable")
        self.call("Emulation.setDeviceMetricsOverride", width=width, height=height,
                  deviceScaleFactor=1, mobile=False)

    def call(self, method: str, **params):
        self._id += 1
        self._ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        t_end = time.monotonic() + self.timeout
        while True:
            msg = json.loads(self._ws.recv(timeout=max(t_end - time.monotonic(), 0.1)))
            if msg.get("id") == self._id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})

    def goto(self, url: str) -> None:
        self.call("Page.navigate", url=url)

    def png(self) -> bytes:
        return base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])

    def close(self) -> None:
        if self._ws is not None:
            self._ws.close()
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        shutil.rmtree(self._dir, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
