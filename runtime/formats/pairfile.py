"""pair.txt: view selection.  First line N, then per view a line ``ref_id`` and a line
``K src0 score0 src1 score1 ...``.

Some published copies have a wrong first line; the entries are trusted and a warning is logged.
A line may list more than the wanted number of sources, or the reference itself:
:func:`select_sources` takes the best sources and skips the reference.
"""

from __future__ import annotations

import logging
import math
import os
from pathlib import Path

from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.atomic import atomic_write_text

log = logging.getLogger("m3vsnet")

#: ref id -> list of (source id, score), in file order (best first).
Pairs = dict[int, list[tuple[int, float]]]


def parse_pairs(text: str, path: str | os.PathLike | None = None) -> Pairs:
    """Parse the text of a pair file."""
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    if not lines:
        raise InputError("pair file is empty", path)
    try:
        declared = int(lines[0])
    except ValueError:
        raise InputError(f"first line must be the number of views, not {lines[0][:40]!r}", path) from None
    body = lines[1:]
    if len(body) % 2:
        raise InputError(f"pair file has an odd number of entry lines ({len(body)}): a reference without sources",
                         path)
    pairs: Pairs = {}
    for i in range(0, len(body), 2):
        lineno = i + 2
        try:
            ref = int(body[i])
        except ValueError:
            raise InputError(f"line {lineno}: expected a view id, found {body[i][:40]!r}", path) from None
        parts = body[i + 1].split()
        try:
            count = int(parts[0])
            entries = [(int(parts[1 + 2 * j]), float(parts[2 + 2 * j])) for j in range(count)]
        except (ValueError, IndexError):
            raise InputError(f"line {lineno + 1}: malformed source list {body[i + 1][:60]!r}", path) from None
        if len(parts) != 1 + 2 * count:
            raise InputError(f"line {lineno + 1}: declares {count} sources but has {(len(parts) - 1) / 2:g}", path)
        if ref < 0 or any(src < 0 for src, _ in entries):
            raise InputError(f"line {lineno}: negative view id", path)
        if any(not math.isfinite(score) for _, score in entries):
            raise InputError(f"line {lineno + 1}: non-finite score", path)
        if ref in pairs:
            raise InputError(f"line {lineno}: view {ref} is listed twice", path)
        pairs[ref] = entries
    if declared != len(pairs):
        log.warning("%s: first line says %d views but %d are listed; trusting the entries",
                    path or "pair file", declared, len(pairs))
    return pairs


def read_pairs(path: str | os.PathLike) -> Pairs:
    """Read a pair.txt file."""
    try:
        text = Path(path).read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise InputError("pair file is missing", path) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"pair file is unreadable ({exc.__class__.__name__})", path) from None
    return parse_pairs(text, path)


def format_pairs(pairs: Pairs) -> str:
    rows = [str(len(pairs))]
    for ref, entries in pairs.items():
        rows.append(str(ref))
        rows.append(" ".join([str(len(entries))] + [f"{src} {score:.6g}" for src, score in entries]))
    return "\n".join(rows) + "\n"


def write_pairs(path: str | os.PathLike, pairs: Pairs) -> None:
    """Write a pair.txt file atomically."""
    atomic_write_text(path, format_pairs(pairs))


def select_sources(pairs: Pairs, ref: int, count: int | None = None, available: set[int] | None = None) -> list[int]:
    """The best ``count`` sources of ``ref`` (all when ``None``), skipping the reference itself,
    repeated ids and ids not in ``available``."""
    chosen: list[int] = []
    for src, _score in pairs.get(ref, []):
        if src == ref or src in chosen or (available is not None and src not in available):
            continue
        chosen.append(src)
        if count is not None and len(chosen) == count:
            break
    return chosen
