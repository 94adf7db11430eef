"""Screenshots of HTML pages with headless Chromium (Debian's ``chromium``), for the report's tests
and the README's pictures.  ``find_browser()`` is None where no browser is installed."""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from pathlib import Path

#: Flags for a headless, offline, software-rendered run: no sandbox (root in containers), no network
#: services, WebGL on SwiftShader (no GPU needed; Chromium asks for the opt-in flag since it stopped
#: falling back to software WebGL on its own).
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--hide-scrollbars"]


def find_browser() -> str | None:
    """The Chromium binary: ``$M3VSNET_CHROMIUM``, else ``chromium`` / ``chromium-browser`` / ``google-chrome`` on PATH."""
    for name in (os.environ.get("M3VSNET_CHROMIUM"), "chromium", "chromium-browser", "google-chrome"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def screenshot(page: Path, out: Path, fragment: str = "", size: tuple[int, int] = (800, 600),
               browser: str | None = None, timeout: float = 120) -> Path:
    """Load ``page`` (a local file, with ``#fragment``) and write a PNG of the window to ``out``."""
    browser = browser or find_browser()
    if browser is None:
        raise RuntimeError("no Chromium found")
    url = Path(page).resolve().as_uri() + (f"#{fragment}" if fragment else "")
    with tempfile.TemporaryDirectory(prefix="m3vsnet-chromium-") as profile:
        result = subprocess.run([browser, *FLAGS, f"--user-data-dir={profile}", f"--window-size={size[0]},{size[1]}",
                                 f"--screenshot={out}", url], capture_output=True, text=True, timeout=timeout)
    if result.returncode != 0 or not Path(out).is_file():
        raise RuntimeError(f"chromium failed ({result.returncode}): {result.stderr[-2000:]}")
    return Path(out)
