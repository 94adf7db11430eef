"""Argument types of the ``m3vsnet`` commands: every option is checked by the parser, before any work.

Each helper is an argparse ``type=``: it turns the text into a value or raises
:class:`argparse.ArgumentTypeError` with a short reason, which the parser prints as one line
(``m3vsnet COMMAND: error: argument --voxel: must be positive, not -1``) and exits with status 2.
Paths are checked the same way: an input that does not exist or is of the wrong kind, an output
folder where a file stands, a folder that cannot be written (read-only, immutable).  Nothing is
written by these checks (the writability probe removes its file at once).
"""

from __future__ import annotations

import argparse
import math
import os
import tempfile
from pathlib import Path
from typing import Callable


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line (no usage block): ``PROG: error: MESSAGE``."""

    def error(self, message: str):  # noqa: D401 - argparse's signature
        message = " ".join(str(message).split())
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _typed(name: str, convert: Callable[[str], object]) -> Callable[[str], object]:
    convert.__name__ = name  # argparse names the type in its fallback message
    return convert


def _number(text: str, kind: type):
    try:
        value = kind(text)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f"expects {'an integer' if kind is int else 'a number'}, not {text!r}") \
            from None
    if kind is float and not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expects a finite number, not {text!r}")
    return value


def int_range(low: int | None = None, high: int | None = None) -> Callable[[str], int]:
    """An integer in ``[low, high]`` (either end open when None)."""

    def convert(text: str) -> int:
        value = _number(text, int)
        if (low is not None and value < low) or (high is not None and value > high):
            if high is None:
                wanted = "positive" if low == 1 else f"at least {low}"
            elif low is None:
                wanted = f"at most {high}"
            else:
                wanted = f"in {low}..{high}"
            raise argparse.ArgumentTypeError(f"must be {wanted}, not {value}")
        return value

    return _typed("integer", convert)


positive_int = int_range(1)
nonnegative_int = int_range(0)


def odd_positive_int(text: str) -> int:
    """An odd integer of at least 1 (a window side)."""
    value = positive_int(text)
    if value % 2 == 0:
        raise argparse.ArgumentTypeError(f"must be odd, not {value}")
    return value


def multiple_of(step: int, low: int) -> Callable[[str], int]:
    """An integer of at least ``low`` that is a multiple of ``step``."""
    check = int_range(low)

    def convert(text: str) -> int:
        value = check(text)
        if value % step:
            raise argparse.ArgumentTypeError(f"must be a multiple of {step}, not {value}")
        return value

    return _typed("integer", convert)


def float_range(low: float | None = None, high: float | None = None, low_open: bool = False,
                high_open: bool = False) -> Callable[[str], float]:
    """A finite number in the interval from ``low`` to ``high`` (``*_open``: that end excluded)."""

    def convert(text: str) -> float:
        value = _number(text, float)
        below = low is not None and (value <= low if low_open else value < low)
        above = high is not None and (value >= high if high_open else value > high)
        if below or above:
            if high is None and low == 0:
                wanted = "positive" if low_open else "at least 0"
            elif high is None:
                wanted = f"{'above' if low_open else 'at least'} {low:g}"
            elif low is None:
                wanted = f"{'below' if high_open else 'at most'} {high:g}"
            else:
                wanted = f"in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
            raise argparse.ArgumentTypeError(f"must be {wanted}, not {value:g}")
        return value

    return _typed("number", convert)


finite_float = float_range()
positive_float = float_range(0.0, low_open=True)
nonnegative_float = float_range(0.0)
fraction = float_range(0.0, 1.0)


def size_wxh(text: str) -> tuple[int, int]:
    """``WxH`` (e.g. 160x128) to ``(W, H)``, positive multiples of 32 (the network's input grid)."""
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"the size must look like 160x128, not {text!r}") from None
    if width <= 0 or height <= 0 or width % 32 or height % 32:
        raise argparse.ArgumentTypeError(f"the size must be positive multiples of 32, not {text!r}")
    return width, height


# --- paths ------------------------------------------------------------------------------------
def _a(what: str) -> str:
    return f"{'an' if what[:1].lower() in 'aeiou' else 'a'} {what}"


def existing_dir(what: str = "folder") -> Callable[[str], Path]:
    """A folder that exists (``what`` names it in the message, e.g. "scene folder")."""

    def convert(text: str) -> Path:
        path = Path(text)
        if path.is_dir():
            return path
        if path.exists():
            raise argparse.ArgumentTypeError(f"{path}: is a file, not {_a(what)}")
        raise argparse.ArgumentTypeError(f"{path}: {what} does not exist")

    return _typed(what, convert)


