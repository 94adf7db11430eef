"""Fingerprints of a run's inputs and outputs, so that ``--resume`` redoes exactly what changed.

A run folder's ``settings.json`` records, beside the settings, per reference view:

* ``inputs``: size, modification time and BLAKE2 hash of every file the view's depth map was made from
  (its image and cam file, and those of the sources the network used), keyed by their path in the scene;
* ``pair``: the view's line of the run's ``pair.txt`` (sources and scores);
* ``outputs``: size and hash of every file the view wrote.

A resumed run computes the same record for the scene as it is now and redoes a view whose inputs, pair
line or outputs differ (a replaced image, a truncated depth map), saying which and why.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

def file_sha256(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file's content (a model of a few MB hashes in milliseconds)."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


#: BLAKE2b digest size in bytes (128 bits: collisions are not a concern for change detection).
DIGEST_SIZE = 16


def file_fingerprint(path: str | os.PathLike) -> dict:
    """``{"size", "mtime_ns", "blake2b"}`` of a file's current content."""
    digest = hashlib.blake2b(digest_size=DIGEST_SIZE)
    with open(path, "rb") as handle:
        info = os.fstat(handle.fileno())
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return {"size": info.st_size, "mtime_ns": info.st_mtime_ns, "blake2b": digest.hexdigest()}


def same_content(recorded: dict | None, current: dict | None) -> bool:
    """Whether two fingerprints are of the same content (the modification time alone does not count)."""
    return (recorded is not None and current is not None and recorded.get("size") == current.get("size")
            and recorded.get("blake2b") == current.get("blake2b"))


class SceneFingerprints:
    """Fingerprints of a scene's files, each file hashed once however many views read it."""

    def __init__(self, root: Path):
        self.root = Path(root)
        self._cache: dict[Path, dict] = {}

    def key(self, path: Path) -> str:
        """The file's name in the record: its path relative to the scene (``images/00000003.png``)."""
        try:
            return Path(path).relative_to(self.root).as_posix()
        except ValueError:
            return Path(path).as_posix()

    def of(self, path: Path) -> dict:
        path = Path(path)
        if path not in self._cache:
            self._cache[path] = file_fingerprint(path)
        return self._cache[path]

    def view_inputs(self, files: list[Path]) -> dict[str, dict]:
        """``{name in the scene: fingerprint}`` of the given files."""
        return {self.key(path): self.of(path) for path in files}


def outputs_record(paths: dict[str, Path]) -> dict[str, dict]:
    """``{output name: {"size", "blake2b"}}`` of a view's written files."""
    record = {}
    for name, path in paths.items():
        fingerprint = file_fingerprint(path)
        record[name] = {"size": fingerprint["size"], "blake2b": fingerprint["blake2b"]}
    return record


def view_changes(recorded: dict | None, inputs: dict[str, dict], pair: list, outputs: dict[str, Path]) -> str | None:
    """Why a view complete on disk must be made again (None: it is up to date).

    ``recorded`` is the view's record in ``settings.json``; ``inputs`` and ``pair`` describe the scene as it
    is now; ``outputs`` are the view's files in the run folder.
    """
    if recorded is None:
        return "no record of what it was made from"
    old_inputs = recorded.get("inputs", {})
    changed = sorted(name for name in set(old_inputs) | set(inputs)
                     if not same_content(old_inputs.get(name), inputs.get(name)))
    if changed:
        shown = ", ".join(changed[:3]) + (f" and {len(changed) - 3} more" if len(changed) > 3 else "")
        return f"input changed: {shown}"
    if [list(entry) for entry in recorded.get("pair", [])] != [list(entry) for entry in pair]:
        return "its pair.txt line changed"
    old_outputs = recorded.get("outputs", {})
    for name, path in outputs.items():
        expected = old_outputs.get(name)
        try:
            size = path.stat().st_size
        except OSError:
            return f"output {path.name} is missing"
        if expected is None or size != expected.get("size") or not same_content(expected, file_fingerprint(path)):
            return f"output {path.parent.name}/{path.name} is damaged or was changed"
    return None
