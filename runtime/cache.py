"""The user's cache folder for m3vsnet (VGG16 weights, the demo scene)."""

from __future__ import annotations

import os
from pathlib import Path


def cache_dir() -> Path:
    """``$M3VSNET_CACHE``, else ``$XDG_CACHE_HOME/m3vsnet``, else ``~/.cache/m3vsnet``."""
    override = os.environ.get("M3VSNET_CACHE")
    if override:
        return Path(override).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg).expanduser() if xdg else Path.home() / ".cache"
    return base / "m3vsnet"
