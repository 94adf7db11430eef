"""Run Python code, or the ``m3vsnet`` command, in a fresh process where importing torch fails.

That is the base install's situation (no torch); the runtime and fusion must work there.
"""

from __future__ import annotations

import subprocess
import sys

BLOCK_TORCH = """
import importlib.abc, sys
class _NoTorch(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in ('torch', 'torchvision', 'onnxscript'):
            raise ModuleNotFoundError(f'{name} is blocked: this process must stay torch-free', name=name)
sys.meta_path.insert(0, _NoTorch())
"""

_RUN_CLI = """
from m3vsnet.cli import main
status = main(sys.argv[1:])
if 'torch' in sys.modules:
    print('torch was imported', file=sys.stderr)
    status = 99
raise SystemExit(status)
"""


def run_python_without_torch(code: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """Run ``code`` with torch blocked; returns the finished process (text output captured)."""
    return subprocess.run([sys.executable, "-c", BLOCK_TORCH + code], capture_output=True, text=True,
                          timeout=timeout)


def run_cli_without_torch(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """Run ``m3vsnet ARGS...`` with torch blocked; exit status 99 if torch got imported anyway."""
    return subprocess.run([sys.executable, "-c", BLOCK_TORCH + _RUN_CLI, *map(str, args)], capture_output=True,
                          text=True, timeout=timeout)


_BLOCK_MODULES = """
import importlib.abc, sys
class _Blocked(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in BLOCKED:
            raise ImportError(f'No module named {name!r} (blocked by the test)', name=name)
sys.meta_path.insert(0, _Blocked())
"""


def run_cli_without_modules(blocked: tuple[str, ...], *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """Run ``m3vsnet ARGS...`` where importing torch and each of ``blocked`` (top-level names) fails:
    the base install without an optional extra."""
    code = BLOCK_TORCH + f"BLOCKED = {tuple(blocked)!r}\n" + _BLOCK_MODULES + _RUN_CLI
    return subprocess.run([sys.executable, "-c", code, *map(str, args)], capture_output=True, text=True,
                          timeout=timeout)