def existing_file(what: str = "file") -> Callable[[str], Path]:
    """A file that exists (``what`` names it in the message, e.g. "ONNX model file")."""

    def convert(text: str) -> Path:
        path = Path(text)
        if path.is_file():
            return path
        if path.is_dir():
            raise argparse.ArgumentTypeError(f"{path}: is a folder, not {_a(what)}")
        if path.exists():
            raise argparse.ArgumentTypeError(f"{path}: is not a regular file ({what})")
        raise argparse.ArgumentTypeError(f"{path}: {what} is missing")

    return _typed(what, convert)


def existing_path(text: str) -> Path:
    """A file or folder that exists."""
    path = Path(text)
    if not path.exists():
        raise argparse.ArgumentTypeError(f"{path}: does not exist")
    return path


def _writable_ancestor(path: Path) -> None:
    """Raise unless the nearest existing folder at or above ``path`` is a folder this process can write in."""
    probe = path
    while not probe.exists():
        parent = probe.parent
        if parent == probe:
            break
        probe = parent
    if not probe.is_dir():
        raise argparse.ArgumentTypeError(f"{probe}: is a file, so {path} cannot be made a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise argparse.ArgumentTypeError(f"{probe}: cannot write in this folder (permission denied)")
    try:  # a real write: os.access says yes to root on read-only and immutable folders
        times = probe.stat()
        fd, name = tempfile.mkstemp(prefix=".m3vsnet-probe.", dir=probe)
        os.close(fd)
        os.unlink(name)
        os.utime(probe, ns=(times.st_atime_ns, times.st_mtime_ns))  # the folder looks untouched
    except OSError as exc:
        reason = exc.strerror or exc.__class__.__name__
        raise argparse.ArgumentTypeError(f"{probe}: cannot write in this folder ({reason})") from None


def output_dir(text: str) -> Path:
    """An output folder: absent (it is made later) or a folder; either way one this process can write in."""
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{path}: is a file, not a folder (outputs go into a folder)")
    _writable_ancestor(path)
    return path


def new_output_dir(text: str) -> Path:
    """An output folder that is absent or empty (a command that refuses to merge into old files)."""
    path = output_dir(text)
    if path.is_dir() and any(path.iterdir()):
        raise argparse.ArgumentTypeError(f"{path}: output folder is not empty (give a new or empty folder)")
    return path


def output_file(text: str) -> Path:
    """An output file: not a folder, and its folder (made later when absent) writable."""
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{path}: is a folder, not a file name")
    _writable_ancestor(path.parent if str(path.parent) else Path("."))
    return path


def check_output_dir(path: Path, option: str) -> None:
    """:class:`InputError` (one line naming ``option``) when ``path`` cannot be an output folder.

    For outputs whose default is computed after parsing (e.g. ``reconstruct``'s ``./m3vsnet-out``).
    """
    from m3vsnet.runtime.errors import InputError

    try:
        output_dir(str(path))
    except argparse.ArgumentTypeError as exc:
        raise InputError(f"{option}: {exc}") from None


# --- one name per concept ---------------------------------------------------------------------------
def add_alias(parser: argparse.ArgumentParser, option: str, *old: str) -> None:
    """Old spellings of ``option`` that still work: the same action (dest, type, default) under ``old``
    option strings, hidden from ``--help`` (its errors name the spelling used)."""
    import copy

    action = parser._option_string_actions[option]  # argparse keeps no public index of its options
    hidden = copy.copy(action)
    hidden.option_strings = list(old)
    hidden.help = argparse.SUPPRESS
    parser._add_action(hidden)


def add_common_options(parser: argparse.ArgumentParser) -> None:
    """``-v/--verbose`` and ``-q/--quiet`` after any subcommand: ``-v`` as before it (debug messages),
    ``-q`` the command's own ``--quiet`` (no progress bars), hidden where the command shows none."""
    parser.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS,
                        help="log debug messages")
    if "--quiet" in parser._option_string_actions:
        if "-q" not in parser._option_string_actions:
            action = parser._option_string_actions["--quiet"]
            action.option_strings.insert(0, "-q")
            parser._option_string_actions["-q"] = action
    else:
        parser.add_argument("-q", "--quiet", action="store_true", help=argparse.SUPPRESS)
